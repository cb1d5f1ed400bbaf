"""Real-footage bench: the service's detector on terrace-dev, the MultiviewX sample, the
held-out synthetic scene and the synthetic cold-start scene, with errors split by cause,
pictures of the worst frames and, beside every batch-background row of the shipped model,
a cold-start row (background learned online from the split's first frame).

    python bench/real_bench.py [--site-model SITE.onnx]
                               [--sites terrace-dev multiviewx synthetic cold-start]
                               [--config JSON] [--worst 3] [--out bench/results]
                               [--plots-dir out/real_bench]

Every row is one :func:`service.replay.replay` through :class:`service.replay.LocalBackend`
with ``ReplayOptions(depth=..., method=..., split=..., background=batch_background(ds))``
(the dataset's ``background/`` folder, else the batch consensus of its frames: ``dchm replay
--background median``; the live default ``auto`` would learn online instead), so its figures
equal what ``dchm replay --local`` prints for the same choices, and the detector's settings
are whatever ``dchm.config.DetectorConfig()`` holds at run time (``--config`` overrides,
as ``dchm replay --config`` does; the bench fixes none). The one exception is the
**cold-start** row ``cold`` ("DCHM, shipped ONNX, cold start (online)"): the shipped ONNX
with ``ReplayOptions(background="online")``, no background registered, so the scene learns
its background online from the first replayed frame of the split (``dchm replay
--background online``), people in view or not.

Sites (``--sites``: names below, or ``NAME=PATH`` to point a name at another folder; a
name that is none of these is a plain dataset folder benched like the MultiviewX sample
without the annotation offset):

* ``terrace-dev`` (``../shared/data/terrace-dev``): foot-point baseline, cardboard depth and
  the shipped ONNX and the cold-start row on all frames (every annotated one scored; the
  online model starts at frame 0), then cardboard, shipped, cold and, with ``--site-model``
  (an ONNX with its card JSON beside it), the site-trained ONNX on the test split
  (``test_frames`` of its ``positions.json``; the cold row's online model starts at the
  split's first frame, 2000, having seen nothing before it), with the site-trained row's
  MODA difference to the other two as a 95 % paired bootstrap interval over frames
  (``bench/train_bench.py``'s ``paired_ci``).
* ``multiviewx`` (``../shared/data/multiviewx-sample``, annotation offset 1: annotation file
  k+1 belongs with image k): foot-point, cardboard, shipped, cold, all frames.
* ``synthetic``: the held-out synthetic bench scene (seed 20261213, 7 cameras, 30 people, 20
  frames, 960x540; generated as ``bench/accuracy.py`` does and cached in
  ``out/scene-20261213``, or the folder given as ``synthetic=PATH``): the same four rows.
* ``cold-start``: the synthetic cold-start scene, ``dchm.simulation.preset_config(
  "cold-start")`` (4 cameras, 12 people in view from frame 0, 4 of them standing still for
  most of the 40 frame sets, the light drifting +25 %, noise and exposure jitter;
  ``docs/simulation.md``), written with its videos as ``dchm simulate --preset cold-start
  --video`` does, once, and cached in ``out/scene-cold-start`` (``--cold-start-dir``, or
  ``cold-start=PATH``; rewritten when its ``scene.json`` config is not the preset's;
  ``--cold-start-preset cold-start-tiny`` for quick checks): shipped (batch: its
  ``background/`` folder, the true empty site) and cold, all frames.

Columns: MODA, MODP, precision, recall (0.5 m), false positives by cause (ghost, duplicate,
offset, outside) and misses by cause (missed, merged, offset, unseen; ``dchm.errors``), the
mean detector time per frame set (the service's ``detector_total``, ms). For every row the
``--worst`` worst frames get a diagnosis picture (camera tiles with the detector's masks,
projected detections and GT, beside the bird's-eye view) under ``--plots-dir``.

Cold start: under every table with a ``cold`` row, the MODA over the first 10 and the first
30 scored frame sets (``1 - sum(FP + FN) / sum(GT)`` over them, percent) of the cold row and
of the batch shipped row, and the picture ``OUT/cold_start_<site>_<section>.png``: both rows'
per-frame MODA (``1 - (FP + FN) / GT`` of each frame set, percent; undefined without GT) over
the first 30 scored frame sets against the frame number.

Writes ``OUT/real_bench.md`` (the printed tables, the cold-start lines and the picture
paths), ``OUT/real_bench.json`` (every row's record with its per-frame TP/FP/FN, and per
section ``cold_start``: the first-10 / first-30 MODA, the per-frame series and the
picture) and the cold-start pictures.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from accuracy import _display_path, cached_scene_config, ensure_scene  # noqa: E402
from train_bench import _ci, paired_ci  # noqa: E402

from dchm.config import DetectorConfig  # noqa: E402
from dchm.datasets import Dataset  # noqa: E402
from dchm.errors import FN_CAUSES, FP_CAUSES  # noqa: E402

log = logging.getLogger("bench.real_bench")

SHARED = REPO.parent / "shared" / "data"
SYNTHETIC_SEED = 20261213


@dataclass(frozen=True)
class Row:
    """One method: its key, label and the replay choices that run it."""

    key: str
    label: str
    method: str
    depth: str
    model: str | None  # "shipped", "site" or None (no ONNX)
    #: ``"batch"`` = :func:`service.replay.batch_background` (the ``background/`` folder,
    #: else the consensus of the frames), or ``"online"`` (nothing registered: the scene
    #: learns its background from the split's first replayed frame on, as live).
    background: str = "batch"


ROWS = {
    "footpoint": Row("footpoint", "foot-point baseline", "footpoint", "cardboard", None),
    "cardboard": Row("cardboard", "DCHM, cardboard depth", "dchm", "cardboard", None),
    "shipped": Row("shipped", "DCHM, shipped ONNX", "dchm", "onnx", "shipped"),
    "site": Row("site", "DCHM, site-trained ONNX", "dchm", "onnx", "site"),
    "cold": Row("cold", "DCHM, shipped ONNX, cold start (online)", "dchm", "onnx", "shipped",
                "online"),
}
#: Frame sets of the cold-start figures: MODA over the first HEAD and the first WINDOW
#: scored frame sets of a section, and the per-frame series over the first WINDOW.
COLD_HEAD, COLD_WINDOW = 10, 30


@dataclass(frozen=True)
class Site:
    """A site to bench: its folder, annotation offset and whether it has the test-split
    section (site-trained model, paired intervals)."""

    name: str
    root: Path
    annotation_offset: int = 0
    test_section: bool = False
    synthetic: bool = False
    cold_start: bool = False  # the synthetic cold-start preset (rows shipped and cold)


def resolve_sites(entries: list[str], synthetic_dir: Path,
                  cold_start_dir: Path = REPO / "out" / "scene-cold-start") -> list[Site]:
    """``--sites`` entries (``NAME`` or ``NAME=PATH``) -> sites."""
    known = {"terrace-dev": (SHARED / "terrace-dev", 0, True, False, False),
             "multiviewx": (SHARED / "multiviewx-sample", 1, False, False, False),
             "synthetic": (synthetic_dir, 0, False, True, False),
             "cold-start": (cold_start_dir, 0, False, False, True)}
    out = []
    for e in entries:
        name, _, path = e.partition("=")
        if name in known:
            root, off, test, syn, cold = known[name]
            out.append(Site(name, Path(path) if path else root, off, test, syn, cold))
        elif path:
            out.append(Site(name, Path(path)))
        else:
            p = Path(name)
            out.append(Site(p.name or name, p))
    return out


def ensure_preset_scene(root: Path, preset: str = "cold-start", video: bool = True) -> Path:
    """Write the ``dchm.simulation`` scene ``preset`` (``dchm simulate --preset PRESET
    --video``) into ``root`` unless it already holds one with exactly that config."""
    from dchm.simulation import preset_config, write_scene, write_videos

    cfg = preset_config(preset)
    want = json.loads(json.dumps(cfg.to_dict()))
    meta = root / "scene.json"
    if meta.is_file():
        old = cached_scene_config(root)
        if old == want and (not video or (root / "videos").is_dir()):
            return root
    log.info("generating the %s scene in %s (seed %d, %d frames)", preset, root, cfg.seed,
             cfg.frames)
    write_scene(root, cfg, overwrite=True, progress=False)
    if video:
        write_videos(root, fps=1.0 / cfg.frame_interval)
    return root


def per_frame_rows(res: Any) -> np.ndarray:
    """(F, 7) ``[frame, TP, FP, FN, GT, 0, 0]`` of a replay's scored frames (the rows
    ``paired_ci`` reads; no misalignment here)."""
    gt_n = {int(f): int(n) for f, n in zip(*np.unique(res.ground_truth[:, 0],
                                                       return_counts=True), strict=True)}
    rows = [[f, gt_n.get(f, 0) - fn, fp, fn, gt_n.get(f, 0), 0.0, 0.0]
            for f, fp, fn in res.errors.per_frame]
    return np.asarray(rows, float).reshape(-1, 7)


def run_row(ds: Dataset, split: str, row: Row, model: Any, config: dict, plots: Path | None,
            worst: int) -> dict:
    """One row: a replay of ``split`` through the local backend (diagnosis pictures of its
    ``worst`` frames and a BEV of all frames in ``plots``); its record."""
    from service.core.config import Settings
    from service.replay import LocalBackend, ReplayOptions, batch_background, replay

    background = batch_background(ds) if row.background == "batch" else row.background
    opts = ReplayOptions(split=split, depth=row.depth, method=row.method,  # type: ignore[arg-type]
                         background=background, config=config,  # type: ignore[arg-type]
                         progress=False,
                         plots=plots, plot_frames=0, diagnosis=worst)
    t0 = time.perf_counter()
    res = replay(ds, LocalBackend(model, Settings(no_model=True)), opts)
    wall = time.perf_counter() - t0
    if res.metrics is None or res.errors is None:
        raise SystemExit(f"real_bench: {ds.root} has no annotated frame in split {split!r}")
    pictures = [p for p in res.plots if p.name.startswith("diag_")]
    det_ms = [t.get("detector_total", t.get("total", 0.0)) for t in res.timings_ms]
    return {
        "label": row.label, "method": row.method, "depth": row.depth, "split": split,
        "background": background,
        **res.metrics.as_dict(),
        "fp_causes": dict(res.errors.fp), "fn_causes": dict(res.errors.fn),
        "ms_detector": float(np.mean(det_ms)) if det_ms else float("nan"),
        "ms_client": float(np.mean([t["client"] for t in res.timings_ms])) if det_ms
        else float("nan"),
        "frames_replayed": len(res.frames), "failed": [f.frame for f in res.failed],
        "worst_frames": res.diagnosed, "pictures": [_display_path(p) for p in pictures],
        "per_frame": per_frame_rows(res).tolist(), "wall_s": wall,
    }


def table(title: str, records: dict[str, dict]) -> str:
    fp_h = " | ".join(f"FP {c}" for c in FP_CAUSES)
    fn_h = " | ".join(f"FN {c}" for c in FN_CAUSES)
    n_c = len(FP_CAUSES) + len(FN_CAUSES)
    lines = [f"**{title}**", "",
             f"| method | MODA | MODP | precision | recall | FP | {fp_h} | FN | {fn_h} | "
             "ms / frame set |",
             "| --- | ---: | ---: | ---: | ---: | ---: | " + "---: | " * n_c + "---: | ---: |"]
    for r in records.values():
        fp = " | ".join(str(r["fp_causes"][c]) for c in FP_CAUSES)
        fn = " | ".join(str(r["fn_causes"][c]) for c in FN_CAUSES)
        lines.append(f"| {r['label']} | {r['moda']:.1f} | {r['modp']:.1f} | "
                     f"{r['precision']:.1f} | {r['recall']:.1f} | {r['fp']} | {fp} | "
                     f"{r['fn']} | {fn} | {r['ms_detector']:.0f} |")
    return "\n".join(lines)


def interval_lines(records: dict[str, dict]) -> tuple[list[str], dict[str, list[float]]]:
    """MODA differences with 95 % paired bootstrap intervals over the section's frames: the
    site-trained row against cardboard and the shipped model, and shipped - cardboard."""
    pairs = [("site", "cardboard"), ("site", "shipped"), ("shipped", "cardboard")]
    lines, out = [], {}
    for a, b in pairs:
        if a in records and b in records:
            c = paired_ci(records[a], records[b])["moda"]
            out[f"{a}-{b}"] = [float(v) for v in c]
            lines.append(f"- MODA {ROWS[a].label} - {ROWS[b].label}: **{_ci(c, '.2f')}** "
                         f"(95 % paired bootstrap over {len(records[a]['per_frame'])} frames)")
    return lines, out


def per_frame_moda(per_frame: Any) -> np.ndarray:
    """Per-frame MODA, percent, of ``per_frame_rows`` rows ``[frame, TP, FP, FN, GT, ...]``:
    ``100 * (1 - (FP + FN) / GT)`` per row; NaN where the frame has no GT person."""
    r = np.asarray(per_frame, float).reshape(-1, 7)
    with np.errstate(divide="ignore", invalid="ignore"):
        m = 100.0 * (1.0 - (r[:, 2] + r[:, 3]) / r[:, 4])
    return np.where(r[:, 4] > 0, m, np.nan)


def moda_first(per_frame: Any, n: int) -> float:
    """MODA, percent, over the first ``n`` rows (frame order) of ``per_frame_rows`` rows:
    ``100 * (1 - sum(FP + FN) / sum(GT))``; NaN without GT people."""
    r = _frame_order(per_frame)[:n]
    gt = float(r[:, 4].sum())
    return 100.0 * (1.0 - float((r[:, 2] + r[:, 3]).sum()) / gt) if gt > 0 else float("nan")


def _frame_order(per_frame: Any) -> np.ndarray:
    r = np.asarray(per_frame, float).reshape(-1, 7)
    return r[np.argsort(r[:, 0], kind="stable")]


def _num(v: float) -> float | None:
    """A float for the JSON record: ``None`` for NaN."""
    return None if not np.isfinite(v) else float(v)


def cold_start_summary(records: dict[str, dict], head: int = COLD_HEAD,
                       window: int = COLD_WINDOW) -> dict[str, Any]:
    """The first frame sets of a section's ``cold`` row beside its batch ``shipped`` row:
    per row the frames and per-frame MODA of the first ``window`` scored frame sets and
    the MODA over the first ``head`` and the first ``window``."""
    out: dict[str, Any] = {"head": head, "window": window, "rows": {}}
    for k in ("cold", "shipped"):
        if k not in records:
            continue
        r = _frame_order(records[k]["per_frame"])[:window]
        out["rows"][k] = {
            "label": records[k]["label"], "background": records[k].get("background"),
            "frames": [int(f) for f in r[:, 0]],
            "per_frame_moda": [_num(v) for v in per_frame_moda(r)],
            f"moda_first_{head}": _num(moda_first(r, head)),
            f"moda_first_{window}": _num(moda_first(r, window)),
        }
    return out


def _fmt(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.1f}"


def cold_start_lines(summary: dict[str, Any]) -> list[str]:
    """The lines under a section's table: MODA of the first frame sets, cold and batch."""
    h, w = summary["head"], summary["window"]
    names = {"cold": "cold start (online background)", "shipped": "batch background"}
    parts = []
    for k, r in summary["rows"].items():
        bg = f" `{r['background']}`" if k == "shipped" and r.get("background") else ""
        n = len(r["frames"])
        parts.append(f"{names[k]}{bg}: first {min(h, n)} frame sets MODA "
                     f"**{_fmt(r[f'moda_first_{h}'])}**, first {min(w, n)} "
                     f"**{_fmt(r[f'moda_first_{w}'])}**")
    return ["- " + "; ".join(parts)] if parts else []


