"""Answers as a stream: a small publish / subscribe bus and the stream machinery's hook-up.

:class:`EventBus` takes each stream answer (:mod:`service.streams`, a plain dict) from
whatever thread produced it and hands it to every subscriber of that scene, each an
``asyncio.Queue`` on the event loop that serves it. A subscriber that reads too slowly
loses its oldest undelivered answers, never the newest (``queue_size`` per subscriber),
so a stuck client costs bounded memory and cannot slow the stream down.

:func:`install` (called from the app's lifespan) puts a
:class:`~service.streams.StreamManager` on ``app.state.streams`` and a bus on
``app.state.events``; :func:`uninstall` stops every stream.
"""

from __future__ import annotations

import asyncio
import json
import threading
import weakref
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

__all__ = ["EventBus", "Subscription", "TooManySubscribers", "format_sse", "install",
           "uninstall", "forget_stream_state", "pop_frame_set"]


class TooManySubscribers(RuntimeError):
    """A scene's (or the service's) subscriber cap is reached (answered 503)."""


class Subscription:
    """One subscriber's place on the bus: ``queue`` gets the scene's answers. Taken by
    :meth:`EventBus.reserve` (counted at once, so a cap holds however many requests
    come together), given back by :meth:`close` (idempotent; also when collected)."""

    def __init__(self, bus: EventBus, scene: str) -> None:
        self.bus = bus
        self.scene = scene
        self.queue: asyncio.Queue = asyncio.Queue(bus.queue_size)
        self.entry = (scene, asyncio.get_running_loop(), self.queue)
        self._closed = False
        weakref.finalize(self, bus._remove, self.entry)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.bus._remove(self.entry)


class EventBus:
    """Per-scene fan-out of stream answers to asyncio subscribers (thread-safe publish).

    ``max_per_scene`` / ``max_total``: subscribers of one scene / of the bus.
    """

    def __init__(self, queue_size: int = 32, max_per_scene: int = 8,
                 max_total: int = 64) -> None:
        self.queue_size = int(queue_size)
        self.max_per_scene = int(max_per_scene)
        self.max_total = int(max_total)
        self._subs: list[tuple[str, asyncio.AbstractEventLoop, asyncio.Queue]] = []
        self._lock = threading.Lock()
        self.last: dict[str, dict[str, Any]] = {}  # newest answer per scene
        self.dropped = 0

    def publish(self, event: dict[str, Any]) -> None:
        """Hand ``event`` (with a ``scene`` key) to that scene's subscribers; any thread."""
        scene = str(event.get("scene"))
        if event.get("type") == "frameset":
            self.last[scene] = event
        with self._lock:
            subs = [(loop, q) for s, loop, q in self._subs if s == scene]
        for loop, q in subs:
            try:
                loop.call_soon_threadsafe(self._offer, q, event)
            except RuntimeError:  # that loop is closed: the subscriber is gone
                pass

    def forget(self, scene: str) -> None:
        """Drop what is kept of a scene (its newest answer): the scene was deleted."""
        self.last.pop(scene, None)

    def _offer(self, q: asyncio.Queue, event: dict[str, Any]) -> None:
        if q.full():
            q.get_nowait()
            self.dropped += 1
        q.put_nowait(event)

    def reserve(self, scene: str) -> Subscription:
        """A place for one subscriber of ``scene`` (call on the event loop that reads it);
        raises :class:`TooManySubscribers` when a cap is reached."""
        with self._lock:
            total = len(self._subs)
            here = sum(1 for s, _, _ in self._subs if s == scene)
            if here >= self.max_per_scene:
                raise TooManySubscribers(f"scene {scene!r} has {here} event subscribers "
                                         f"(setting DCHM_STREAM_MAX_SUBSCRIBERS_PER_SCENE)")
            if total >= self.max_total:
                raise TooManySubscribers(f"{total} event subscribers in all (setting "
                                         "DCHM_STREAM_MAX_SUBSCRIBERS)")
            sub = Subscription(self, scene)
            self._subs.append(sub.entry)
        return sub

    def _remove(self, entry: tuple[str, asyncio.AbstractEventLoop, asyncio.Queue]) -> None:
        with self._lock:
            if entry in self._subs:
                self._subs.remove(entry)

    @asynccontextmanager
    async def subscribe(self, scene: str) -> AsyncIterator[asyncio.Queue]:
        """``async with bus.subscribe(scene) as q: ev = await q.get()``."""
        sub = self.reserve(scene)
        try:
            yield sub.queue
        finally:
            sub.close()

    def subscribers(self, scene: str | None = None) -> int:
        with self._lock:
            return sum(1 for s, _, _ in self._subs if scene is None or s == scene)


def format_sse(event: dict[str, Any]) -> str:
    """One Server-Sent Events message: ``event:`` = the answer's type, ``id:`` = its frame
    set id (so a client can tell where it is), ``data:`` = the JSON."""
    lines = [f"event: {event.get('type', 'message')}"]
    if event.get("frame_set") is not None:
        lines.append(f"id: {event['frame_set']}")
    lines.append("data: " + json.dumps(event, separators=(",", ":")))
    return "\n".join(lines) + "\n\n"


def pop_frame_set(parts: Any, received: float) -> tuple[str | None, float]:
    """Take the optional ``frame_set`` and ``timestamp`` fields out of a ``POST /detect``
    body (:class:`service.forms.Parts`): ``(frame_set, timestamp)`` to echo, the timestamp
    defaulting to ``received`` (UNIX seconds). Raises ``ServiceInputError`` (422) for a
    frame set id over 128 characters or a timestamp that is not a finite number."""
    from .learning import parse_timestamp
    from .runtime import ServiceInputError

    fs, ts = parts.text("frame_set"), parts.text("timestamp")
    for name in ("frame_set", "timestamp"):
        parts.fields.pop(name, None)
        parts.files.pop(name, None)
    if fs is not None and len(fs) > 128:
        raise ServiceInputError("field 'frame_set': at most 128 characters")
    if ts is None:
        return fs, round(received, 6)
    return fs, parse_timestamp(ts)


def install(app: Any, runtime: Any, settings: Any | None = None) -> None:
    """Attach a stream manager and an event bus to ``app.state`` (the lifespan's start)
    and start again the streams the scene store kept. ``settings``: the
    :class:`~service.streams.StreamSettings` (default: from the environment)."""
    from .streams import StreamManager, StreamSettings

    settings = settings or StreamSettings()
    bus = EventBus(max_per_scene=settings.max_subscribers_per_scene,
                   max_total=settings.max_subscribers)
    manager = StreamManager(runtime, settings)
    manager.listeners.append(bus.publish)
    app.state.events = bus
    app.state.streams = manager
    manager.restore()


def forget_stream_state(app: Any, scene: str) -> None:
    """A scene was deleted: its stream stops (it notices by itself; stopped here at once),
    its newest answer and its stream figures are dropped."""
    from .stream_metrics import STREAM_STATS

    manager = getattr(app.state, "streams", None)
    if manager is not None:
        manager.stop(scene)
    bus = getattr(app.state, "events", None)
    if bus is not None:
        bus.forget(scene)
    STREAM_STATS.forget(scene)


def uninstall(app: Any) -> None:
    """Stop every stream (the lifespan's end)."""
    manager = getattr(app.state, "streams", None)
    if manager is not None:
        manager.stop_all()
    app.state.streams = None
