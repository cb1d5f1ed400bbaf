"""Live input for a registered scene: one video source per camera, frame sets, tracks.

A :class:`StreamSession` reads every camera of a scene in its own thread
(:class:`CameraReader`, OpenCV's FFmpeg backend: video files, ``rtsp://``, ``http://``),
groups the cameras' frames into frame sets, runs each set through the same code as
``POST /detect`` (:func:`service.detection.detect_parts`), gives the detections track ids
(:class:`dchm.tracking.Tracker`) and hands each answer to its listeners (the event stream
of :mod:`service.events`, the ``dchm run`` progress line).

**Grouping** (``StreamOptions.sync``):

* ``index``: frame *k* of every camera forms frame set *k* (video files that start
  together; exact, tolerance 0 frames).
* ``time``: each frame is stamped with its arrival time; a set is, for the camera whose
  newest frame is the oldest, that frame plus every other camera's frame nearest to it
  in time, all within ``tolerance_s`` (default 0.1 s, below half the frame period of a
  5 fps camera). A live camera whose frame has not come yet is waited for up to
  ``late_s`` (0.5 s), then the set goes on without it. ``auto`` = ``index`` when every
  source is a file, else ``time``.

**Backlog** (``StreamOptions.policy``): ``newest`` processes the newest complete set and
counts the sets it passed over (``skipped``); each camera keeps at most ``buffer`` frames,
the oldest dropped first, so memory and frame-to-answer latency stay bounded however far
the cameras outpace the detector. ``all`` (video files, ``index`` sync) processes every
frame set: the readers wait for the detector instead (what ``dchm run`` does by default,
so a file gives the same answers as a replay of its frames).

**Cameras that drop out**: a camera with no new frame for ``stall_s`` seconds is
``stalled``; a source that fails or ends is ``reconnecting`` (URLs: reopened every
``reconnect_s`` seconds, without end) or ``ended`` (files). Frame sets are then made of the
cameras that remain (at least ``min_cameras``), detected with a detector built on those
cameras' calibration, and a camera whose frames come again is taken back in. Every state
is in :meth:`StreamSession.status` (``GET /scenes/{id}/streams``, ``/health``).
"""

from __future__ import annotations

import itertools
import logging
import math
import os
import re
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Literal, Protocol

import cv2
import numpy as np
from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from dchm.calibration import Calibration
from dchm.geometry import in_image, project
from dchm.tracking import Tracker, TrackerConfig

from .forms import Parts
from .learning import LearnRequest, OrderKey
from .mjpeg import MjpegCapture
from .runtime import Prepared, Runtime, ServiceInputError, run_detector
from .sources import URL_SCHEMES, SourcePolicy, SourceRefused, is_hls
from .state import SceneState
from .stream_metrics import STREAM_STATS

__all__ = [
    "StreamSettings",
    "StreamOptions",
    "StreamError",
    "StreamConflict",
    "Capture",
    "open_capture",
    "CameraReader",
    "Frame",
    "StreamSession",
    "StreamManager",
    "resolve_sources",
    "redact",
    "service_opener",
    "guarded",
    "stream_bytes",
]

log = logging.getLogger(__name__)

_SESSION_IDS = itertools.count(1)  # order clocks of stream sessions (service.learning)
CameraState = Literal["connecting", "live", "stalled", "reconnecting", "ended", "failed"]


class StreamError(ServiceInputError):
    """A stream that cannot be started as asked (answered 422 / 409 with this message)."""


class StreamSettings(BaseSettings):
    """Stream settings (environment ``DCHM_STREAM_<FIELD>``); every stream limit is here.

    files_dir: folder whose video files ``POST /scenes/{id}/streams`` may name (relative
        names only; ``None`` = the API accepts URLs only, since no request may make the
        service open a path it sends). ``dchm run`` reads any file it is given.
    allow: the camera hosts and networks URL sources may reach, separated by commas or
        spaces (``10.0.0.0/24, 192.0.2.7, cam1.site.lan``); empty (the default) = no URL
        source at all (see :mod:`service.sources`). Checked after DNS resolution, on
        every (re)connect.
    allow_hls: HLS playlists (``.m3u8``) allowed; FFmpeg then fetches the URLs a playlist
        lists from whatever host it names, so only for trusted cameras.
    tls_verify: check the certificate of ``https://`` cameras.
    max_streams: streams running at once; one more is refused with 409.
    max_part_bytes: largest MJPEG part (one JPEG frame) read from an HTTP camera, bytes.
    max_stream_mb: memory one stream's frames may hold, MiB: per camera W x H x 3 bytes
        times (``buffer`` + the 8 kept for the live page + 2 in flight), plus two parts
        of ``max_part_bytes`` per HTTP camera (estimated before starting; 422 beyond).
    max_total_stream_mb: the same for every running stream together, MiB (409 beyond).
    min_reconnect_s: the shortest ``reconnect_s`` a stream may ask for, seconds (a camera
        URL is not hammered); every time option is finite and at most ``max_time_s``.
    max_time_s: the longest ``stall_s`` / ``reconnect_s`` / ``tolerance_s`` / ``late_s``,
        seconds.
    open_timeout_s: connect and read time-out of a camera source, seconds.
    max_subscribers_per_scene, max_subscribers: event stream subscribers of one scene /
        of the service (503 beyond).
    """

    model_config = SettingsConfigDict(env_prefix="DCHM_STREAM_", extra="ignore")

    files_dir: Path | None = None
    allow: str = ""
    allow_hls: bool = False
    tls_verify: bool = True
    max_streams: int = Field(4, ge=1, le=256)
    max_part_bytes: int = Field(8 * 1024 * 1024, ge=1024, le=256 * 1024 * 1024)
    max_stream_mb: float = Field(256.0, gt=0)
    max_total_stream_mb: float = Field(1024.0, gt=0)
    min_reconnect_s: float = Field(0.5, gt=0, le=3600)
    max_time_s: float = Field(3600.0, gt=0, le=86400)
    open_timeout_s: float = Field(5.0, gt=0, le=120)
    max_subscribers_per_scene: int = Field(8, ge=1, le=4096)
    max_subscribers: int = Field(64, ge=1, le=65536)

    @field_validator("files_dir", mode="before")
    @classmethod
    def _empty_is_none(cls, v: object) -> object:
        return None if v == "" else v

    @field_validator("allow")
    @classmethod
    def _allow_list(cls, v: str) -> str:
        SourcePolicy.from_text(v)  # a bad entry is a bad setting, named at start
        return v

    def policy(self) -> SourcePolicy:
        """The URL allow list (:class:`service.sources.SourcePolicy`)."""
        return SourcePolicy.from_text(self.allow, allow_hls=self.allow_hls)


