"""Which frame sets update a scene's learned state, decided in one place.

A scene whose segmenter learns (the online background model, or registered backgrounds with
``bg_adapt``) changes its answers with every frame set it learns from. So that the state
means one thing, every frame set of a scene, from ``POST /detect`` or from its stream, goes
through one :class:`LearningOrder` (kept with the scene's detector), checked under the
scene's lock together with the detection and the bookkeeping (:func:`service.runtime.run_detector`):

1. **Order key.** A request's key is its ``timestamp`` field (seconds) when given, else its
   ``frame_set`` field when that is an integer, else it has none. A stream's key is its own
   frame order (frame index for ``index`` sync, stream seconds for ``time`` sync).
2. **Older or repeated: answered, not learned.** A frame set whose key is at most the last
   learned key of the same clock is detected with ``learn=False`` (``older`` or ``repeat``).
3. **Asked not to.** ``learn=false`` (form field): answered, not learned (``asked``).
4. **No key: learned**, in the order the requests reach the detector.

Keys are compared within one clock only (:attr:`OrderKey.clock`: ``timestamp``,
``frame_set``, ``stream:<n>`` for the n-th stream session): client timestamps, client frame
numbers and a stream's frame indices are not on one scale, so none of them blocks another.
A scene registered again gets a new detector and so a new, empty order.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import Any, Literal

from .errors import ServiceInputError

__all__ = [
    "NotLearned",
    "OrderKey",
    "LearnRequest",
    "Verdict",
    "LearningOrder",
    "order_key",
    "parse_learn",
    "parse_timestamp",
    "learn_request",
]

#: Why a frame set was answered without being learned from.
#: older: its key is below the last learned one; repeat: equal to it; asked: ``learn=false``;
#: not_learning: the scene does not learn (a fixed background, given masks, YOLO-seg).
NotLearned = Literal["older", "repeat", "asked", "not_learning"]

_TRUE = ("true", "1", "yes", "on")
_FALSE = ("false", "0", "no", "off")


@dataclass(frozen=True)
class OrderKey:
    """Where a frame set sits in time: ``value`` on the scale of ``clock``.

    clock: ``"timestamp"`` (the request's ``timestamp`` field, seconds), ``"frame_set"``
    (its integer ``frame_set`` field) or ``"stream:<n>"`` (a stream session's frame index,
    or stream seconds). Keys of different clocks are never compared.
    """

    clock: str
    value: float


@dataclass(frozen=True)
class LearnRequest:
    """What a frame set asks of the scene's learned state: its order key (``None`` = none,
    learned in arrival order) and whether it may be learned from at all (``learn``)."""

    key: OrderKey | None = None
    learn: bool = True


@dataclass(frozen=True)
class Verdict:
    """learn: whether the detector learns from this frame set; reason: why not."""

    learn: bool
    reason: NotLearned | None = None


def parse_learn(value: str | None) -> bool:
    """The ``learn`` form field: ``true``/``false`` (also 1/0, yes/no, on/off; any case);
    absent = true. Raises :class:`ServiceInputError` (422) for anything else."""
    if value is None:
        return True
    v = value.strip().lower()
    if v in _TRUE:
        return True
    if v in _FALSE:
        return False
    raise ServiceInputError(f"field 'learn': expected true or false, got {value[:32]!r}")


def parse_timestamp(text: str) -> float:
    """The ``timestamp`` field: seconds, a finite number. Raises :class:`ServiceInputError`
    (422) for anything else."""
    try:
        t = float(text)
    except ValueError:
        t = math.nan
    if not math.isfinite(t):
        raise ServiceInputError(f"field 'timestamp': expected seconds as a number, got "
                                f"{text[:32]!r}")
    return t


def order_key(frame_set: str | None, timestamp: str | None) -> OrderKey | None:
    """The order key of a request from its ``frame_set`` and ``timestamp`` fields (text as
    sent): the timestamp (seconds) when given, else the frame set when it is an integer,
    else ``None``. Raises :class:`ServiceInputError` for a timestamp that is not a finite
    number (:func:`parse_timestamp`, the rule :func:`service.events.pop_frame_set` echoes by)."""
    if timestamp is not None:
        return OrderKey("timestamp", parse_timestamp(timestamp))
    if frame_set is not None and len(frame_set) <= 18:
        try:
            return OrderKey("frame_set", float(int(frame_set)))
        except ValueError:
            return None
    return None


def learn_request(parts: Any) -> LearnRequest:
    """The :class:`LearnRequest` of a ``POST /detect`` body (:class:`service.forms.Parts`):
    its ``frame_set``, ``timestamp`` and ``learn`` fields, read, not removed."""
    return LearnRequest(order_key(parts.text("frame_set"), parts.text("timestamp")),
                        parse_learn(parts.text("learn")))


class LearningOrder:
    """The last learned key of each clock of one scene's detector.

    :meth:`judge` and :meth:`commit` are called under the scene's lock, around its
    ``detect``, so that two frame sets cannot both pass the check before either is learned;
    :meth:`snapshot` may be called from anywhere.
    """

    def __init__(self) -> None:
        self._last: dict[str, float] = {}
        self._guard = threading.Lock()  # snapshot() against commit() only

    def judge(self, request: LearnRequest | None, *, learns: bool = True) -> Verdict:
        """Whether the frame set of ``request`` is learned from (``learns``: whether the
        scene's detector learns at all)."""
        req = request or LearnRequest()
        if not learns:
            return Verdict(False, "not_learning")
        if not req.learn:
            return Verdict(False, "asked")
        if req.key is not None:
            last = self._last.get(req.key.clock)
            if last is not None and req.key.value < last:
                return Verdict(False, "older")
            if last is not None and req.key.value == last:
                return Verdict(False, "repeat")
        return Verdict(True)

    def commit(self, request: LearnRequest | None) -> None:
        """Record that the frame set of ``request`` was learned (its key, when it has one,
        is now the last learned one of its clock)."""
        if request is not None and request.key is not None:
            with self._guard:
                self._last[request.key.clock] = request.key.value

    def snapshot(self) -> dict[str, float]:
        """Clock -> the last learned key (e.g. ``{"frame_set": 41.0}``)."""
        with self._guard:
            return dict(self._last)
