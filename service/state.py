"""Per-scene state behind one small interface (DESIGN.md, "Growing past one machine").

A *scene* is a registered site: its calibration, optional background frames, the
segmenter / depth / method choice and DetectorConfig overrides. Everything else in a
request is a pure function of its input, so a replica needs only this state to serve a
scene. :class:`InMemorySceneStore` keeps it in one process today; a shared store (Redis,
a database) implements the same :class:`SceneStore` protocol later, and a deployment routes
each scene id to one replica (hash on the id) or shares the store.

Learned state that changes per request (an online background model) lives in the
detector the runtime builds from a scene (see :mod:`service.runtime`), keyed by the scene's
``revision``; a shared store would persist it through :meth:`SceneStore.put` as well.
"""

from __future__ import annotations

import copy
import re
import threading
import time
from dataclasses import dataclass, field, replace
from typing import Any, Protocol, runtime_checkable

import numpy as np

from dchm.calibration import Calibration

from .choices import DepthKind as Depth
from .choices import Method, Segmenter

__all__ = [
    "SCENE_ID_PATTERN",
    "SceneState",
    "SceneStore",
    "InMemorySceneStore",
    "SceneStoreFull",
    "valid_scene_id",
    "NAME_PATTERN",
    "MAX_NAME_CHARS",
    "valid_name",
    "StreamSpec",
]

#: Longest scene id or camera name, characters.
MAX_NAME_CHARS = 64
#: The one pattern of scene ids and camera names: 1 to 64 of letters, digits, ``_``, ``-``
#: (they become URL path segments, part names, log fields and metric labels).
NAME_PATTERN = rf"^[A-Za-z0-9_-]{{1,{MAX_NAME_CHARS}}}$"
SCENE_ID_PATTERN = NAME_PATTERN
_NAME_RE = re.compile(NAME_PATTERN)

#: A stored stream definition: ``{"sources": {camera: source}, "options": {...}}``.
StreamSpec = dict[str, Any]


def valid_name(name: object) -> bool:
    """Whether ``name`` is a valid scene id / camera name (:data:`NAME_PATTERN`)."""
    return isinstance(name, str) and bool(_NAME_RE.fullmatch(name))


def valid_scene_id(scene_id: str) -> bool:
    return valid_name(scene_id)


class SceneStoreFull(RuntimeError):
    """The store holds its maximum number of scenes."""


@dataclass(frozen=True, eq=False)
class SceneState:
    """What a replica must know to serve one scene.

    Attributes
    ----------
    scene_id: the id (``SCENE_ID_PATTERN``).
    calibration: the site's cameras and ground area (metres).
    backgrounds: camera name -> (H, W, 3) uint8 RGB empty-site frame, or ``None``
        (then the background segmenter learns an online model from the posted frames).
    segmenter, depth, method: the choices for this scene.
    config: DetectorConfig overrides as nested JSON (``{"clustering": {"eps": 0.3}}``).
    depth_model: name of the scene's depth model in the model folder (``None``: the
        service's default model).
    segmentation_model: name of an ONNX segmentation model in the folder (segmenter onnx).
    revision: increases on every ``put`` of the same id (detector caches key on it).
    created: UNIX time of this revision.
    """

    scene_id: str
    calibration: Calibration
    backgrounds: dict[str, np.ndarray] | None
    segmenter: Segmenter
    depth: Depth
    method: Method
    config: dict[str, Any] = field(default_factory=dict)
    depth_model: str | None = None
    segmentation_model: str | None = None
    revision: int = 0
    created: float = field(default_factory=time.time)

    def stored(self, revision: int) -> SceneState:
        """This scene as a store keeps it: its own copy of the config, ``revision``, and
        the time it was stored as ``created``."""
        return replace(self, config=dict(self.config), revision=int(revision),
                       created=time.time())


@runtime_checkable
class SceneStore(Protocol):
    """Where scenes and their stream definitions live. Implementations must be safe to
    call from several threads, and a write must be durable when it returns (a service
    answers after it)."""

    def get(self, scene_id: str) -> SceneState | None: ...

    def put(self, state: SceneState) -> SceneState:
        """Store ``state`` (replacing one with the same id); returns it with its revision."""
        ...

    def delete(self, scene_id: str) -> bool:
        """Forget a scene and its stream definition."""
        ...

    def ids(self) -> list[str]: ...

    def __len__(self) -> int: ...

    def put_stream(self, scene_id: str, spec: StreamSpec) -> None:
        """Keep the stream definition of a scene (replacing its previous one)."""
        ...

    def delete_stream(self, scene_id: str) -> None: ...

    def streams(self) -> dict[str, StreamSpec]:
        """Scene id -> stream definition, for every scene that has one."""
        ...


class InMemorySceneStore:
    """A :class:`SceneStore` in this process's memory, bounded to ``max_scenes``.

    A store that also keeps the registry elsewhere (:class:`~service.persistence.
    SqliteSceneStore`) overrides the ``_keep_*`` hooks: each is called under the lock,
    before memory changes, and a write it refuses (raises) changes nothing.
    """

    def __init__(self, max_scenes: int = 256) -> None:
        self._scenes: dict[str, SceneState] = {}
        self._streams: dict[str, StreamSpec] = {}
        self._lock = threading.Lock()
        self._max = int(max_scenes)
        self._revision = 0

    # -- where else the registry is kept (nowhere here) -----------------------------------
    def _keep_scene(self, stored: SceneState) -> None:
        """``stored`` replaces any scene of its id (and that scene's stream)."""

    def _keep_delete(self, scene_id: str) -> None:
        """The scene and its stream definition are gone."""

    def _keep_stream(self, scene_id: str, spec: StreamSpec | None) -> None:
        """The scene's stream definition is ``spec`` (``None``: none)."""

    # -- the protocol ---------------------------------------------------------------------
    def get(self, scene_id: str) -> SceneState | None:
        with self._lock:
            return self._scenes.get(scene_id)

    def put(self, state: SceneState) -> SceneState:
        with self._lock:
            if state.scene_id not in self._scenes and len(self._scenes) >= self._max:
                raise SceneStoreFull(
                    f"scene store full ({self._max} scenes); delete one before adding "
                    f"{state.scene_id!r}"
                )
            stored = state.stored(self._revision + 1)
            self._keep_scene(stored)
            self._revision = stored.revision
            self._scenes[state.scene_id] = stored
            self._streams.pop(state.scene_id, None)  # a new revision stops its stream
            return stored

    def delete(self, scene_id: str) -> bool:
        with self._lock:
            if scene_id not in self._scenes:
                return False
            self._keep_delete(scene_id)
            self._streams.pop(scene_id, None)
            del self._scenes[scene_id]
            return True

    def put_stream(self, scene_id: str, spec: StreamSpec) -> None:
        spec = copy.deepcopy(dict(spec))
        with self._lock:
            if scene_id in self._scenes:
                self._keep_stream(scene_id, spec)
                self._streams[scene_id] = spec

    def delete_stream(self, scene_id: str) -> None:
        with self._lock:
            if scene_id in self._streams:
                self._keep_stream(scene_id, None)
                del self._streams[scene_id]

    def streams(self) -> dict[str, StreamSpec]:
        with self._lock:
            return copy.deepcopy(self._streams)

    def ids(self) -> list[str]:
        with self._lock:
            return sorted(self._scenes)

    def __len__(self) -> int:
        with self._lock:
            return len(self._scenes)