@dataclass(frozen=True)
class StreamOptions:
    """How a stream session reads, groups and paces (see the module notes).

    sync: ``auto`` | ``index`` | ``time``. tolerance_s: ``time`` sync, largest spread of
    one set's frame times, seconds. late_s: ``time`` sync, how long after the reference
    frame came a set waits for a live camera whose frame has not come yet (network
    delivery is bursty), seconds. policy: ``newest`` | ``all``. buffer: frames kept per
    camera. realtime: read video files at their frame rate (default: yes for ``newest``,
    no for ``all``); URLs come at their own pace. loop: start a file again at its end.
    stall_s: seconds without a frame after which a camera is ``stalled``. reconnect_s:
    seconds between attempts to reopen a URL. min_cameras: fewest cameras a frame set may
    have. max_frame_sets: stop after this many processed sets (``None`` = until stopped or
    every file ended). tracker: :class:`dchm.tracking.TrackerConfig` overrides.
    """

    sync: Literal["auto", "index", "time"] = "auto"
    tolerance_s: float = 0.1
    late_s: float = 0.5
    policy: Literal["newest", "all"] = "newest"
    buffer: int = 4
    realtime: bool | None = None
    loop: bool = False
    stall_s: float = 2.0
    reconnect_s: float = 1.0
    min_cameras: int = 1
    max_frame_sets: int | None = None
    tracker: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        def num(v: Any) -> bool:
            return isinstance(v, (int, float)) and not isinstance(v, bool) and \
                math.isfinite(v)

        def count(v: Any, lo: int) -> bool:
            return isinstance(v, int) and not isinstance(v, bool) and v >= lo

        checks = [("sync", self.sync in ("auto", "index", "time")),
                  ("policy", self.policy in ("newest", "all")),
                  ("tolerance_s", num(self.tolerance_s) and self.tolerance_s >= 0),
                  ("late_s", num(self.late_s) and self.late_s >= 0),
                  ("buffer", count(self.buffer, 1) and self.buffer <= 256),
                  ("stall_s", num(self.stall_s) and self.stall_s > 0),
                  ("reconnect_s", num(self.reconnect_s) and self.reconnect_s > 0),
                  ("min_cameras", count(self.min_cameras, 1)),
                  ("max_frame_sets", self.max_frame_sets is None or
                   count(self.max_frame_sets, 1)),
                  ("realtime", self.realtime in (None, True, False)),
                  ("loop", isinstance(self.loop, bool)),
                  ("tracker", isinstance(self.tracker, Mapping))]
        bad = [name for name, ok in checks if not ok]
        if bad:
            raise StreamError(f"stream options: bad value for {bad}: "
                              f"{ {b: getattr(self, b) for b in bad} }")
        try:
            TrackerConfig.from_dict(dict(self.tracker))
        except (TypeError, ValueError) as exc:
            raise StreamError(f"stream options: tracker: {exc}") from None

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None) -> StreamOptions:
        """Options by field name; raises :class:`StreamError` naming a bad one."""
        if d is not None and not isinstance(d, Mapping):
            raise StreamError(f"stream options: expected an object, got {type(d).__name__}")
        d = dict(d or {})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise StreamError(f"stream options: unknown fields {unknown}; known: "
                              f"{sorted(known)}")
        try:
            return cls(**d)
        except TypeError as exc:  # a value of the wrong type, e.g. "stall_s": "soon"
            raise StreamError(f"stream options: {exc}") from None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def check_limits(self, settings: StreamSettings, cameras: int) -> None:
        """The bounds that depend on the service and the scene: ``min_cameras`` at most
        the scene's cameras, ``reconnect_s`` at least ``min_reconnect_s``, every time at
        most ``max_time_s``. Raises :class:`StreamError` naming the option and setting."""
        if self.min_cameras > cameras:
            raise StreamError(f"stream options: min_cameras {self.min_cameras} is more than "
                              f"the scene's {cameras} cameras")
        if self.reconnect_s < settings.min_reconnect_s:
            raise StreamError(f"stream options: reconnect_s {self.reconnect_s:g} is below the "
                              f"floor of {settings.min_reconnect_s:g} s (setting "
                              "DCHM_STREAM_MIN_RECONNECT_S)")
        for name in ("tolerance_s", "late_s", "stall_s", "reconnect_s"):
            v = getattr(self, name)
            if v > settings.max_time_s:
                raise StreamError(f"stream options: {name} {v:g} is more than "
                                  f"{settings.max_time_s:g} s (setting DCHM_STREAM_MAX_TIME_S)")


# -- sources --------------------------------------------------------------------------------
#: Longest source (URL or file name), characters.
MAX_SOURCE_CHARS = 2048
_FILE_NAME = re.compile(r"^[^\x00-\x1f\x7f]+$")


def is_url(source: str) -> bool:
    return bool(re.match(r"^[a-zA-Z][a-zA-Z0-9+.-]*://", source))


def redact(source: str) -> str:
    """A source as shown in status: a URL's password replaced by ``***``."""
    return re.sub(r"^([a-zA-Z][a-zA-Z0-9+.-]*://[^/:@]*):[^/@]*@", r"\1:***@", source)


