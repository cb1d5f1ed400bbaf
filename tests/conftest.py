"""Shared pytest fixtures and helpers (``from conftest import wait_for``)."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path

import pytest


def wait_for(cond: Callable[[], bool], what: str, timeout: float = 20.0) -> None:
    """Poll ``cond`` until true; fail naming ``what`` after ``timeout`` s (a bound on the
    test's running time, not a measurement)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for: {what}")


def _shared_data_dir() -> Path:
    env = os.environ.get("DCHM_SHARED_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The shared fixture folder (``../shared/data``, or ``$DCHM_SHARED_DATA``).

    Skips the test, with the path it looked at, when the folder is absent.
    """
    p = _shared_data_dir()
    if not p.is_dir():
        pytest.skip(f"shared test data not found at {p} (set DCHM_SHARED_DATA to its folder)")
    return p


def _look_at_camera(
    name: str,
    eye: tuple[float, float, float],
    target: tuple[float, float, float],
    *,
    width: int = 160,
    height: int = 90,
    fx: float = 120.0,
    fy: float = 100.0,
    cx: float | None = None,
    cy: float | None = None,
    dist: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0),
):
    """A camera at ``eye`` (metres) looking at ``target``, x right, y down (asymmetric K)."""
    import numpy as np

    from dchm.calibration import Camera

    e, tg = np.asarray(eye, float), np.asarray(target, float)
    z = (tg - e) / np.linalg.norm(tg - e)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    K = np.array([[fx, 0.0, width / 2 - 3.5 if cx is None else cx],
                  [0.0, fy, height / 2 + 2.25 if cy is None else cy],
                  [0.0, 0.0, 1.0]])
    return Camera(name, width, height, K, np.asarray(dist, float), R, -R @ e)


@pytest.fixture(scope="session")
def look_at_camera():
    """Factory ``look_at_camera(name, eye, target, *, width, height, fx, fy, cx, cy, dist)``
    -> :class:`dchm.calibration.Camera` (defaults: 160 x 90 px, fx 120 != fy 100, principal
    point off-centre)."""
    return _look_at_camera
