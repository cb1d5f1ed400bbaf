"""The scene registry on disk: :class:`SqliteSceneStore`, a :class:`~service.state.SceneStore`
in an embedded SQLite database (the standard library's ``sqlite3``).

What a restart must bring back is kept, nothing learned: each scene's calibration (JSON),
its registered background frames (lossless PNG per camera), segmenter / depth / method,
DetectorConfig overrides, model names, revision and creation time; and each scene's
stream definition (sources as the request gave them, options). An online background
model a detector learns is not stored: it is learned again from the frames that come.

Every write is one transaction committed before the method returns (WAL journal,
``synchronous=FULL``), so a scene a client was answered for is there after a ``kill -9``
of the service. One connection, serialised by a lock (the store is called from worker
threads). ``open_store(settings)`` picks this store or the in-memory one.
"""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from dchm.calibration import Calibration

from .state import InMemorySceneStore, SceneState, SceneStore, StreamSpec

__all__ = ["SqliteSceneStore", "open_store", "MEMORY", "DB_NAME"]

#: ``state_dir`` value that keeps the registry in memory only.
MEMORY = ":memory:"
#: The database file inside the state folder.
DB_NAME = "scenes.sqlite3"

_SCHEMA = """
CREATE TABLE IF NOT EXISTS scenes (
    scene_id TEXT PRIMARY KEY,
    revision INTEGER NOT NULL,
    created REAL NOT NULL,
    calibration TEXT NOT NULL,
    segmenter TEXT NOT NULL,
    depth TEXT NOT NULL,
    method TEXT NOT NULL,
    config TEXT NOT NULL,
    depth_model TEXT,
    segmentation_model TEXT
);
CREATE TABLE IF NOT EXISTS backgrounds (
    scene_id TEXT NOT NULL REFERENCES scenes(scene_id) ON DELETE CASCADE,
    camera TEXT NOT NULL,
    png BLOB NOT NULL,
    PRIMARY KEY (scene_id, camera)
);
CREATE TABLE IF NOT EXISTS streams (
    scene_id TEXT PRIMARY KEY REFERENCES scenes(scene_id) ON DELETE CASCADE,
    spec TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value INTEGER NOT NULL);
"""


def _png(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError("cannot encode a background frame")
    return buf.tobytes()


def _rgb(png: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError("a stored background frame cannot be decoded")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


class SqliteSceneStore(InMemorySceneStore):
    """A :class:`SceneStore` in ``<folder>/scenes.sqlite3``, bounded to ``max_scenes``.

    The in-memory store's copy is loaded at start and written through (its ``_keep_*``
    hooks), so reads and detections never wait for the disk; a write that fails on disk
    changes nothing in memory either.
    """

    def __init__(self, folder: str | Path, max_scenes: int = 256) -> None:
        super().__init__(max_scenes)
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.path = self.folder / DB_NAME
        self._db = sqlite3.connect(str(self.path), check_same_thread=False,
                                   isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.execute("PRAGMA foreign_keys=ON")
        self._db.executescript(_SCHEMA)
        self._load()

    def _load(self) -> None:
        bgs: dict[str, dict[str, np.ndarray]] = {}
        for sid, cam, png in self._db.execute("SELECT scene_id, camera, png FROM backgrounds"):
            bgs.setdefault(sid, {})[cam] = _rgb(png)
        rows = self._db.execute(
            "SELECT scene_id, revision, created, calibration, segmenter, depth, method, "
            "config, depth_model, segmentation_model FROM scenes ORDER BY scene_id")
        for sid, rev, created, cal, seg, depth, meth, cfg, dm, sm in rows:
            self._scenes[sid] = SceneState(
                scene_id=sid, calibration=Calibration.from_dict(json.loads(cal)),
                backgrounds=bgs.get(sid), segmenter=seg, depth=depth, method=meth,
                config=json.loads(cfg), depth_model=dm, segmentation_model=sm,
                revision=int(rev), created=float(created))
        for sid, spec in self._db.execute("SELECT scene_id, spec FROM streams"):
            self._streams[sid] = json.loads(spec)
        row = self._db.execute("SELECT value FROM meta WHERE key = 'revision'").fetchone()
        stored_max = max((s.revision for s in self._scenes.values()), default=0)
        self._revision = max(int(row[0]) if row else 0, stored_max)

    def _write(self, statements: list[tuple[str, tuple[Any, ...]]]) -> None:
        """Run ``statements`` as one transaction, committed (durably) before returning."""
        cur = self._db.cursor()
        cur.execute("BEGIN IMMEDIATE")
        try:
            for sql, args in statements:
                cur.execute(sql, args)
        except BaseException:
            cur.execute("ROLLBACK")
            raise
        cur.execute("COMMIT")

    # -- the write-through hooks (called under the store's lock) --------------------------
    def _keep_scene(self, stored: SceneState) -> None:
        sid = stored.scene_id
        writes: list[tuple[str, tuple[Any, ...]]] = [
            ("DELETE FROM scenes WHERE scene_id = ?", (sid,)),  # its backgrounds and stream
            ("INSERT INTO scenes VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",  # go with it
             (sid, stored.revision, stored.created, json.dumps(stored.calibration.to_dict()),
              stored.segmenter, stored.depth, stored.method, json.dumps(stored.config),
              stored.depth_model, stored.segmentation_model)),
            ("INSERT OR REPLACE INTO meta VALUES ('revision', ?)", (stored.revision,)),
        ]
        writes += [("INSERT INTO backgrounds VALUES (?, ?, ?)", (sid, cam, _png(img)))
                   for cam, img in (stored.backgrounds or {}).items()]
        self._write(writes)

    def _keep_delete(self, scene_id: str) -> None:
        self._write([("DELETE FROM scenes WHERE scene_id = ?", (scene_id,))])

    def _keep_stream(self, scene_id: str, spec: StreamSpec | None) -> None:
        if spec is None:
            self._write([("DELETE FROM streams WHERE scene_id = ?", (scene_id,))])
        else:
            self._write([("INSERT OR REPLACE INTO streams VALUES (?, ?)",
                          (scene_id, json.dumps(spec)))])

    def close(self) -> None:
        with self._lock:
            self._db.close()


def open_store(state_dir: str | Path | None, max_scenes: int) -> SceneStore:
    """The scene store a setting names: ``None`` or ``":memory:"`` -> in memory only; a
    folder -> :class:`SqliteSceneStore` there (created if missing). A folder that cannot be
    created is an ``OSError``, a database that cannot be used a ``ValueError`` (``dchm
    serve`` prints either as one line and exits 2)."""
    if state_dir is None or str(state_dir) in ("", MEMORY):
        return InMemorySceneStore(max_scenes)
    try:
        return SqliteSceneStore(state_dir, max_scenes)
    except sqlite3.Error as exc:  # a file that is not a database, a locked one
        raise ValueError(f"state folder {state_dir}: {DB_NAME} cannot be used ({exc}); set "
                         "DCHM_STATE_DIR to another folder, or ':memory:'") from None