def resolve_sources(sources: Mapping[str, str], calibration: Calibration, *,
                    files_dir: Path | None, allow_any_file: bool = False,
                    policy: SourcePolicy | None = None) -> dict[str, str]:
    """Check a camera -> source map against the scene and the settings.

    A URL must pass ``policy`` (:meth:`SourcePolicy.check`: allowed host after DNS
    resolution, no user-info, no control characters; ``None`` = nothing allowed). A file
    is a name relative to ``files_dir`` (no ``..``, must exist). ``allow_any_file`` is the
    local operator's command line (``dchm run``): any file, any URL of
    :data:`~service.sources.URL_SCHEMES`. Every camera of the calibration needs a source.
    Raises :class:`StreamError` naming what is wrong.
    """
    if not isinstance(sources, Mapping) or not sources:
        raise StreamError("sources: expected an object camera name -> video file or URL")
    names = calibration.names
    missing = [c for c in names if c not in sources]
    extra = sorted(str(k)[:64] for k in set(sources) - set(names))[:16]
    if missing or extra:
        raise StreamError(f"sources: cameras {names} need one source each; missing {missing}"
                          f", unknown {extra}")
    out: dict[str, str] = {}
    for cam in names:
        src = sources[cam]
        if not isinstance(src, str) or not src.strip() or len(src) > MAX_SOURCE_CHARS:
            raise StreamError(f"sources[{cam!r}]: expected a file name or URL string of at "
                              f"most {MAX_SOURCE_CHARS} characters")
        if is_url(src):
            try:
                if allow_any_file:
                    scheme = src.split("://", 1)[0].lower()
                    if scheme not in URL_SCHEMES:
                        raise SourceRefused(f"scheme {scheme!r} not allowed; use one of "
                                            f"{list(URL_SCHEMES)}")
                else:
                    (policy or SourcePolicy()).check(src)
            except SourceRefused as exc:
                raise StreamError(f"sources[{cam!r}]: {exc}") from None
            out[cam] = src
            continue
        src = src.strip()
        if allow_any_file:
            p = Path(src)
        else:
            if files_dir is None:
                raise StreamError(f"sources[{cam!r}]: file sources are disabled for the API "
                                  "(set DCHM_STREAM_FILES_DIR to a folder of videos); give an "
                                  "rtsp:// or http:// URL")
            rel = Path(src)
            if rel.is_absolute() or ".." in rel.parts or not _FILE_NAME.match(src):
                raise StreamError(f"sources[{cam!r}]: {src[:80]!r} must be a name inside the "
                                  "stream files folder (no absolute path, no '..', printable "
                                  "characters)")
            p = Path(files_dir) / rel
        if not p.is_file():
            raise StreamError(f"sources[{cam!r}]: no such video file {src[:80]!r}")
        out[cam] = str(p)
    return out


class Capture(Protocol):
    """What a reader needs of ``cv2.VideoCapture`` (tests hand in their own)."""

    def isOpened(self) -> bool: ...  # noqa: N802

    def read(self) -> tuple[bool, np.ndarray | None]: ...

    def get(self, prop: int) -> float: ...

    def release(self) -> None: ...


Opener = Callable[[str], Capture]


def open_capture(source: str) -> Capture:
    """``cv2.VideoCapture(source, CAP_FFMPEG)`` with bounded open / read time-outs for URLs
    (the local operator's ``dchm run``: whatever FFmpeg reads)."""
    if is_url(source):
        params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, 5000, cv2.CAP_PROP_READ_TIMEOUT_MSEC, 5000]
        return cv2.VideoCapture(source, cv2.CAP_FFMPEG, params)
    return cv2.VideoCapture(source, cv2.CAP_FFMPEG)


#: FFmpeg protocols a source of each kind may use (OpenCV passes
#: ``OPENCV_FFMPEG_CAPTURE_OPTIONS`` to ``avformat_open_input``): a file cannot reach the
#: network, an RTSP camera cannot be turned into an HTTP fetch.
FFMPEG_PROTOCOLS = {"file": "file", "rtsp": "rtsp,rtp,udp,tcp",
                    "rtsps": "rtsp,rtsps,rtp,udp,tcp,tls",
                    "hls": "http,https,tcp,tls,crypto,hls"}
_FFMPEG_ENV = "OPENCV_FFMPEG_CAPTURE_OPTIONS"
_ffmpeg_lock = threading.Lock()


def ffmpeg_capture(source: str, protocols: str, timeout_s: float = 5.0) -> Capture:
    """``cv2.VideoCapture`` restricted to ``protocols`` (FFmpeg's ``protocol_whitelist``).
    The option travels in the process environment, so opens are serialised."""
    ms = int(timeout_s * 1000)
    params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, ms, cv2.CAP_PROP_READ_TIMEOUT_MSEC, ms]
    with _ffmpeg_lock:
        old = os.environ.get(_FFMPEG_ENV)
        os.environ[_FFMPEG_ENV] = f"protocol_whitelist;{protocols}"
        try:
            return cv2.VideoCapture(source, cv2.CAP_FFMPEG, params)
        finally:
            if old is None:
                os.environ.pop(_FFMPEG_ENV, None)
            else:
                os.environ[_FFMPEG_ENV] = old


def service_opener(settings: StreamSettings, policy: SourcePolicy,
                   max_pixels: int | None = None) -> Opener:
    """How the service opens a source it was asked for. A URL passes ``policy`` first,
    on every (re)connect, and the checked address is what is opened: ``http(s)://`` by
    :class:`service.mjpeg.MjpegCapture` (no redirects, bounded parts, at most
    ``max_pixels`` per frame; TLS checked against the URL's host), RTSP and (allowed)
    HLS by FFmpeg restricted to their protocols; files by FFmpeg with the ``file``
    protocol only. A refusal raises :class:`~service.sources.SourceRefused`."""

    def open_source(source: str) -> Capture:
        if not is_url(source):
            return ffmpeg_capture(source, FFMPEG_PROTOCOLS["file"], settings.open_timeout_s)
        checked = policy.check(source)
        p = checked.parsed
        if is_hls(p.target):
            return ffmpeg_capture(checked.url, FFMPEG_PROTOCOLS["hls"],
                                  settings.open_timeout_s)
        if p.scheme in ("http", "https"):
            return MjpegCapture(p, address=checked.address,
                                host_header=source.split("://", 1)[1].split("/", 1)[0],
                                max_part_bytes=settings.max_part_bytes, max_pixels=max_pixels,
                                timeout_s=settings.open_timeout_s,
                                tls_verify=settings.tls_verify)
        return ffmpeg_capture(checked.url, FFMPEG_PROTOCOLS[p.scheme], settings.open_timeout_s)

    return open_source


def guarded(policy: SourcePolicy, opener: Opener) -> Opener:
    """Any ``opener`` (a test's fake, say) behind the policy as :func:`service_opener`
    is: every (re)connect of a URL checks it again (DNS included) and ``opener`` gets the
    URL with the checked address; a refusal raises
    :class:`~service.sources.SourceRefused` (the camera keeps ``reconnecting``)."""

    def open_checked(source: str) -> Capture:
        if not is_url(source):
            return opener(source)
        return opener(policy.check(source).url)

    return open_checked


