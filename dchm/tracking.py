"""Tracking people on the ground plane: identities that persist across frame sets.

A small multi-target tracker in numpy (plus SciPy's Hungarian solver, already a core
dependency): each track is a constant-velocity Kalman filter on ``(x, y, vx, vy)`` in
metres; every frame set, tracks are predicted to its time, detections are assigned to
predictions by Hungarian matching on the Euclidean distance in metres, and pairs farther
apart than :attr:`TrackerConfig.gate_m` are refused. Birth, death and bridging rules are
the named fields of :class:`TrackerConfig`:

* **birth**: an unmatched detection starts a *tentative* track; it is *confirmed* (and its
  id reported) after ``min_hits`` hits in a row;
* **death**: a track is dropped after ``max_missed`` frame sets in a row without a
  detection (a tentative track at its first miss);
* **bridging**: a confirmed track missed for at most ``bridge`` frame sets is reported at
  its predicted position (``bridged=True``), so a person the detector loses for a moment
  keeps being shown (and counted) where they must be.

Appearance (on by default; without descriptors the tracker is position-only):
``update`` may take a descriptor per detection (:mod:`dchm.appearance`, from the detector's
masks, one block per camera). Each track keeps a running mean of its descriptors
(``appearance_alpha``), fed only by detections with no other within
``appearance_isolation_m``. The assignment cost of a gated pair is ``distance_m +
appearance_weight * appearance_distance`` (the distance in ``[0, 1]``; the gate stays on
the position alone). A confirmed track the matching left without a detection gets a second
chance at a detection nobody took that lies within reach of its last position and looks
like it (``recover_speed``, ``recover_max_distance``). A dropped confirmed track waits
``reid_s`` seconds in a *lost pool*; a detection no live track takes comes back with its id
when its appearance distance is at most ``reid_max_distance`` and reaching it needs no
more than ``max_speed``.

Quick use::

    tracker = Tracker(TrackerConfig(gate_m=1.0))
    for t, positions in frames:              # positions: (N, 2) metres
        out = tracker.update(positions, t)   # out.ids: (N,) track id or -1 (tentative)
        for tr in out.tracks: ...            # confirmed tracks this frame set, bridged too

The tracker is deterministic and keeps no reference to its inputs. Time ``t`` is in
seconds (any origin); without it, frame sets are ``TrackerConfig.default_dt`` apart.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any, Literal

import numpy as np
from scipy.optimize import linear_sum_assignment

__all__ = ["TrackerConfig", "Track", "TrackedPoint", "TrackUpdate", "Tracker", "assign",
           "assign_min_cost", "track_sequence"]


@dataclass(frozen=True)
class TrackerConfig:
    """Tracking rules and motion-model settings (units: metres, seconds).

    gate_m: largest distance between a track's predicted position and a detection that
        may be assigned to it.
    gate_speed: the gate widens for frame sets far apart: ``max(gate_m, gate_speed * dt)``
        for a frame set ``dt`` seconds after the previous one, m/s (0 = ``gate_m``
        always). At 3 m/s: ``gate_m`` at 2 fps and faster, 3 m at 1 fps.
    min_hits: birth rule; hits in a row that confirm a tentative track (1 = at once).
    max_missed: death rule; frame sets in a row without a detection after which a
        confirmed track is dropped.
    bridge: confirmed tracks missed for at most this many frame sets are still reported,
        at their predicted position (0 = never).
    accel_std: process noise, the standard deviation of the unmodelled acceleration,
        m/s^2 (people walk at ~1.3 m/s and turn slowly).
    meas_std: detection position noise, metres.
    init_speed_std: velocity uncertainty of a new track, m/s.
    max_speed: speeds above this are clipped (a bad match must not fling a track), m/s.
    default_dt: seconds between frame sets when ``update`` gets no time.
    appearance_weight: metres of cost per unit of appearance distance (0..1) in the
        assignment; 0 = position only (today's tracker).
    appearance_gate: with ``appearance_weight > 0``, pairs whose appearance distance is
        above this are refused too (1 = none refused; an unknown appearance counts as
        :data:`dchm.appearance.MISSING`, 0.5).
    appearance_alpha: weight of the newest descriptor in a track's running mean (0..1].
    appearance_bins: hue and saturation bins (1..32) of the descriptors' histograms: a descriptor
        is blocks of ``appearance_bins ** 2`` cells, one per camera and height band
        (:func:`dchm.appearance.descriptors_for`), compared block by block.
    appearance_stride: the descriptors sample every this-many-th row and column of the
        masks (2: a quarter of the pixels, four times faster; the same tracks on the
        crossing scenes and on Terrace as 1).
    reid_s: seconds a dropped confirmed track stays in the lost pool (0 = no re-id).
    reid_max_distance: largest appearance distance at which a lost track takes a detection.
    max_lost: the lost pool keeps at most this many tracks, the most recently lost (memory
        and time stay bounded however long ``reid_s`` is and however many people pass).
    recover_speed: second chance for a confirmed track this frame set's matching left
        without a detection (it is coasting): it takes a detection no track took when that
        lies within ``recover_speed * (seconds since its last detection) + gate_m / 2`` of
        its last detected position and looks like it (appearance distance at most
        ``recover_max_distance``); m/s, 0 = off. A person the detector lost for a few frame
        sets while they turned or stopped keeps their id instead of getting a new one.
    recover_max_distance: largest appearance distance of such a recovery.
    recover_distinct_ratio, recover_distinct_distance: a recovery also takes a detection
        up to ``recover_distinct_distance`` away in appearance when that distance is at most
        ``recover_distinct_ratio`` times the detection's distance to every other confirmed
        track: the detection is unlike everyone else, so it is this person seen from a new
        side, not a look-alike (a ratio test, as in descriptor matching; ratio 0 = off).
        A person who turned while missed often comes back at 0.35-0.45 from their track and
        at 0.9 or more from everyone else.
    appearance_isolation_m: a detection with another within this distance (metres) is
        matched as usual but does not update its track's appearance (their masks may hold
        each other's pixels); 0 = every matched detection updates it.
    matching: how the first matching pairs tracks and detections: ``"min_cost"`` (a pair
        is taken only for what it saves against leaving both alone, which costs the gate:
        :func:`assign_min_cost`) or ``"max_pairs"`` (as many gated pairs as possible, then
        the least total: :func:`assign`, the tracker before). ``max_pairs`` lets a track
        jump to a stray detection so that a coasting track can take the one it should keep.
    birth_clearance_m: a detection no track took starts no new track when it lies within
        this distance (metres) of a detection a track took this frame set: the detector
        sometimes splits one person into two detections, and the second one would otherwise
        become a track that steals the person's id a frame set later; 0 = every unmatched
        detection starts a track.
    coast_damping: a coasting track's velocity is multiplied by this each frame set it is
        missed (1 = constant velocity; people the detector loses have mostly stopped or
        turned, so the prediction should not run on).

    The motion defaults were chosen on two synthetic sites (seeds 20261217 and 20261218,
    4 cameras, 12 people, 40 frame sets 0.5 s apart) among gate 0.75 / 1.0 / 1.5 m,
    min_hits 1 / 2 / 3, max_missed 2 / 4 / 8, bridge 0 / 1 / 2 and accel_std 0.5 / 1 /
    2 m/s^2. The appearance defaults (isolation 0.8 m, recovery 2.5 m/s at distance 0.35,
    re-id 10 s at 0.5), bridge 2, birth clearance 0.5 m, min-cost matching and appearance
    weight 1.25 (among 1 / 1.25 / 1.5 / 2) were chosen on eight synthetic crossing scenes
    (``dchm simulate --preset crossing``, seeds 1-8; the detector's defaults): mean IDF1
    77.0 -> 89.3, ID switches 9 -> 4 per scene; then checked on EPFL Terrace frames (74.2
    -> 92.1, 12 -> 3 switches) and on the crossing scenes at 1.2 s. The distinct recovery
    (ratio 0.6 up to 0.6; ratios 0.6-0.8 and distances 0.5-0.7 all gave 90.0-90.1) then
    89.3 -> 90.1, Terrace 92.1 (the same), held-out seeds 9-16 83.4 -> 83.9. A gate that shrinks for
    frame sets close together, ``coast_damping``, a matching cascade (coasting tracks
    choose last) and a lightness channel lost on the crossing scenes and stay out.
    ``gate_speed`` 3 m/s (the gate widening for frame sets far apart) changes nothing at
    0.4 s and on Terrace, and lifts the crossing scenes tracked every third frame set
    (1.2 s apart, a live site at about 1 fps) from MOTA 61.9 / IDF1 65.9 to 74.3 / 75.9.
    ``docs/tracking.md`` has the table.
    """

    gate_m: float = 1.5
    gate_speed: float = 3.0
    min_hits: int = 2
    max_missed: int = 8
    bridge: int = 2
    accel_std: float = 2.0
    meas_std: float = 0.15
    init_speed_std: float = 1.0
    max_speed: float = 4.0
    default_dt: float = 0.5
    appearance_weight: float = 1.25
    appearance_gate: float = 1.0
    appearance_alpha: float = 0.2
    appearance_bins: int = 8
    appearance_stride: int = 2
    reid_s: float = 10.0
    reid_max_distance: float = 0.5
    max_lost: int = 256
    recover_speed: float = 2.5
    recover_max_distance: float = 0.35
    recover_distinct_ratio: float = 0.6
    recover_distinct_distance: float = 0.6
    appearance_isolation_m: float = 0.8
    birth_clearance_m: float = 0.5
    matching: Literal["min_cost", "max_pairs"] = "min_cost"
    coast_damping: float = 1.0

    def __post_init__(self) -> None:
        for name in ("gate_m", "accel_std", "meas_std", "init_speed_std", "max_speed",
                     "default_dt"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ValueError(f"TrackerConfig.{name} must be a positive number, got {v!r}")
        for name in ("min_hits", "max_missed", "max_lost"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"TrackerConfig.{name} must be an integer >= 1, got {v!r}")
        for name in ("appearance_weight", "appearance_gate", "reid_s", "reid_max_distance",
                     "recover_speed", "recover_max_distance", "appearance_isolation_m",
                     "gate_speed", "birth_clearance_m", "recover_distinct_ratio",
                     "recover_distinct_distance"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
                raise ValueError(f"TrackerConfig.{name} must be a number >= 0, got {v!r}")
        if not (isinstance(self.appearance_alpha, (int, float))
                and 0 < self.appearance_alpha <= 1):
            raise ValueError("TrackerConfig.appearance_alpha must be in (0, 1], got "
                             f"{self.appearance_alpha!r}")
        if not (isinstance(self.appearance_stride, int) and 1 <= self.appearance_stride <= 16):
            raise ValueError("TrackerConfig.appearance_stride must be an integer in 1..16, got "
                             f"{self.appearance_stride!r}")
        if not (isinstance(self.appearance_bins, int) and 1 <= self.appearance_bins <= 32):
            raise ValueError("TrackerConfig.appearance_bins must be an integer in 1..32, got "
                             f"{self.appearance_bins!r}")
        if self.matching not in ("min_cost", "max_pairs"):
            raise ValueError("TrackerConfig.matching must be 'min_cost' or 'max_pairs', got "
                             f"{self.matching!r}")
        if self.max_lost > 10_000:
            raise ValueError(f"TrackerConfig.max_lost must be at most 10000, got {self.max_lost}")
        if not (isinstance(self.coast_damping, (int, float)) and 0 < self.coast_damping <= 1):
            raise ValueError("TrackerConfig.coast_damping must be in (0, 1], got "
                             f"{self.coast_damping!r}")
        if not (isinstance(self.bridge, int) and 0 <= self.bridge):
            raise ValueError(f"TrackerConfig.bridge must be an integer >= 0, got "
                             f"{self.bridge!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def position_only(cls, **overrides: Any) -> TrackerConfig:
        """The defaults with every use of appearance off (weight, re-id and recovery 0): the
        tracker then ignores descriptors, as it does when it is given none."""
        return replace(cls(), **{"appearance_weight": 0.0, "reid_s": 0.0,
                                 "recover_speed": 0.0, **overrides})

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> TrackerConfig:
        """Overrides by field name; an unknown name raises ``ValueError`` naming it."""
        d = dict(d or {})
        known = {f.name for f in fields(cls)}
        bad = sorted(set(d) - known)
        if bad:
            raise ValueError(f"unknown TrackerConfig fields {bad}; known: {sorted(known)}")
        return replace(cls(), **d)


@dataclass
class Track:
    """One tracked person.

    id: the track id (from 1, never reused by one tracker). state: (4,) ``x, y, vx, vy``
    (metres, m/s); cov: (4, 4) its covariance. hits: detections assigned so far;
    streak: hits in a row; missed: frame sets in a row without one; confirmed: born
    (``streak`` reached ``min_hits`` once). age: frame sets since birth. appearance: the
    running mean of its detections' descriptors, or ``None``. last_seen: time of its last
    detection (s); lost_at: when it was dropped into the lost pool (s), else ``None``;
    last_z: its last detection's position (metres). how, association: how it took its
    last detection and how sure that was (see :class:`TrackedPoint`).
    """

    id: int
    state: np.ndarray
    cov: np.ndarray
    hits: int = 1
    streak: int = 1
    missed: int = 0
    confirmed: bool = False
    age: int = 1
    appearance: np.ndarray | None = None
    last_seen: float = 0.0
    lost_at: float | None = None
    last_z: tuple[float, float] = (0.0, 0.0)
    how: str = "born"
    association: float | None = None

    @property
    def position(self) -> tuple[float, float]:
        return float(self.state[0]), float(self.state[1])

    @property
    def velocity(self) -> tuple[float, float]:
        return float(self.state[2]), float(self.state[3])


@dataclass(frozen=True)
class TrackedPoint:
    """A confirmed track as reported for one frame set.

    id, x, y (metres), vx, vy (m/s); detection: the index of the detection assigned this
    frame set, or -1 when ``bridged`` (reported at the predicted position). age: frame sets
    since the track was born; hits: detections it has taken. how: how it got this frame
    set's detection: ``"matched"`` (the first matching: prediction and appearance),
    ``"recovered"`` (the second chance of a coasting track, ``recover_speed``),
    ``"reidentified"`` (from the lost pool, ``reid_s``), ``"born"`` (a new track), or
    ``"bridged"``. association: how sure that step was, in [0, 1]: 1 minus its cost over
    the largest cost it could have had (the gate), ``None`` for ``born``, 0 for
    ``bridged``.
    """

    id: int
    x: float
    y: float
    vx: float
    vy: float
    detection: int
    bridged: bool
    age: int = 1
    hits: int = 1
    how: str = "matched"
    association: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "x": round(self.x, 4), "y": round(self.y, 4),
                "vx": round(self.vx, 4), "vy": round(self.vy, 4),
                "detection": self.detection, "bridged": self.bridged, "age": self.age,
                "hits": self.hits, "how": self.how,
                "association": (None if self.association is None
                                else round(self.association, 3))}


@dataclass(frozen=True)
class TrackUpdate:
    """What one :meth:`Tracker.update` says.

    ids: (N,) int64, per input detection, its confirmed track id or -1 (tentative track,
    not yet born). tracks: the confirmed tracks reported this frame set (assigned ones and
    bridged ones), ordered by id.
    """

    ids: np.ndarray
    tracks: list[TrackedPoint] = field(default_factory=list)


def assign_min_cost(cost: np.ndarray, gate: float) -> tuple[np.ndarray, np.ndarray]:
    """Hungarian assignment of rows to columns that leaves a row or a column alone when
    that is cheaper: each unmatched row and each unmatched column costs ``gate / 2``, so a
    pair is taken only for what it saves (``gate - cost``), and never over the gate.

    Unlike :func:`assign` (as many gated pairs as possible, then the least total), two far
    pairs are not preferred to one near pair: a track does not jump to a stray detection
    1.2 m away so that a coasting track can take the detection it should have kept.
    cost: (T, D) metres (``inf`` = refused). Returns ``(rows, cols)`` int arrays.
    """
    cost = np.asarray(cost, np.float64)
    t_n, d_n = cost.shape if cost.ndim == 2 else (0, 0)
    if cost.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    big = gate * 1e3 + 1.0
    c = np.where(np.isfinite(cost) & (cost <= gate), cost, big)
    aug = np.full((t_n + d_n, d_n + t_n), big)
    aug[:t_n, :d_n] = c
    aug[:t_n, d_n:][np.diag_indices(t_n)] = gate / 2
    aug[t_n:, :d_n][np.diag_indices(d_n)] = gate / 2
    aug[t_n:, d_n:] = 0.0
    r, k = linear_sum_assignment(aug)
    ok = (r < t_n) & (k < d_n)
    r, k = r[ok], k[ok]
    ok = c[r, k] <= gate
    return r[ok].astype(np.int64), k[ok].astype(np.int64)


def assign(cost: np.ndarray, gate: float) -> tuple[np.ndarray, np.ndarray]:
    """Hungarian assignment of rows to columns with a gate.

    cost: (T, D) distances (metres). Returns ``(rows, cols)`` int arrays of the pairs with
    ``cost <= gate``, minimising the total cost among gated pairs (pairs over the gate are
    made unattractive before solving, so they never displace a gated pair).
    """
    cost = np.asarray(cost, np.float64)
    if cost.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    big = gate * 1e3 + float(np.nanmax(np.where(np.isfinite(cost), cost, 0.0))) + 1.0
    c = np.where(np.isfinite(cost) & (cost <= gate), cost, big)
    r, k = linear_sum_assignment(c)
    ok = c[r, k] <= gate
    return r[ok].astype(np.int64), k[ok].astype(np.int64)


class Tracker:
    """Constant-velocity, Hungarian-gated ground-plane tracker (see the module notes).

    Parameters
    ----------
    config: the rules (:class:`TrackerConfig`; default settings when ``None``).

    Attributes
    ----------
    tracks: the live tracks (tentative and confirmed).
    frame_sets: updates so far.
    """

    def __init__(self, config: TrackerConfig | None = None) -> None:
        self.config = config or TrackerConfig()
        self.tracks: list[Track] = []
        #: dropped confirmed tracks that may still come back (``reid_s``)
        self.lost: list[Track] = []
        self.frame_sets = 0
        self._next_id = 1
        self._t: float | None = None

    def reset(self) -> None:
        """Forget every track (ids keep counting up)."""
        self.tracks = []
        self.lost = []
        self._t = None

    # -- the motion model --------------------------------------------------------------
    def _predict(self, dt: float) -> None:
        c = self.config
        f = np.eye(4)
        f[0, 2] = f[1, 3] = dt
        # Piecewise-constant white acceleration, per axis.
        q1 = c.accel_std ** 2 * np.array([[dt ** 4 / 4, dt ** 3 / 2], [dt ** 3 / 2, dt ** 2]])
        q = np.zeros((4, 4))
        q[np.ix_([0, 2], [0, 2])] = q1
        q[np.ix_([1, 3], [1, 3])] = q1
        if not self.tracks:
            return
        states = np.stack([tr.state for tr in self.tracks]) @ f.T          # (T, 4)
        covs = f @ np.stack([tr.cov for tr in self.tracks]) @ f.T + q     # (T, 4, 4)
        for tr, x, p in zip(self.tracks, states, covs, strict=True):
            tr.state, tr.cov = x, p

    def _correct(self, tr: Track, z: np.ndarray) -> None:
        # Kalman update with H = [I2 0]: H P H^T is P's top-left block, P H^T its first two
        # columns; the 2 x 2 innovation covariance is inverted in closed form.
        p = tr.cov
        r2 = self.config.meas_std ** 2
        a, b, c, d = p[0, 0] + r2, p[0, 1], p[1, 0], p[1, 1] + r2
        det = a * d - b * c
        s_inv = np.array([[d, -b], [-c, a]]) / det
        k = p[:, :2] @ s_inv
        tr.state = tr.state + k @ (np.asarray(z, np.float64) - tr.state[:2])
        tr.cov = p - k @ p[:2, :]
        speed = float(np.hypot(tr.state[2], tr.state[3]))
        if speed > self.config.max_speed:
            tr.state[2:] *= self.config.max_speed / speed

    def _new_track(self, z: np.ndarray) -> Track:
        c = self.config
        cov = np.diag([c.meas_std ** 2, c.meas_std ** 2,
                       c.init_speed_std ** 2, c.init_speed_std ** 2])
        tr = Track(self._next_id, np.array([z[0], z[1], 0.0, 0.0]), cov,
                   last_z=(float(z[0]), float(z[1])))
        self._next_id += 1
        if c.min_hits <= 1:
            tr.confirmed = True
        return tr

    # -- one frame set -----------------------------------------------------------------
    def _remember(self, tr: Track, desc: np.ndarray | None) -> None:
        """Fold one descriptor into the track's running mean, band by band."""
        if desc is None or not desc.any():
            return
        if tr.appearance is None:
            tr.appearance = desc.astype(np.float32).copy()
            return
        cells = self.config.appearance_bins ** 2
        old = tr.appearance.reshape(-1, cells)
        new = desc.reshape(-1, cells)
        a = self.config.appearance_alpha
        has_old = old.sum(axis=1, keepdims=True) > 0
        has_new = new.sum(axis=1, keepdims=True) > 0
        mixed = np.where(has_old & has_new, (1 - a) * old + a * new,
                         np.where(has_new, new, old))
        tr.appearance = mixed.astype(np.float32).reshape(-1)

    def _appearance_cost(self, tracks: list[Track], desc: np.ndarray) -> np.ndarray:
        """(T, N) appearance distances, :data:`dchm.appearance.MISSING` where unknown."""
        from .appearance import MISSING, distance_matrix

        out = np.full((len(tracks), len(desc)), MISSING)
        have = [i for i, tr in enumerate(tracks) if tr.appearance is not None]
        if have and len(desc):
            mem = np.stack([tracks[i].appearance for i in have])  # type: ignore[misc]
            out[have] = distance_matrix(mem, desc, mem.shape[1] // self.config.appearance_bins ** 2)
        return out

    def _revive(self, z: np.ndarray, desc: np.ndarray, todo: np.ndarray,
                t: float) -> dict[int, Track]:
        """Detections ``todo`` (indices) that lost tracks take back: detection -> track."""
        c = self.config
        if not self.lost or todo.size == 0:
            return {}
        app = self._appearance_cost(self.lost, desc[todo])
        last = np.array([tr.state[:2] for tr in self.lost]).reshape(-1, 2)
        dist = np.linalg.norm(last[:, None, :] - z[todo][None, :, :], axis=2)
        elapsed = np.array([max(t - tr.last_seen, 1e-6) for tr in self.lost])
        ok = (app <= c.reid_max_distance) & (dist <= c.max_speed * elapsed[:, None] + c.gate_m)
        rows, cols = assign(np.where(ok, app, np.inf), c.reid_max_distance)
        out: dict[int, Track] = {}
        for r, k in zip(rows, cols, strict=True):
            tr = self.lost[r]
            zk = z[todo[k]]
            tr.state = np.array([zk[0], zk[1], 0.0, 0.0])
            tr.cov = np.diag([c.meas_std ** 2, c.meas_std ** 2,
                              c.init_speed_std ** 2, c.init_speed_std ** 2])
            tr.missed, tr.streak, tr.lost_at = 0, 1, None
            tr.hits += 1
            tr.last_seen = t
            tr.last_z = (float(zk[0]), float(zk[1]))
            tr.how = "reidentified"
            tr.association = max(0.0, 1.0 - float(app[r, k]) / max(c.reid_max_distance, 1e-9))
            self._remember(tr, desc[todo[k]])
            out[int(todo[k])] = tr
        taken = set(map(id, out.values()))
        self.lost = [tr for tr in self.lost if id(tr) not in taken]
        return out

    def _match(self, cost: np.ndarray, limit: float) -> tuple[np.ndarray, np.ndarray]:
        """The first matching of tracks (rows of ``cost``) and detections (``matching``)."""
        if self.config.matching == "min_cost":
            return assign_min_cost(cost, limit)
        return assign(cost, limit)

    def gate(self, dt: float) -> float:
        """The matching gate for a frame set ``dt`` seconds after the previous one, metres:
        ``max(gate_m, gate_speed * dt)``."""
        return max(self.config.gate_m, self.config.gate_speed * dt)

    def describe(self, detections: Any, masks: Any, images: Any, cameras: Any
                 ) -> np.ndarray | None:
        """The descriptors :meth:`update` takes, as this tracker's settings want them:
        :func:`dchm.appearance.descriptors_for` with one block per camera of ``cameras``
        (the site's names, in a fixed order), ``appearance_bins`` and
        ``appearance_stride``; ``None`` when the tracker does not use appearance.
        detections / masks / images: as :func:`~dchm.appearance.descriptors_for` takes them."""
        if not self.uses_appearance:
            return None
        from .appearance import descriptors_for

        c = self.config
        return descriptors_for(detections, masks, images, bins=c.appearance_bins,
                               cameras=list(cameras), stride=c.appearance_stride)

    @property
    def uses_appearance(self) -> bool:
        """Whether descriptors given to :meth:`update` are used (appearance in the cost,
        re-identification or recovery on)."""
        c = self.config
        return c.appearance_weight > 0 or c.reid_s > 0 or c.recover_speed > 0

    def _recover(self, z: np.ndarray, desc: np.ndarray, taken_tracks: set[int],
                 taken_dets: set[int], t: float, dt: float
                 ) -> list[tuple[int, int, str, float]]:
        """Second-chance pairs (track index, detection index, ``"recovered"``, how sure)
        between the confirmed tracks and the detections the first matching left alone
        (``recover_speed``)."""
        c = self.config
        rows = [i for i, tr in enumerate(self.tracks) if i not in taken_tracks and tr.confirmed]
        cols = [k for k in range(len(z)) if k not in taken_dets]
        if not rows or not cols:
            return []
        tracks = [self.tracks[i] for i in rows]
        app = self._appearance_cost(tracks, desc[cols])
        last = np.array([tr.last_z for tr in tracks]).reshape(-1, 2)
        reach = np.array([c.recover_speed * max(t - tr.last_seen, dt) + c.gate_m / 2
                          for tr in tracks])
        far = np.linalg.norm(last[:, None, :] - z[cols][None, :, :], axis=2)
        limit = np.full(app.shape, c.recover_max_distance)
        if c.recover_distinct_ratio > 0 and c.recover_distinct_distance > c.recover_max_distance:
            others = self._others_distance(tracks, desc[cols])
            distinct = app <= c.recover_distinct_ratio * others
            limit = np.where(distinct, c.recover_distinct_distance, limit)
        ok = (far <= reach[:, None]) & (app <= limit)
        r, k = assign(np.where(ok, app, np.inf), float(limit.max()))
        return [(rows[a], cols[b], "recovered",
                 1.0 - float(app[a, b]) / max(float(limit[a, b]), 1e-9))
                for a, b in zip(r.tolist(), k.tolist(), strict=True)]

    def _others_distance(self, tracks: list[Track], desc: np.ndarray) -> np.ndarray:
        """(T, N): for each of ``tracks`` and each descriptor, the smallest appearance
        distance of that descriptor to any *other* confirmed track (1 when there is none)."""
        conf = [tr for tr in self.tracks if tr.confirmed]
        n = len(desc)
        if len(conf) < 2:
            return np.ones((len(tracks), n))
        every = self._appearance_cost(conf, desc)  # (C, N)
        order = np.argsort(every, axis=0, kind="stable")
        best, second = every[order[0], np.arange(n)], every[order[1], np.arange(n)]
        where = {id(tr): i for i, tr in enumerate(conf)}
        own = np.array([where.get(id(tr), -1) for tr in tracks])
        return np.where(own[:, None] == order[0][None, :], second[None, :], best[None, :])

    def update(self, positions: np.ndarray, t: float | None = None,
               descriptors: np.ndarray | None = None) -> TrackUpdate:
        """Advance to time ``t`` (seconds) and take this frame set's detections.

        positions: (N, 2) ground positions, metres (N may be 0). t: the frame set's time;
        ``None`` = ``default_dt`` after the previous one. A time that goes backwards (a
        restarted stream) resets the tracker. descriptors: optional (N, D) appearance
        descriptors (:func:`dchm.appearance.descriptors_for`; an all-zero row = unknown);
        used only when :attr:`uses_appearance`.

        Returns a :class:`TrackUpdate`: per detection its confirmed track id (or -1), and
        the confirmed tracks reported for this frame set.
        """
        c = self.config
        z = np.asarray(positions, np.float64).reshape(-1, 2)
        if t is None:
            t = (self._t + c.default_dt) if self._t is not None else 0.0
        t = float(t)
        if self._t is not None and t < self._t:
            self.reset()
        dt = c.default_dt if self._t is None else max(t - self._t, 1e-6)
        self._t = t
        self.frame_sets += 1
        if self.tracks:
            self._predict(dt)
        desc = None
        if descriptors is not None and self.uses_appearance:
            desc = np.asarray(descriptors, np.float32)
            desc = desc.reshape(len(z), desc.shape[-1] if desc.ndim > 1 else -1)
        # Detections with a neighbour closer than appearance_isolation_m may carry a
        # neighbour's pixels (their masks touch): they are matched but not remembered.
        crowded = np.zeros(len(z), bool)
        if desc is not None and len(z) > 1 and c.appearance_isolation_m > 0:
            dd = np.linalg.norm(z[:, None, :] - z[None, :, :], axis=2)
            np.fill_diagonal(dd, np.inf)
            crowded = dd.min(axis=1) < c.appearance_isolation_m
        pred = np.array([tr.state[:2] for tr in self.tracks]).reshape(-1, 2)
        cost = np.linalg.norm(pred[:, None, :] - z[None, :, :], axis=2)
        gate = self.gate(dt)
        if desc is not None and c.appearance_weight > 0:
            app = self._appearance_cost(self.tracks, desc)
            cost = np.where((cost <= gate) & (app <= c.appearance_gate),
                            cost + c.appearance_weight * app, np.inf)
            limit = gate + c.appearance_weight
        else:
            limit = gate
        rows, cols = self._match(cost, limit)
        det_track = np.full(len(z), -1, np.int64)
        pairs = [(r, k, "matched", 1.0 - float(cost[r, k]) / limit)
                 for r, k in zip(rows.tolist(), cols.tolist(), strict=True)]
        if desc is not None and c.recover_speed > 0:
            pairs += self._recover(z, desc, set(rows.tolist()), set(cols.tolist()), t, dt)
        matched_tracks = {r for r, *_ in pairs}
        for r, k, how, sure in pairs:
            tr = self.tracks[r]
            tr.how, tr.association = how, max(0.0, min(1.0, sure))
            self._correct(tr, z[k])
            tr.last_seen = t
            tr.last_z = (float(z[k, 0]), float(z[k, 1]))
            if desc is not None and not crowded[k]:
                self._remember(tr, desc[k])
            tr.hits += 1
            tr.streak += 1
            tr.missed = 0
            tr.age += 1
            if not tr.confirmed and tr.streak >= c.min_hits:
                tr.confirmed = True
            det_track[k] = r
        survivors: list[Track] = []
        for i, tr in enumerate(self.tracks):
            if i in matched_tracks:
                survivors.append(tr)
                continue
            tr.missed += 1
            tr.streak = 0
            tr.age += 1
            tr.state[2:] *= c.coast_damping
            if tr.confirmed and tr.missed < c.max_missed:
                survivors.append(tr)
            elif tr.confirmed and c.reid_s > 0 and tr.appearance is not None:
                tr.lost_at = t
                self.lost.append(tr)
        self.lost = [tr for tr in self.lost if tr.lost_at is not None
                     and t - tr.lost_at <= c.reid_s][-c.max_lost:]  # newest kept
        for tr in self.lost:
            if tr.lost_at != t:
                tr.age += 1
        index_of = {id(tr): i for i, tr in enumerate(self.tracks)}
        todo = np.flatnonzero(det_track < 0)
        revived = (self._revive(z, desc, todo, t) if desc is not None and c.reid_s > 0
                   else {})
        new_tracks = []
        taken = z[det_track >= 0]
        for k in todo:
            if int(k) in revived:
                new_tracks.append((k, revived[int(k)]))
                continue
            if c.birth_clearance_m > 0 and len(taken) and float(np.min(np.linalg.norm(
                    taken - z[k], axis=1))) < c.birth_clearance_m:
                continue  # a second detection of a tracked person: no new track
            tr = self._new_track(z[k])
            tr.last_seen = t
            if desc is not None:
                self._remember(tr, desc[k])
            new_tracks.append((k, tr))
        ids = np.full(len(z), -1, np.int64)
        reported: list[TrackedPoint] = []
        def point(tr: Track, k: int) -> TrackedPoint:
            if k < 0:
                return TrackedPoint(tr.id, *tr.position, *tr.velocity, -1, True, tr.age,
                                    tr.hits, "bridged", 0.0)
            return TrackedPoint(tr.id, *tr.position, *tr.velocity, k, False, tr.age,
                                tr.hits, tr.how, tr.association)

        for k in range(len(z)):
            r = det_track[k]
            if r >= 0:
                tr = self.tracks[r]
                if tr.confirmed:
                    ids[k] = tr.id
                    reported.append(point(tr, int(k)))
        for k, tr in new_tracks:
            if tr.confirmed:
                ids[k] = tr.id
                reported.append(point(tr, int(k)))
        for tr in survivors:
            if index_of[id(tr)] not in matched_tracks and tr.confirmed and \
                    tr.missed <= c.bridge:
                reported.append(point(tr, -1))
        self.tracks = survivors + [tr for _, tr in new_tracks]
        reported.sort(key=lambda p: p.id)
        return TrackUpdate(ids, reported)


def track_sequence(frames: list[np.ndarray], times: list[float] | None = None,
                   config: TrackerConfig | None = None,
                   descriptors: list[np.ndarray | None] | None = None) -> list[TrackUpdate]:
    """Track a whole sequence: ``frames[i]`` (N_i, 2) metres at ``times[i]`` seconds, with
    ``descriptors[i]`` (N_i, D) appearance descriptors when given (``None`` items: none for
    that frame set)."""
    tracker = Tracker(config)
    ts: list[float | None] = list(times) if times is not None else [None] * len(frames)
    if len(ts) != len(frames):
        raise ValueError(f"track_sequence: {len(frames)} frames but {len(ts)} times")
    ds: list[np.ndarray | None] = (list(descriptors) if descriptors is not None
                                   else [None] * len(frames))
    if len(ds) != len(frames):
        raise ValueError(f"track_sequence: {len(frames)} frames but {len(ds)} descriptors")
    return [tracker.update(p, t, d) for p, t, d in zip(frames, ts, ds, strict=True)]
