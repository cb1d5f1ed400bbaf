"""Every command in the README and the user docs runs as written.

A fenced block preceded by ``<!-- doc-test -->`` is run: ``bash`` blocks as they are,
``python`` blocks with this interpreter, one shell session per page (so later blocks see
the files earlier ones wrote), in a temporary folder that mirrors the repository's root
(``models/`` holds the shipped models). ``<!-- doc-test: calibration -->`` before a
``json`` block: the block must be a valid calibration. ``<!-- doc-test: skip REASON -->``:
not run, and the reason is said (installs, long training, data not in this repository).
In a page that takes part, every ``bash`` block is marked one way or the other.

The only change made to the commands: the service's port 8000 becomes a free port, so that
the test never collides with a service already running. Also checked here: no page (nor
the OpenAPI text) names a path outside the repository, and every relative link resolves.
"""

from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
#: Pages whose commands must take part (others join by marking a block).
REQUIRED = ["README.md", "docs/calibration.md", "docs/api.md", "docs/formats.md",
            "docs/troubleshooting.md"]
#: Pages other work adds; links to them may dangle until it lands.
PENDING = {"docs/live.md", "docs/security.md"}

_BLOCK = re.compile(r"(?:<!--\s*doc-test(?P<mark>[^>]*)-->\s*\n)?```(?P<lang>[a-z]*)\n"
                    r"(?P<body>.*?)\n```", re.S)


def _pages() -> list[Path]:
    found = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
    return [p for p in found if p.relative_to(REPO).as_posix() in REQUIRED
            or "<!-- doc-test" in p.read_text()]


def blocks(page: Path) -> list[tuple[str, str, str]]:
    """``(mark, lang, body)`` of each fenced block; mark is ``None`` when unmarked,
    ``""`` to run, ``"skip ..."`` or ``"calibration"``."""
    out = []
    for m in _BLOCK.finditer(page.read_text()):
        mark = m.group("mark")
        out.append((None if mark is None else mark.strip().lstrip(":").strip(),
                    m.group("lang"), m.group("body")))
    return out


def test_every_command_block_is_run_or_says_why_not() -> None:
    for page in _pages():
        for mark, lang, body in blocks(page):
            if lang in ("bash", "sh", "shell"):
                assert mark is not None, (
                    f"{page.name}: a bash block without <!-- doc-test --> or "
                    f"<!-- doc-test: skip REASON -->:\n{body[:200]}")
            if mark and mark.startswith("skip"):
                assert len(mark) > len("skip") + 5, f"{page.name}: skip without a reason"


def test_no_page_names_a_path_outside_the_repository() -> None:
    bad = re.compile(r"\.\./shared|shared/data|DESIGN\.md|/work/|/home/")
    pages = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md")),
             REPO / "service" / "README.md", REPO / "docker" / "README.md",
             REPO / "models" / "README.md"]
    for page in pages:
        for i, line in enumerate(page.read_text().splitlines(), 1):
            assert not bad.search(line), f"{page.relative_to(REPO)}:{i}: {line.strip()}"
    pytest.importorskip("fastapi")
    import json

    from service.main import create_app

    text = json.dumps(create_app().openapi())
    assert not bad.search(text), bad.search(text).group(0)  # type: ignore[union-attr]


def test_relative_links_resolve() -> None:
    link = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")
    for page in [REPO / "README.md", *sorted((REPO / "docs").glob("*.md")),
                 REPO / "docker" / "README.md"]:
        for target in link.findall(page.read_text()):
            if re.match(r"[a-z]+://", target):
                continue
            path = (page.parent / target).resolve()
            rel = path.relative_to(REPO).as_posix() if path.is_relative_to(REPO) else target
            if rel in PENDING:
                continue
            assert path.exists(), f"{page.relative_to(REPO)}: link to {target} (missing)"


def test_readme_is_a_users_readme() -> None:
    text = (REPO / "README.md").read_text()
    assert len(text.splitlines()) <= 260
    assert "make demo" in text and "make test" in text
    assert "pip install '.[service]'" in text
    assert "docs/results.md" in text and "Live from a cold start" in text


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _script(page: Path, port: int) -> tuple[str, int]:
    """The page's runnable blocks as one bash script; (script, number of blocks)."""
    from dchm.calibration import Calibration

    parts = ["set -euo pipefail", "trap 'kill $(jobs -p) 2>/dev/null || true' EXIT"]
    n = 0
    for i, (mark, lang, body) in enumerate(blocks(page)):
        if mark == "calibration":
            Calibration.from_json(body)  # the example is a valid calibration
            continue
        if mark != "":
            continue
        n += 1
        parts.append(f"echo '--- {page.name} block {i + 1} ---' >&2")
        if lang in ("bash", "sh", "shell"):
            parts.append(re.sub(r"\b8000\b", str(port), body))
        elif lang == "python":
            parts.append(f"python - <<'DOC_TEST_PY'\n{body}\nDOC_TEST_PY")
        else:
            raise AssertionError(f"{page.name}: doc-test on a {lang!r} block")
    return "\n".join(parts) + "\n", n


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, str]]:
    """A folder like the repository's root, and an environment whose ``dchm`` and
    ``python`` are this interpreter with this source tree."""
    if shutil.which("curl") is None:
        pytest.skip("curl is not installed")
    pytest.importorskip("fastapi")
    base = tmp_path_factory.mktemp("docs")
    work = base / "repo"
    shutil.copytree(REPO / "models", work / "models")
    bin_ = base / "bin"
    bin_.mkdir()
    for name, cmd in (("dchm", f'"{sys.executable}" -m dchm.cli'),
                      ("python", f'"{sys.executable}"')):  # a venv's python: no symlink
        (bin_ / name).write_text(f'#!/bin/sh\nexec {cmd} "$@"\n')
        (bin_ / name).chmod(0o755)
    env = {k: v for k, v in os.environ.items() if not k.startswith("DCHM_")}
    env.update(PATH=f"{bin_}{os.pathsep}{env.get('PATH', '')}", PYTHONPATH=str(REPO),
               MPLBACKEND="Agg", TQDM_DISABLE="1")
    return work, env


@pytest.mark.parametrize("name", REQUIRED)
def test_page_commands_run_as_written(name: str, root: tuple[Path, dict[str, str]]) -> None:
    work, env = root
    script, n = _script(REPO / name, _free_port())
    assert n > 0, f"{name}: no block is run"
    r = subprocess.run(["bash", "-c", script], cwd=work, env=env, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, (f"{name}: a command failed (exit {r.returncode})\n"
                               f"{r.stdout[-3000:]}\n{r.stderr[-3000:]}")