def stream_bytes(calibration: Calibration, sources: Mapping[str, str], buffer: int,
                 max_part_bytes: int) -> int:
    """What one stream's frames may hold, bytes: per camera W x H x 3 times (``buffer`` +
    the frame sets kept for the live page + 2 in flight), plus two MJPEG parts per HTTP
    camera (the part being read and the buffer around it)."""
    total = 0
    for cam in calibration.cameras:
        total += cam.width * cam.height * 3 * (buffer + StreamSession.FRAME_SETS_KEPT + 2)
        src = sources.get(cam.name, "")
        if is_url(src) and src.split("://", 1)[0].lower() in ("http", "https"):
            total += 2 * max_part_bytes
    return total


# -- one camera ------------------------------------------------------------------------------
@dataclass(frozen=True)
class Frame:
    """index: frames read from this source so far - 1 (files: the frame number); t:
    arrival time (``time.monotonic``); wall: the same as UNIX time; image: RGB uint8."""

    index: int
    t: float
    wall: float
    image: np.ndarray = field(repr=False)


class CameraReader(threading.Thread):
    """Reads one camera's source into a small buffer of :class:`Frame` (a thread).

    ``blocking``: wait while the buffer is full (policy ``all``) instead of dropping the
    oldest frame. ``realtime``: pace a file at its frame rate. The reader reopens a URL
    after a failure, every ``reconnect_s`` seconds, until stopped; a file ends (or starts
    over with ``loop``).
    """

    def __init__(self, name: str, source: str, options: StreamOptions, *, blocking: bool,
                 realtime: bool, cond: threading.Condition, expect: tuple[int, int],
                 opener: Callable[[str], Capture] = open_capture, scene: str = "") -> None:
        super().__init__(name=f"dchm-cam-{name}", daemon=True)
        self.camera = name
        self.source = source
        self.url = is_url(source)
        self.options = options
        self.blocking = blocking
        self.realtime = realtime and not self.url
        self.cond = cond
        self.expect = expect  # (width, height) of the calibration
        self.opener = opener
        self.scene = scene
        self.buffer: deque[Frame] = deque()
        self.state: CameraState = "connecting"
        self.frames_read = 0
        self.frames_skipped = 0
        self.reconnects = 0
        self.error: str | None = None
        self.last_t: float | None = None
        self._halt = threading.Event()
        self._index = 0
        self.fps = 0.0
        self.last_used = -1  # index of the newest frame put in a frame set

    def stop(self) -> None:
        self._halt.set()
        with self.cond:
            self.cond.notify_all()

    # The state the assembler sees: a live camera without a frame for stall_s is stalled.
    def current_state(self, now: float | None = None) -> CameraState:
        now = time.monotonic() if now is None else now
        if self.state == "live" and self.last_t is not None and \
                now - self.last_t > self.options.stall_s:
            return "stalled"
        return self.state

    def _fail(self, msg: str) -> None:
        self.error = msg
        log.warning("camera %s (%s): %s", self.camera, redact(self.source), msg)

    def run(self) -> None:
        opts = self.options
        while not self._halt.is_set():
            why = "cannot open the source"
            try:
                cap: Capture | None = self.opener(self.source)
            except Exception as exc:  # refused by the policy (again), or unreachable
                cap, why = None, f"cannot open the source: {exc}"
            if cap is None or not cap.isOpened():
                if cap is not None:
                    why = _why(cap, why)
                    cap.release()
                self._fail(why)
                if not self.url:
                    self._set_state("failed")
                    return
                self._set_state("reconnecting")
                self._halt.wait(opts.reconnect_s)
                self.reconnects += 1
                continue
            fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
            self.fps = fps if 0 < fps < 1000 else 0.0
            period = 1.0 / fps if (self.realtime and 0 < fps < 1000) else 0.0
            t_start = time.monotonic()
            n_here = 0
            ended = self._read_loop(cap, period, t_start, n_here)
            cap.release()
            if self._halt.is_set():
                break
            if self.url:
                self._set_state("reconnecting")
                self._halt.wait(opts.reconnect_s)
                self.reconnects += 1
                continue
            if ended and opts.loop:
                continue
            self._set_state("ended")
            return
        with self.cond:
            self.cond.notify_all()

    def _read_loop(self, cap: Capture, period: float, t_start: float, n_here: int) -> bool:
        """Read until the source fails or ends (True) or the reader is stopped (False)."""
        w, h = self.expect
        while not self._halt.is_set():
            if period:
                wait = t_start + n_here * period - time.monotonic()
                if wait > 0 and self._halt.wait(wait):
                    return False
            ok, img = cap.read()
            if not ok or img is None:
                if self.url:
                    self._fail(_why(cap, "the stream broke off (no frame)") +
                               "; reconnecting")
                return True
            if img.ndim == 2:
                img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
            if img.shape[1] != w or img.shape[0] != h:
                self._fail(f"frames are {img.shape[1]}x{img.shape[0]} but the calibration "
                           f"says {w}x{h}; camera dropped")
                self._set_state("failed")
                self._halt.set()
                return False
            n_here += 1
            frame = Frame(self._index, time.monotonic(), time.time(),
                          cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
            self._index += 1
            with self.cond:
                while self.blocking and len(self.buffer) >= self.options.buffer and \
                        not self._halt.is_set():
                    self.cond.wait(0.5)
                if not self.blocking and len(self.buffer) >= self.options.buffer:
                    self.buffer.popleft()
                    self.frames_skipped += 1
                    STREAM_STATS.skipped(self.scene, self.camera, 1)
                self.buffer.append(frame)
                self.frames_read += 1
                self.last_t = frame.t
                if self.state != "live":
                    if self.state in ("reconnecting", "stalled"):
                        log.info("camera %s is back", self.camera)
                    self.state = "live"
                    self.error = None
                self.cond.notify_all()
            STREAM_STATS.read(self.scene, self.camera)
        return False

    def _set_state(self, state: CameraState) -> None:
        with self.cond:
            self.state = state
            self.cond.notify_all()

    def status(self, now: float) -> dict[str, Any]:
        return {"source": redact(self.source), "state": self.current_state(now),
                "frames_read": self.frames_read, "frames_skipped": self.frames_skipped,
                "reconnects": self.reconnects, "buffered": len(self.buffer),
                "last_frame_age_s": None if self.last_t is None else round(now - self.last_t, 3),
                "error": self.error}


# -- a session ------------------------------------------------------------------------------
@dataclass
class FrameSetInput:
    """A grouped frame set: camera -> frame, the cameras that were left out, and how many
    frame sets were passed over to reach it."""

    frames: dict[str, Frame]
    missing: list[str]
    skipped: int


Listener = Callable[[dict[str, Any]], None]


class StreamSession:
    """One running stream of a registered scene (see the module notes).

    Parameters
    ----------
    runtime: the service's :class:`~service.runtime.Runtime` (scene store, model).
    scene: the registered scene. sources: camera -> file path or URL (already checked by
    :func:`resolve_sources`). options: :class:`StreamOptions`. opener: how a source is
    opened (tests replace it).

    Attributes
    ----------
    frame_sets: processed sets; skipped: sets passed over; latencies_ms: the last 512
    frame-to-answer times; last_event: the newest answer; last_images: camera -> RGB of
    the newest processed set; recent_images: the last :attr:`FRAME_SETS_KEPT` sets' (the
    live page's tiles, ``GET .../streams/frames/{camera}.jpg?fs=N``); learning: the
    learning state of the scene's background model after the newest set (``None`` for a
    detector without one), in every event.
    """

    LATENCY_WINDOW = 512
    #: Processed frame sets whose pictures are kept for the live page (each costs one RGB
    #: frame per camera: 8 sets of 4 cameras at 1920 x 1080 are about 200 MB).
    FRAME_SETS_KEPT = 8

    def __init__(self, runtime: Runtime, scene: SceneState, sources: Mapping[str, str],
                 options: StreamOptions | None = None,
                 opener: Callable[[str], Capture] = open_capture) -> None:
        self.runtime = runtime
        self.scene = scene
        self.sources = dict(sources)
        self.options = options or StreamOptions()
        o = self.options
        if scene.segmenter == "given" or scene.depth == "oracle":
            raise StreamError(f"scene {scene.scene_id!r} uses segmenter {scene.segmenter!r} / "
                              f"depth {scene.depth!r}, which need per-frame masks or depth "
                              "maps; a stream carries images only")
        files = [not is_url(s) for s in self.sources.values()]
        self.sync = o.sync if o.sync != "auto" else ("index" if all(files) else "time")
        if o.policy == "all" and self.sync != "index":
            raise StreamError("policy 'all' needs index sync (video files); live sources use "
                              "policy 'newest'")
        realtime = o.realtime if o.realtime is not None else (o.policy == "newest")
        self.cond = threading.Condition()
        cal = scene.calibration
        self.readers = {
            cam: CameraReader(cam, src, o, blocking=o.policy == "all", realtime=realtime,
                              cond=self.cond, expect=(cal.camera(cam).width,
                                                      cal.camera(cam).height),
                              opener=opener, scene=scene.scene_id)
            for cam, src in self.sources.items()}
        self.tracker = Tracker(TrackerConfig.from_dict(dict(o.tracker)))
        self.listeners: list[Listener] = []
        self.state: Literal["starting", "running", "finished", "stopped", "failed"] = "starting"
        self.error: str | None = None
        self.frame_sets = 0
        self.skipped = 0
        self.latencies_ms: deque[float] = deque(maxlen=self.LATENCY_WINDOW)
        self.last_event: dict[str, Any] | None = None
        self.last_images: dict[str, np.ndarray] = {}
        #: (frame set id, camera -> RGB) of the last few sets, so a page can fetch the
        #: frames that belong to the answer it shows.
        self.recent_images: deque[tuple[int, dict[str, np.ndarray]]] = deque(
            maxlen=self.FRAME_SETS_KEPT)
        self.started = time.time()
        self._halt = threading.Event()
        self._last_key: float | None = None
        self._t0 = time.monotonic()
        self._subsets: dict[tuple[str, ...], Prepared] = {}
        #: this session's order clock for the scene's learned state (service.learning):
        #: frame sets are learned in the session's own order (frame index / stream time)
        self.clock = f"stream:{next(_SESSION_IDS)}"
        #: the scene's learning state after the last frame set (LearningState.to_dict())
        self.learning: dict[str, Any] | None = None
        self._thread = threading.Thread(target=self._run, name=f"dchm-stream-{scene.scene_id}",
                                        daemon=True)

    # -- life -----------------------------------------------------------------------------
    def start(self) -> StreamSession:
        for r in self.readers.values():
            r.start()
        self.state = "running"
        STREAM_STATS.started(self.scene.scene_id)
        self._thread.start()
        return self

    def stop(self, timeout: float = 10.0) -> None:
        """Stop reading and detecting; waits up to ``timeout`` s for the threads."""
        self._halt.set()
        for r in self.readers.values():
            r.stop()
        with self.cond:
            self.cond.notify_all()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout)
        for r in self.readers.values():
            r.join(timeout=2.0)
        if self.state == "running":
            self.state = "stopped"

    def join(self, timeout: float | None = None) -> None:
        self._thread.join(timeout)

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

    # -- grouping -------------------------------------------------------------------------
    def _active(self, now: float) -> list[CameraReader]:
        return [r for r in self.readers.values() if r.current_state(now) == "live"]

    def _finished(self) -> bool:
        """No frame set can come any more: every reader ended or failed (and, for policy
        ``all``, every buffered frame was used)."""
        if not all(r.state in ("ended", "failed") for r in self.readers.values()):
            return False
        return self.options.policy == "newest" or not any(r.buffer
                                                         for r in self.readers.values())

    def _group(self, now: float) -> FrameSetInput | None:
        """Pick the next frame set from the buffers (call with ``self.cond`` held)."""
        o = self.options
        # While a camera is still opening, wait for it (files start together).
        if any(r.state == "connecting" for r in self.readers.values()):
            return None
        if o.policy == "all":
            # Every frame is used: wait until each camera that may still deliver has a
            # frame; cameras that ended or failed are left out once their frames are used.
            cams = [r for r in self.readers.values()
                    if r.state not in ("ended", "failed") or r.buffer]
            if any(not r.buffer for r in cams):
                return None
        else:
            cams = self._active(now)
        have = [r for r in cams if r.buffer]
        if len(have) < o.min_cameras or not have:
            return None
        chosen: dict[str, Frame] = {}
        if self.sync == "index":
            if len(have) < len(cams):  # a live camera's next frame is still coming
                return None
            common = set.intersection(*({f.index for f in r.buffer} for r in have))
            if not common:
                # A camera that is behind: drop frames older than the others' oldest.
                newest_oldest = max(r.buffer[0].index for r in have)
                for r in have:
                    self._drop(r, lambda f, k=newest_oldest: f.index < k)
                return None
            key = float(min(common) if o.policy == "all" else max(common))
            for r in have:
                chosen[r.camera] = next(f for f in r.buffer if f.index == key)
        else:
            # Reference: the camera whose newest frame is the oldest; every other camera
            # gives its frame nearest in time, within the tolerance.
            t_ref = min(r.buffer[-1].t for r in have)
            for r in have:
                best = min(r.buffer, key=lambda f: abs(f.t - t_ref))
                if abs(best.t - t_ref) <= o.tolerance_s:
                    chosen[r.camera] = best
            # A live camera with no frame near t_ref: while its frame may still come (it has
            # none newer either), wait for it up to late_s after the reference frame came;
            # then go on without it (`missing` says so).
            waiting = [r for r in cams if r.camera not in chosen
                       and not (r.buffer and r.buffer[-1].t > t_ref + o.tolerance_s)]
            if waiting and now - t_ref <= max(o.late_s, o.tolerance_s):
                return None
            if len(chosen) < o.min_cameras:
                return None
            key = t_ref
        if self._last_key is not None and key <= self._last_key:
            return None
        skipped = 0
        for r in self.readers.values():
            f = chosen.get(r.camera)
            if f is None:
                continue
            self._drop(r, lambda g, f=f: g.t <= f.t and g is not f)
            r.buffer.remove(f)
            # Frames of this camera between its last used one and this one, whether the
            # full buffer dropped them or this choice passed them over.
            skipped = max(skipped, f.index - r.last_used - 1)
            r.last_used = f.index
        self._last_key = key
        self.cond.notify_all()  # blocking readers may go on
        missing = [c for c in self.scene.calibration.names if c not in chosen]
        return FrameSetInput(chosen, missing, skipped)

    def _drop(self, r: CameraReader, pred: Callable[[Frame], bool]) -> int:
        old = [f for f in r.buffer if pred(f)]
        for f in old:
            r.buffer.remove(f)
        if old:
            r.frames_skipped += len(old)
            STREAM_STATS.skipped(self.scene.scene_id, r.camera, len(old))
        return len(old)

    # -- detection ------------------------------------------------------------------------
    def _subset_detector(self, cams: tuple[str, ...]) -> Prepared:
        """A detector on the calibration of the cameras that remain (cached per subset),
        built by the runtime from the scene with only those cameras (and their
        background frames), so every other choice of the scene holds."""
        prepared = self._subsets.get(cams)
        if prepared is None:
            s = self.scene
            cal = Calibration(tuple(s.calibration.camera(c) for c in cams),
                              s.calibration.ground, dict(s.calibration.meta))
            bgs = {c: s.backgrounds[c] for c in cams} if s.backgrounds else None
            sub = replace(s, calibration=cal, backgrounds=bgs)
            prepared = self.runtime._build_scene(sub)  # the runtime's one way to build
            self._subsets[cams] = prepared
        return prepared

    def _describe(self, detections: list[Any], masks: dict[str, np.ndarray],
                  images: dict[str, np.ndarray], timings: dict[str, float]
                  ) -> np.ndarray | None:
        """The detections' appearance descriptors (one block per camera of the scene, from
        the detector's own masks) when the tracker uses them, else ``None``; their time
        goes in ``timings["appearance"]``."""
        t0 = time.perf_counter()
        desc = self.tracker.describe(detections, masks, images, self.scene.calibration.names)
        if desc is not None:
            timings["appearance"] = round((time.perf_counter() - t0) * 1000.0, 3)
        return desc

    def _detect(self, fs: FrameSetInput) -> tuple[list[tuple[float, float, float, list[str]]],
                                                  dict[str, float], np.ndarray | None]:
        from .detection import detect_parts

        t0 = time.perf_counter()
        # the key _group gave this set (None when called on a set it did not group)
        learn = (LearnRequest(OrderKey(self.clock, self._last_key))
                 if self._last_key is not None else None)
        if not fs.missing:
            # Every camera: the request path itself (the frames as lossless PNG parts).
            files = {c: _png(f.image) for c, f in fs.frames.items()}
            encode_ms = (time.perf_counter() - t0) * 1000.0
            res = detect_parts(self.runtime, Parts(fields={"scene": self.scene.scene_id},
                                                   files=files), learn)
            self.learning = res.learning
            timings = {"encode": round(encode_ms, 3), **res.timings_ms}
            desc = self._describe(res.detections, res.masks,
                                  {c: f.image for c, f in fs.frames.items()}, timings)
            return [_plain(d) for d in res.detections], timings, desc
        # Some cameras left out: their subset's detector on the frames as they are (scaled
        # by the detector's decode factors, as a decode would).
        cams = tuple(c for c in self.scene.calibration.names if c in fs.frames)
        prepared = self._subset_detector(cams)
        images = {}
        for c in cams:
            img, f = fs.frames[c].image, int(prepared.factors.get(c, 1))
            if f > 1:
                h, w = img.shape[:2]
                img = cv2.resize(img, (w // f, h // f), interpolation=cv2.INTER_AREA)
            images[c] = img
        prep_ms = (time.perf_counter() - t0) * 1000.0
        out = run_detector(prepared.detector, images, None, None, prepared.lock,
                           request=learn, order=prepared.order)
        self.learning = out.learning
        tm = {"decode": round(prep_ms, 3)}
        tm.update({("detector_total" if k == "total" else k): round(v, 3)
                   for k, v in out.timings_ms.items()})
        desc = self._describe(out.detections, out.masks, images, tm)
        return [_plain(d) for d in out.detections], tm, desc

    def _event(self, fs: FrameSetInput, dets: list[tuple[float, float, float, list[str]]],
               timings: dict[str, float], desc: np.ndarray | None = None) -> dict[str, Any]:
        first = min(fs.frames.values(), key=lambda f: f.t)
        pos = np.array([[d[0], d[1]] for d in dets], np.float64).reshape(-1, 2)
        if self.sync == "index":  # file time: frame number / frame rate
            fps = self.readers[first_camera(fs)].fps
            t_stream = first.index / fps if fps > 0 else \
                first.index * self.tracker.config.default_dt
        else:
            t_stream = first.t
        t0 = time.perf_counter()
        up = self.tracker.update(pos, t_stream, desc)
        timings = {**timings, "track": round((time.perf_counter() - t0) * 1000.0, 3)}
        cal = self.scene.calibration
        det_out = []
        for k, (x, y, c, views) in enumerate(dets):
            det_out.append({"x": round(x, 4), "y": round(y, 4), "confidence": round(c, 4),
                            "views": views, "track": int(up.ids[k]) if up.ids[k] > 0 else None,
                            "pixels": _pixels(cal, x, y)})
        tracks = [{**t.to_dict(), "pixels": _pixels(cal, t.x, t.y)} for t in up.tracks]
        latency = (time.monotonic() - first.t) * 1000.0
        timings = {**timings, "latency": round(latency, 3)}
        self.frame_sets += 1
        self.skipped += fs.skipped
        self.latencies_ms.append(latency)
        index = first.index if self.sync == "index" else None
        return {"type": "frameset", "scene": self.scene.scene_id, "frame_set": self.frame_sets,
                "index": index, "timestamp": round(first.wall, 6),
                "stream_time_s": round(t_stream - (0.0 if self.sync == "index" else
                                                   self._t0), 6),
                "cameras": sorted(fs.frames), "missing": fs.missing, "detections": det_out,
                "tracks": tracks, "timings_ms": timings, "skipped": fs.skipped,
                "skipped_total": self.skipped, "learning": self.learning}

    # -- the loop -------------------------------------------------------------------------
    def _run(self) -> None:
        sid = self.scene.scene_id
        try:
            while not self._halt.is_set():
                gone = self._scene_gone()
                if gone is not None:
                    self.state, self.error = "stopped", gone
                    break
                with self.cond:
                    fs = self._group(time.monotonic())
                    if fs is None:
                        if self._finished():
                            self.state = "finished"
                            break
                        self.cond.wait(0.05)
                        continue
                try:
                    dets, timings, desc = self._detect(fs)
                except Exception as exc:
                    gone = self._scene_gone()
                    if gone is not None:  # deleted or replaced while this set ran
                        self.state, self.error = "stopped", gone
                        break
                    if not isinstance(exc, ServiceInputError):
                        raise
                    log.warning("stream %s: frame set refused: %s", sid, exc)
                    self.error = str(exc)
                    continue
                event = self._event(fs, dets, timings, desc)
                self.last_images = {c: f.image for c, f in fs.frames.items()}
                self.recent_images.append((event["frame_set"], self.last_images))
                self.last_event = event
                STREAM_STATS.answered(sid, event["timings_ms"]["latency"] / 1000.0,
                                      fs.skipped)
                for fn in list(self.listeners):
                    try:
                        fn(event)
                    except Exception:  # a listener must not stop the stream
                        log.exception("stream %s: listener failed", sid)
                o = self.options
                if o.max_frame_sets is not None and self.frame_sets >= o.max_frame_sets:
                    self.state = "finished"
                    break
        except Exception as exc:  # report, never die silently
            log.exception("stream %s failed", sid)
            self.state = "failed"
            self.error = f"{type(exc).__name__}: {exc}"
        finally:
            for r in self.readers.values():
                r.stop()
            STREAM_STATS.stopped(sid)
            for fn in list(self.listeners):
                try:
                    fn({"type": "end", "scene": sid, "state": self.state,
                        "frame_sets": self.frame_sets, "error": self.error})
                except Exception:
                    log.exception("stream %s: listener failed", sid)

    def _scene_gone(self) -> str | None:
        """Why this stream's scene no longer serves it (deleted, registered again), or
        ``None`` while it does."""
        now_scene = self.runtime.store.get(self.scene.scene_id)
        if now_scene is None:
            return "the scene was deleted"
        if now_scene.revision != self.scene.revision:
            return "the scene was registered again; start a new stream"
        return None

    # -- status ---------------------------------------------------------------------------
    def latency_summary(self) -> dict[str, float | None]:
        lat = np.array(self.latencies_ms, np.float64)
        if lat.size == 0:
            return {"p50": None, "p95": None, "max": None}
        return {"p50": round(float(np.percentile(lat, 50)), 3),
                "p95": round(float(np.percentile(lat, 95)), 3),
                "max": round(float(lat.max()), 3)}

    def frame_image(self, camera: str, frame_set: int | None) -> np.ndarray | None:
        """Camera ``camera``'s RGB frame of processed set ``frame_set`` while it is one of
        the last :attr:`FRAME_SETS_KEPT` (``None`` = the newest set's); ``None`` when that
        set is no longer kept or the camera was not in it (never another set's frame)."""
        if frame_set is None:
            return self.last_images.get(camera)
        for k, imgs in list(self.recent_images):
            if k == frame_set:
                return imgs.get(camera)
        return None

    def status(self) -> dict[str, Any]:
        now = time.monotonic()
        cams = {c: r.status(now) for c, r in self.readers.items()}
        down = [c for c, s in cams.items() if s["state"] not in ("live", "ended")]
        return {"scene": self.scene.scene_id, "state": self.state, "sync": self.sync,
                "options": self.options.to_dict(), "started": round(self.started, 3),
                "frame_sets": self.frame_sets, "skipped": self.skipped,
                "latency_ms": self.latency_summary(), "cameras": cams,
                "cameras_down": down, "error": self.error}


def _why(cap: Capture, default: str) -> str:
    """A capture's own reason for failing (:class:`~service.mjpeg.MjpegCapture` keeps one)."""
    err = getattr(cap, "error", None)
    return f"{default}: {err}" if isinstance(err, str) and err else default


def _plain(d: Any) -> tuple[float, float, float, list[str]]:
    """A detection as ``(x, y, confidence, views)``, from a tuple or a Detection object."""
    if isinstance(d, tuple):
        x, y, c, v = d
    else:
        x, y, c, v = d.x, d.y, d.confidence, d.views
    return float(x), float(y), float(c), [str(n) for n in v]


def first_camera(fs: FrameSetInput) -> str:
    return min(fs.frames, key=lambda c: fs.frames[c].t)


def _png(rgb: np.ndarray) -> bytes:
    """Lossless and quick (compression 1): the frame goes through the request path."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise StreamError("cannot encode a frame")
    return buf.tobytes()


def _pixels(cal: Calibration, x: float, y: float) -> dict[str, list[float]]:
    """Camera -> [u, v] of the ground point (x, y, 0) in the images that see it."""
    out: dict[str, list[float]] = {}
    pt = np.array([[x, y, 0.0]])
    for cam in cal.cameras:
        uv, z = project(pt, cam)
        if z[0] > 0 and in_image(uv, cam)[0]:
            out[cam.name] = [round(float(uv[0, 0]), 1), round(float(uv[0, 1]), 1)]
    return out


# -- every stream of a service ----------------------------------------------------------------
class StreamManager:
    """The running :class:`StreamSession` of each scene (at most one per scene)."""

    def __init__(self, runtime: Runtime, settings: StreamSettings | None = None) -> None:
        self.runtime = runtime
        self.settings = settings or StreamSettings()
        #: The URL allow list every API source (and every reconnect) is checked against.
        self.policy = self.settings.policy()
        self.sessions: dict[str, StreamSession] = {}
        self.listeners: list[Listener] = []  # every session's answers (the event bus)
        #: How sources are opened when ``start`` is not told (tests put a fake here).
        self.opener: Callable[[str], Capture] | None = None
        self._lock = threading.Lock()
        self._bytes: dict[str, int] = {}  # scene -> what its running stream may hold

    def start(self, scene_id: str, sources: Mapping[str, str],
              options: Mapping[str, Any] | StreamOptions | None = None, *,
              opener: Callable[[str], Capture] | None = None,
              allow_any_file: bool = False) -> StreamSession:
        """Start a stream for a registered scene; raises ``LookupError`` (unknown scene),
        :class:`StreamError` (bad sources / options, 422) and :class:`StreamConflict`
        (409: already streaming, too many streams, the stream memory budget full).

        ``allow_any_file``: the local operator's command line (``dchm run``): any file or
        URL, opened by FFmpeg as given. Otherwise (the API) URLs pass :attr:`policy` on
        every (re)connect and the definition is written to the scene store before this
        returns, so a restarted service starts the stream again."""
        scene = self.runtime.store.get(scene_id)
        if scene is None:
            raise LookupError(f"unknown scene {scene_id!r}; register it with PUT "
                              f"/scenes/{scene_id}")
        opts = options if isinstance(options, StreamOptions) else \
            StreamOptions.from_dict(options)
        opts.check_limits(self.settings, len(scene.calibration.cameras))
        srcs = resolve_sources(sources, scene.calibration, files_dir=self.settings.files_dir,
                               allow_any_file=allow_any_file, policy=self.policy)
        base = opener or self.opener
        if allow_any_file:
            chosen = base or open_capture
        elif base is not None:
            chosen = guarded(self.policy, base)
        else:
            chosen = service_opener(self.settings, self.policy,
                                    self.runtime.settings.max_image_pixels)
        need = stream_bytes(scene.calibration, srcs, opts.buffer, self.settings.max_part_bytes)
        mib = 1024 * 1024
        if need > self.settings.max_stream_mb * mib:
            raise StreamError(f"this stream's frames would hold about {need / mib:.0f} MiB "
                              f"(buffer {opts.buffer} x the cameras' frame sizes), more than "
                              f"{self.settings.max_stream_mb:g} MiB (setting "
                              "DCHM_STREAM_MAX_STREAM_MB); ask for a smaller buffer")
        with self._lock:
            old = self.sessions.get(scene_id)
            if old is not None and old.running:
                raise StreamConflict(f"scene {scene_id!r} already has a running stream; "
                                     f"DELETE /scenes/{scene_id}/streams first")
            running = [sid for sid, s in self.sessions.items() if s.running]
            if len(running) >= self.settings.max_streams:
                raise StreamConflict(f"{len(running)} streams running (DCHM_STREAM_MAX_STREAMS"
                                     f" = {self.settings.max_streams}); stop one first")
            held = sum(self._bytes.get(sid, 0) for sid in running)
            if held + need > self.settings.max_total_stream_mb * mib:
                raise StreamConflict(f"stream memory budget full: {held / mib:.0f} MiB held + "
                                     f"{need / mib:.0f} MiB > "
                                     f"{self.settings.max_total_stream_mb:g} MiB (setting "
                                     "DCHM_STREAM_MAX_TOTAL_STREAM_MB); stop a stream first")
            session = StreamSession(self.runtime, scene, srcs, opts, opener=chosen)
            session.listeners.append(self._fan_out)
            self.sessions[scene_id] = session
            self._bytes[scene_id] = need
        if not allow_any_file:
            self.runtime.store.put_stream(scene_id, {"sources": dict(sources),
                                                     "options": opts.to_dict()})
        return session.start()

    def restore(self) -> list[str]:
        """Start again every stream definition the scene store holds (a restart); a
        definition that cannot start now is logged and kept. Returns the scenes started."""
        started = []
        for scene_id, spec in sorted(self.runtime.store.streams().items()):
            try:
                self.start(scene_id, spec.get("sources") or {}, spec.get("options"))
            except (LookupError, StreamError) as exc:
                log.warning("stream of scene %s not restarted: %s", scene_id, exc)
                continue
            started.append(scene_id)
        return started

    def _fan_out(self, event: dict[str, Any]) -> None:
        if event.get("type") == "end" and event.get("state") == "finished":
            # Nothing left to read (files ended, max_frame_sets): not started again.
            self.runtime.store.delete_stream(str(event.get("scene")))
        for fn in list(self.listeners):
            fn(event)

    def stop(self, scene_id: str, *, forget: bool = True) -> StreamSession | None:
        """Stop a scene's stream; ``forget`` also removes its stored definition (a
        ``DELETE``; the service's shutdown keeps it, so a restart resumes it)."""
        with self._lock:
            session = self.sessions.pop(scene_id, None)
            self._bytes.pop(scene_id, None)
        if forget:
            self.runtime.store.delete_stream(scene_id)
        if session is not None:
            session.stop()
        return session

    def get(self, scene_id: str) -> StreamSession | None:
        with self._lock:
            return self.sessions.get(scene_id)

    def stop_all(self) -> None:
        """Stop every stream, keeping the stored definitions (the service's shutdown)."""
        for sid in list(self.sessions):
            self.stop(sid, forget=False)

    def summary(self) -> dict[str, Any]:
        """For ``/health``: each stream's state and its cameras that are not live."""
        with self._lock:
            sessions = list(self.sessions.values())
        out = {}
        for s in sessions:
            st = s.status()
            out[st["scene"]] = {"state": st["state"], "frame_sets": st["frame_sets"],
                                "skipped": st["skipped"], "cameras_down": {
                                    c: st["cameras"][c]["state"] for c in st["cameras_down"]},
                                "latency_ms": st["latency_ms"]}
        return {"active": sum(s.running for s in sessions), "streams": out}


class StreamConflict(StreamError):
    """The scene already streams, or too many streams run (answered 409)."""
