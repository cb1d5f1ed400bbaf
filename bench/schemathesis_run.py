"""The OpenAPI schema against the running service: ``schemathesis run --checks all``.

Starts ``dchm serve`` in this process (uvicorn on 127.0.0.1, a free port, no model), registers
the scene the schema's examples name (``terrace``), and runs schemathesis over every
operation with bounded examples. Prints schemathesis' summary and exits with its code
(0 = no failures).

    python bench/schemathesis_run.py [--max-examples 25] [--seed 20261215]

One setting is not schemathesis' default, on purpose: ``positive_data_acceptance`` also
accepts 422. A schema-valid request can still be one the service must refuse: a
``calibration`` string that is not a calibration, an image part that is not an image, a
scene id with an ad-hoc calibration. JSON Schema cannot say "an orthonormal R" or "a PNG
of the calibrated size"; the 422 names the field. Every other check runs as shipped.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

CONFIG = """
[checks.positive_data_acceptance]
expected-statuses = ["2xx", "401", "404", "409", "422"]
"""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--max-examples", type=int, default=25)
    ap.add_argument("--seed", type=int, default=20261215)
    ap.add_argument("--schemathesis", default=str(Path(sys.executable).with_name("schemathesis")))
    args = ap.parse_args(argv)

    import httpx

    from dchm.simulation import SceneConfig, write_scene
    from service.core.config import Settings
    from service.server import serve_in_thread

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "site"
        write_scene(root, SceneConfig(cameras=2, people=2, frames=1, width=160, height=90,
                                      seed=1))
        cfg = Path(tmp) / "schemathesis.toml"
        cfg.write_text(CONFIG)
        settings = Settings(no_model=True, port=0, workers=2, max_queue=16, access_log=False,
                            max_scenes=64)
        with serve_in_thread(settings) as url:
            cal = (root / "calibration.json").read_bytes()
            r = httpx.put(f"{url}/scenes/terrace", files={"calibration": ("c.json", cal)},
                          data={"depth": "cardboard"}, timeout=30)
            r.raise_for_status()
            t0 = time.perf_counter()
            cmd = [args.schemathesis, "--config-file", str(cfg), "run",
                   f"{url}/openapi.json", "--checks", "all",
                   "--max-examples", str(args.max_examples), "--seed", str(args.seed),
                   "--request-timeout", "60", "--workers", "1", "--no-color",
                   # Server-Sent Events never end by themselves (a test covers the route)
                   "--exclude-path-regex", "/events$"]
            print("$", " ".join(cmd[1:]), flush=True)
            rc = subprocess.call(cmd, cwd=tmp)
            print(f"schemathesis exit code {rc} in {time.perf_counter() - t0:.1f} s")
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