def plot_cold_start(summary: dict[str, Any], path: Path, title: str) -> Path:
    """PNG of the per-frame MODA of the section's cold and batch rows over its first
    frame sets (x: frame number)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8.0, 4.0), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    style = {"cold": ("tab:red", "o"), "shipped": ("tab:blue", "s")}
    w = summary["window"]
    for k, r in summary["rows"].items():
        y = np.array([np.nan if v is None else v for v in r["per_frame_moda"]], float)
        colour, marker = style[k]
        ax.plot(r["frames"], y, color=colour, marker=marker, ms=4, lw=1.2,
                label=f"{r['label']}" + (f" ({r['background']})" if k == "shipped" else "")
                + f": MODA first {min(w, len(r['frames']))} = {_fmt(r[f'moda_first_{w}'])}")
    ax.axhline(100.0, color=(0.6, 0.6, 0.6), lw=0.8, ls=":")
    ax.set_xlabel("frame")
    ax.set_ylabel("MODA per frame set (%)")
    ax.set_title(title, fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(str(path), format="png", dpi=100)
    return path


def _load_config(arg: str | None) -> dict:
    """``--config``: a .json / .yaml file or inline JSON, as every dchm command reads it."""
    from dchm.configfile import load_config_arg

    try:
        return load_config_arg(arg)
    except ValueError as exc:
        raise SystemExit(f"real_bench: {exc}") from None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sites", nargs="+",
                    default=["terrace-dev", "multiviewx", "synthetic", "cold-start"],
                    help="site names (terrace-dev, multiviewx, synthetic, cold-start) or "
                         "NAME=PATH")
    ap.add_argument("--site-model", default=None, help="site-trained ONNX (its card JSON "
                    "beside it): adds the site-trained row on the terrace test split")
    ap.add_argument("--shipped-model", default=str(REPO / "models" / "dchm-depth.onnx"))
    ap.add_argument("--config", default=None, help="DetectorConfig overrides: JSON text or a "
                    "JSON file (default: none, the detector's defaults at run time)")
    ap.add_argument("--worst", type=int, default=3, help="diagnosis pictures per row")
    ap.add_argument("--out", default=str(REPO / "bench" / "results"))
    ap.add_argument("--plots-dir", default=str(REPO / "out" / "real_bench"),
                    help="folder for the diagnosis pictures (git-ignored by default)")
    ap.add_argument("--synthetic-dir", default=str(REPO / "out" / f"scene-{SYNTHETIC_SEED}"),
                    help="cache folder of the synthetic bench scene")
    ap.add_argument("--synthetic-frames", type=int, default=20)
    ap.add_argument("--cold-start-dir", default=str(REPO / "out" / "scene-cold-start"),
                    help="cache folder of the synthetic cold-start scene")
    ap.add_argument("--cold-start-preset", default="cold-start",
                    help="dchm.simulation preset of the cold-start site (cold-start; "
                         "cold-start-tiny for quick checks)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    log.setLevel(logging.INFO)

    from service.runtime import load_model

    config = _load_config(args.config)
    effective = DetectorConfig.from_dict(config).to_dict()  # fails early on a bad field
    shipped = load_model(Path(args.shipped_model))
    site_model = None
    if args.site_model:
        p = Path(args.site_model)
        if not p.is_file() or not p.with_suffix(".json").is_file():
            raise SystemExit(f"real_bench: --site-model {p}: need the ONNX and its card "
                             f"{p.with_suffix('.json').name} beside it")
        site_model = load_model(p)
    models = {"shipped": shipped, "site": site_model, None: None}
    out, plots_root = Path(args.out), Path(args.plots_dir)
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    parts: list[str] = []
    record: dict[str, Any] = {
        "command": " ".join(["python bench/real_bench.py",
                             *(argv if argv is not None else sys.argv[1:])]),
        "config_overrides": config, "detector_config": effective,
        "shipped_model": _display_path(Path(args.shipped_model)),
        "site_model": _display_path(Path(args.site_model)) if args.site_model else None,
        "sites": {}}

    for site in resolve_sites(args.sites, Path(args.synthetic_dir), Path(args.cold_start_dir)):
        if site.synthetic:
            ensure_scene(site.root, args.synthetic_frames, SYNTHETIC_SEED, 960, 540)
        elif site.cold_start:
            ensure_preset_scene(site.root, args.cold_start_preset)
        elif not site.root.is_dir():
            note = f"_{site.name}: skipped, {site.root} not found_"
            print(note + "\n")
            parts.append(note)
            record["sites"][site.name] = {"skipped": str(site.root)}
            continue
        ds = Dataset.open(site.root, annotation_offset=site.annotation_offset)
        sections = [("all", "all", ["shipped", "cold"] if site.cold_start
                     else ["footpoint", "cardboard", "shipped", "cold"])]
        if site.test_section:
            sections.append(("test", "test", ["cardboard", "shipped", "cold"]
                             + (["site"] if site_model is not None else [])))
        rec_site: dict[str, Any] = {"root": _display_path(site.root),
                                    "annotation_offset": site.annotation_offset}
        for sec, split, keys in sections:
            recs: dict[str, dict] = {}
            for k in keys:
                row = ROWS[k]
                label = f"{site.name} {sec}: {row.label}"
                log.info("%s ...", label)
                recs[k] = run_row(ds, split, row, models[row.model], config,
                                  plots_root / site.name / sec / k, args.worst)
                log.info("%s: MODA %.1f (%.0f s)", label, recs[k]["moda"], recs[k]["wall_s"])
            r0 = next(iter(recs.values()))
            what = ("all frames" if split == "all" else
                    f"test split (frames {ds.split('test')[0]}-{ds.split('test')[-1]})")
            title = (f"{site.name}: {what}, {r0['n_frames']} annotated frame sets scored of "
                     f"{r0['frames_replayed']} replayed, {len(ds.calibration.names)} cameras "
                     f"{ds.calibration.cameras[0].width}x{ds.calibration.cameras[0].height}")
            text = table(title, recs)
            ci_lines, ci = interval_lines(recs) if sec == "test" else ([], {})
            if ci_lines:
                text += "\n\n" + "\n".join(ci_lines)
            cold: dict[str, Any] = {}
            if "cold" in recs:
                cold = cold_start_summary(recs)
                pic = plot_cold_start(
                    cold, out / f"cold_start_{site.name}_{sec}.png",
                    f"{site.name} {sec}: per-frame MODA of the first "
                    f"{len(cold['rows']['cold']['frames'])} scored frame sets (from frame "
                    f"{cold['rows']['cold']['frames'][0]})\ncold start (online background) "
                    "vs batch background")
                cold["picture"] = _display_path(pic)
                text += ("\n\n" + "\n".join(cold_start_lines(cold))
                         + f"\n- per-frame MODA picture: `{cold['picture']}`")
            pics = [f"- {r['label']}: worst frames {r['worst_frames']}" for r in recs.values()
                    if r["worst_frames"]]
            if pics:
                text += ("\n\nDiagnosis pictures (" + _display_path(plots_root / site.name / sec)
                         + "/<row>/diag_<frame>.png):\n" + "\n".join(pics))
            print(text + "\n", flush=True)
            parts.append(text)
            rec_site[sec] = {"rows": recs, "moda_intervals": ci, "cold_start": cold}
        record["sites"][site.name] = rec_site

    record["wall_s"] = time.perf_counter() - t_all
    md = ("Real-footage bench (`" + record["command"] + "`), detector defaults of "
          "`dchm.config.DetectorConfig()` at run time"
          + (f" with overrides `{json.dumps(config)}`" if config else "") + ".\n\n"
          + "\n\n".join(parts) + "\n")
    (out / "real_bench.md").write_text(md)
    (out / "real_bench.json").write_text(json.dumps(record, indent=1, default=str))
    log.info("done in %.0f s; wrote %s", record["wall_s"], out / "real_bench.md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
