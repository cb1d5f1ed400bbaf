"""People: body shapes, clothes, and smooth walking over frames.

A person is six ellipsoids in world metres: head, torso, two legs (hip to a foot on the
ground, so both feet always touch z = 0) and two arms, swinging with the walking phase.
Walkers (a single person, or a dense cluster with ``groups``) keep a constant speed, turn
gently (Ornstein-Uhlenbeck heading noise), steer away from each other and from the area
edges, and are projected back to a hard minimum centre distance every sub-step.
With ``pause_fraction`` some walkers stand still once (:class:`Pauses`): position, heading
and gait phase frozen, the body turning a little to and fro; the others steer around them
and the separation projection never pushes them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..calibration import GroundArea
from .config import SceneConfig, SimulationError

__all__ = [
    "PART_NAMES",
    "Bodies",
    "Trajectories",
    "Pauses",
    "BodyParts",
    "make_bodies",
    "draw_pauses",
    "simulate_walk",
    "body_parts",
]

#: Part order of :class:`BodyParts` (index = part id).
PART_NAMES = ("head", "torso", "leg_left", "leg_right", "arm_left", "arm_right")
_REF_HEIGHT = 1.75  # metres; body proportions below are for this height
_PROJECTION_ITERS = 6
_SWAY_PERIOD = (4.0, 8.0)  # seconds, range of one to-and-fro turn of a standing person

_SKIN = np.array([[0.96, 0.80, 0.69], [0.87, 0.67, 0.52], [0.72, 0.52, 0.38],
                  [0.55, 0.38, 0.26], [0.38, 0.26, 0.18]])
_HAIR = np.array([[0.08, 0.06, 0.05], [0.25, 0.16, 0.09], [0.45, 0.32, 0.18],
                  [0.75, 0.62, 0.40], [0.55, 0.55, 0.55]])


@dataclass(frozen=True)
class Bodies:
    """Static attributes of P people (arrays of length P).

    height: (P,) metres; width: (P,) build factor; speed: (P,) m/s; group: (P,) walker
    index; skin, hair, shirt, trousers: (P, 3) RGB albedo in [0, 1].
    """

    height: np.ndarray
    width: np.ndarray
    speed: np.ndarray
    group: np.ndarray
    skin: np.ndarray
    hair: np.ndarray
    shirt: np.ndarray
    trousers: np.ndarray

    def __len__(self) -> int:
        return int(self.height.shape[0])


@dataclass(frozen=True)
class Trajectories:
    """Ground positions over F frames of P people.

    positions: (F, P, 2) metres (x, y) of the body centre line on the ground;
    headings: (F, P) radians, walking direction (0 = +x);
    phases: (F, P) radians, gait phase (legs and arms swing with ``sin(phase)``);
    standing: (F, P) bool, the person is in a pause at that frame (its position equals
    the previous and next frame's while both are in the same pause).
    """

    positions: np.ndarray
    headings: np.ndarray
    phases: np.ndarray
    standing: np.ndarray


@dataclass(frozen=True)
class Pauses:
    """When each of G walkers stands still: frames ``start <= f < stop`` (clipped to the
    sequence; ``start == stop`` = never). sway: (G,) rad/s, angular frequency of the
    standing body's slow to-and-fro turn (a period of 4 to 8 s)."""

    start: np.ndarray
    stop: np.ndarray
    sway: np.ndarray

    @classmethod
    def none(cls, walkers: int) -> Pauses:
        """Nobody pauses."""
        z = np.zeros(walkers, np.int64)
        return cls(z, z.copy(), np.zeros(walkers))

    def active(self, frame: int) -> np.ndarray:
        """(G,) bool: walkers standing at ``frame``."""
        return (self.start <= frame) & (frame < self.stop)


@dataclass(frozen=True)
class BodyParts:
    """K ellipsoids of one person at one frame.

    centres: (K, 3) metres; axes: (K, 3, 3), columns = unit principal axes;
    semi: (K, 3) semi-axis lengths (metres) along those columns; albedo: (K, 3) RGB in
    [0, 1]; hair: (3,) RGB of the upper head (the head part is ``PART_NAMES`` index 0).
    """

    centres: np.ndarray
    axes: np.ndarray
    semi: np.ndarray
    albedo: np.ndarray
    hair: np.ndarray

    def horizontal_radius(self, xy: np.ndarray) -> float:
        """Bounding radius (metres) of all parts around the ground point ``xy`` (2,)."""
        d = np.linalg.norm(self.centres[:, :2] - np.asarray(xy)[None], axis=1)
        return float(np.max(d + self.semi.max(axis=1)))

    def top(self) -> float:
        """Highest z (metres) any part can reach."""
        return float(np.max(self.centres[:, 2] + self.semi.max(axis=1)))


def _hsv_to_rgb(h: np.ndarray, s: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Vectorised HSV (all in [0, 1]) -> (N, 3) RGB."""
    i = np.floor(h * 6).astype(int) % 6
    f = h * 6 - np.floor(h * 6)
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    table = np.stack([np.stack([v, t, p], 1), np.stack([q, v, p], 1), np.stack([p, v, t], 1),
                      np.stack([p, q, v], 1), np.stack([t, p, v], 1), np.stack([v, p, q], 1)])
    return table[i, np.arange(h.shape[0])]


def _group_sizes(config: SceneConfig, rng: np.random.Generator) -> list[int]:
    if not config.groups:
        return [1] * config.people
    sizes: list[int] = []
    left = config.people
    while left > 0:
        k = int(rng.integers(config.group_size[0], config.group_size[1] + 1))
        sizes.append(min(k, left))
        left -= sizes[-1]
    return sizes


def make_bodies(config: SceneConfig, rng: np.random.Generator) -> Bodies:
    """Draw heights, builds, speeds, clusters and clothes colours of ``config.people``."""
    n = config.people
    sizes = _group_sizes(config, rng)
    group = np.repeat(np.arange(len(sizes)), sizes).astype(np.int64)
    height = rng.uniform(*config.person_height, n)
    width = rng.uniform(*config.width_scale, n)
    speed_g = rng.uniform(*config.speed, len(sizes))
    skin = _SKIN[rng.integers(0, len(_SKIN), n)] * rng.uniform(0.92, 1.05, (n, 1))
    hair = _HAIR[rng.integers(0, len(_HAIR), n)]
    # Shirts: any hue, varied saturation and value; trousers: a different, usually darker
    # hue (never the shirt's own colour).
    shirt = _hsv_to_rgb(rng.random(n), rng.uniform(0.2, 0.9, n), rng.uniform(0.25, 0.95, n))
    th = (rng.random(n) * 0.6 + 0.2 + 0.0) % 1.0
    trousers = _hsv_to_rgb(th, rng.uniform(0.1, 0.7, n), rng.uniform(0.12, 0.6, n))
    return Bodies(height, width, speed_g[group], group, np.clip(skin, 0, 1), hair, shirt,
                  trousers)


def _formation(n: int, spacing: float) -> np.ndarray:
    """(n, 2) offsets of a compact cluster: one in the centre, the rest on a ring."""
    if n == 1:
        return np.zeros((1, 2))
    ring = n - 1
    r = max(spacing, spacing / (2 * math.sin(math.pi / ring))) if ring > 1 else spacing
    a = 2 * math.pi * np.arange(ring) / ring
    return np.concatenate([np.zeros((1, 2)), r * np.stack([np.cos(a), np.sin(a)], 1)])


def _rot(theta: np.ndarray) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def _place(radii: np.ndarray, lo: np.ndarray, hi: np.ndarray, rng: np.random.Generator,
           ) -> np.ndarray:
    """Non-overlapping start points (G, 2): |p_i - p_j| >= r_i + r_j (+ slack when it fits)."""
    g = radii.shape[0]
    pts = np.zeros((g, 2))
    for slack in (0.5, 0.2, 0.0):
        ok = True
        for i in range(g):
            a, b = lo + radii[i], hi - radii[i]
            if np.any(b < a):
                raise SimulationError("scene config: group_spacing too large for the area")
            for _ in range(3000):
                p = rng.uniform(a, b)
                if i == 0 or np.all(np.linalg.norm(pts[:i] - p, axis=1)
                                    >= radii[:i] + radii[i] + slack):
                    pts[i] = p
                    break
            else:
                ok = False
                break
        if ok:
            return pts
    raise SimulationError(
        f"scene config: people = {int(radii.shape[0])} walkers do not fit in the area "
        "with the requested min_separation")


def draw_pauses(config: SceneConfig, walkers: int, rng: np.random.Generator) -> Pauses:
    """Pick ``round(pause_fraction * walkers)`` walkers and draw one pause each: a start in
    ``pause_start`` and a length in ``pause_frames`` (frame sets, inclusive ranges)."""
    k = min(walkers, math.floor(config.pause_fraction * walkers + 0.5))
    if k == 0:
        return Pauses.none(walkers)
    who = np.sort(rng.choice(walkers, size=k, replace=False))
    first = rng.integers(config.pause_start[0], config.pause_start[1] + 1, k)
    length = rng.integers(config.pause_frames[0], config.pause_frames[1] + 1, k)
    start, stop = np.zeros(walkers, np.int64), np.zeros(walkers, np.int64)
    start[who] = np.clip(first, 0, config.frames)
    stop[who] = np.clip(first + length, 0, config.frames)
    stop = np.maximum(stop, start)
    sway = np.zeros(walkers)
    sway[who] = 2 * math.pi / rng.uniform(*_SWAY_PERIOD, k)
    return Pauses(start, stop, sway)


def _push_apart(pos: np.ndarray, pair_min: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                fixed: np.ndarray | None) -> np.ndarray:
    """Project walker centres (G, 2) back to ``|p_i - p_j| >= pair_min`` inside [lo, hi].

    fixed: (G,) bool walkers that must not move (standing), or None: a pair of movers
    shares a correction half and half, a mover next to a fixed walker takes all of it.
    """
    ng = pos.shape[0]

    def clip(p: np.ndarray) -> np.ndarray:
        inside = np.clip(p, lo, hi)
        return inside if fixed is None else np.where(fixed[:, None], p, inside)

    share = None if fixed is None else np.where(
        fixed[:, None], 0.0, np.where(fixed[None, :], 1.0, 0.5))
    for _ in range(_PROJECTION_ITERS):
        pos = clip(pos)
        diff = pos[:, None] - pos[None]
        dist = np.linalg.norm(diff, axis=2) + np.eye(ng) * 1e9
        short = np.clip(pair_min - dist, 0, None)
        if not np.any(short > 1e-9):
            break
        if share is None:
            pos = pos + 0.5 * np.sum(diff / dist[..., None] * short[..., None], axis=1)
        else:
            pos = pos + np.sum(diff / dist[..., None] * (short * share)[..., None], axis=1)
    return clip(pos)


def simulate_walk(config: SceneConfig, bodies: Bodies, area: GroundArea,
                  rng: np.random.Generator, pauses: Pauses | None = None) -> Trajectories:
    """Walk everyone for ``config.frames`` frames, ``frame_interval`` seconds apart.

    pauses: who stands still when (default nobody); a standing walker keeps its position,
    heading and gait phase from the pause's first frame to its last. Returns positions that
    stay at least ``edge_margin`` inside the area and (up to the projection's accuracy) at
    least ``min_separation`` apart.
    """
    n, nf = len(bodies), config.frames
    if n == 0:
        return Trajectories(np.zeros((nf, 0, 2)), np.zeros((nf, 0)), np.zeros((nf, 0)),
                            np.zeros((nf, 0), bool))
    ng = int(bodies.group.max()) + 1
    pauses = pauses if pauses is not None else Pauses.none(ng)
    members = [np.flatnonzero(bodies.group == g) for g in range(ng)]
    offsets = np.zeros((n, 2))
    g_radius = np.zeros(ng)
    for g, idx in enumerate(members):
        form = _formation(len(idx), max(config.group_spacing, config.min_separation))
        # Shuffle which member stands where; small irregularity in the cluster.
        form = form[rng.permutation(len(idx))] + rng.uniform(-0.05, 0.05, form.shape)
        offsets[idx] = form
        g_radius[g] = np.max(np.linalg.norm(form, axis=1)) + config.min_separation / 2
    lo = np.array([area.x_range[0], area.y_range[0]]) + config.edge_margin
    hi = np.array([area.x_range[1], area.y_range[1]]) - config.edge_margin
    pos = _place(g_radius, lo, hi, rng)
    heading = rng.uniform(-math.pi, math.pi, ng)
    omega = np.zeros(ng)
    speed = np.array([bodies.speed[idx[0]] for idx in members])
    stride = 1.4 * bodies.height / _REF_HEIGHT  # metres per gait cycle
    phase = rng.uniform(0, 2 * math.pi, n)
    dt = config.frame_interval / config.substeps
    out_p = np.zeros((nf, n, 2))
    out_h = np.zeros((nf, n))
    out_ph = np.zeros((nf, n))
    out_st = np.zeros((nf, n), bool)
    gidx = bodies.group

    def persons() -> np.ndarray:
        return pos[gidx] + np.einsum("nij,nj->ni", _rot(heading[gidx]), offsets)

    pair_min = g_radius[:, None] + g_radius[None, :]
    sway_amp = math.radians(config.pause_sway_deg)
    for f in range(nf):
        if f > 0:
            # Standing through this interval: in a pause at both its ends.
            still = pauses.active(f - 1) & pauses.active(f)
            fixed = still if np.any(still) else None
            for _ in range(config.substeps):
                held = heading
                omega += -omega / config.turn_time * dt + config.turn_noise * math.sqrt(dt) \
                    * rng.standard_normal(ng)
                heading = heading + omega * dt
                # Avoidance push: area edges and other walkers.
                inner_lo, inner_hi = lo + g_radius[:, None], hi - g_radius[:, None]
                zone = config.edge_zone
                push = (np.clip(zone - (pos - inner_lo), 0, None)
                        - np.clip(zone - (inner_hi - pos), 0, None)) / zone
                diff = pos[:, None] - pos[None]
                dist = np.linalg.norm(diff, axis=2) + np.eye(ng)
                clear = dist - pair_min
                w = np.clip((config.avoid_radius - clear) / config.avoid_radius, 0, None)
                np.fill_diagonal(w, 0.0)
                push += np.sum(diff / dist[..., None] * w[..., None], axis=1)
                d = np.stack([np.cos(heading), np.sin(heading)], 1)
                want = np.arctan2(*(d + config.steer_gain * push)[:, ::-1].T)
                turn = np.clip((want - heading + math.pi) % (2 * math.pi) - math.pi,
                               -config.max_turn_rate * dt, config.max_turn_rate * dt)
                heading = heading + turn
                step = speed[:, None] * np.stack([np.cos(heading), np.sin(heading)], 1) * dt
                if fixed is not None:
                    # Standing: no step, no turning; the turning noise restarts from rest.
                    heading = np.where(fixed, held, heading)
                    omega = np.where(fixed, 0.0, omega)
                    step = np.where(fixed[:, None], 0.0, step)
                prev = pos.copy()
                pos = _push_apart(pos + step, pair_min, inner_lo, inner_hi, fixed)
                moved = np.linalg.norm(pos - prev, axis=1)
                phase = phase + 2 * math.pi * moved[gidx] / stride
        out_p[f] = persons()
        out_h[f] = heading[gidx]
        out_ph[f] = phase
        standing = pauses.active(f)
        if np.any(standing) and sway_amp > 0:
            # From 0 at the pause's first frame, so the body does not jerk when it stops.
            t = (f - pauses.start) * config.frame_interval
            turn_now = sway_amp * np.sin(pauses.sway * t)
            out_h[f] += np.where(standing, turn_now, 0.0)[gidx]
        out_st[f] = standing[gidx]
    return Trajectories(out_p, out_h, out_ph, out_st)


def _segment_ellipsoid(a: np.ndarray, b: np.ndarray, lateral: np.ndarray, r_fwd: float,
                       r_lat: float, extra: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ellipsoid around the segment a-b: centre (3,), axes (3, 3) columns, semi (3,)."""
    seg = b - a
    length = float(np.linalg.norm(seg))
    e_long = seg / length
    e_fwd = np.cross(lateral, e_long)
    e_fwd /= np.linalg.norm(e_fwd)
    e_lat = np.cross(e_long, e_fwd)
    return (a + b) / 2, np.stack([e_fwd, e_lat, e_long], 1), np.array(
        [r_fwd, r_lat, length / 2 + extra])


def body_parts(bodies: Bodies, person: int, xy: np.ndarray, heading: float, phase: float,
               ) -> BodyParts:
    """The six ellipsoids of ``person`` standing at ground point ``xy`` (2,) metres."""
    h = float(bodies.height[person])
    k = h / _REF_HEIGHT
    s = float(bodies.width[person]) * k
    fwd = np.array([math.cos(heading), math.sin(heading), 0.0])
    lat = np.array([-math.sin(heading), math.cos(heading), 0.0])
    up = np.array([0.0, 0.0, 1.0])
    base = np.array([xy[0], xy[1], 0.0])
    frame = np.stack([fwd, lat, up], 1)
    swing = math.sin(phase)
    centres, axes, semi = [], [], []
    # Head: slightly taller than wide.
    centres.append(base + up * (h - 0.125 * k))
    axes.append(frame)
    semi.append(np.array([0.100 * k, 0.090 * k, 0.125 * k]))
    # Torso: hips (0.495 h) to shoulders (0.855 h), touching the head.
    centres.append(base + up * (0.675 * h))
    axes.append(frame)
    semi.append(np.array([0.12 * s, 0.19 * s, 0.18 * h]))
    # Legs: hip joint to a foot on the ground, feet swinging in opposition.
    hip_z = 0.50 * h
    for side, sgn in ((1.0, 1.0), (-1.0, -1.0)):
        hip = base + up * hip_z + lat * (0.09 * s * side)
        foot = base + lat * (0.10 * s * side) + fwd * (0.30 * k * swing * sgn)
        c, ax, se = _segment_ellipsoid(foot, hip, lat, 0.085 * k, 0.075 * s, 0.03 * k)
        centres.append(c)
        axes.append(ax)
        semi.append(se)
    # Arms: shoulder to hand, swinging against the leg on the same side.
    for side, sgn in ((1.0, -1.0), (-1.0, 1.0)):
        shoulder = base + up * (0.80 * h) + lat * ((0.19 * s + 0.045 * k) * side)
        hand = base + up * (0.47 * h) + lat * ((0.21 * s + 0.05 * k) * side) \
            + fwd * (0.20 * k * swing * sgn)
        c, ax, se = _segment_ellipsoid(hand, shoulder, lat, 0.048 * k, 0.045 * k, 0.02 * k)
        centres.append(c)
        axes.append(ax)
        semi.append(se)
    albedo = np.stack([bodies.skin[person], bodies.shirt[person], bodies.trousers[person],
                       bodies.trousers[person], bodies.shirt[person], bodies.shirt[person]])
    return BodyParts(np.stack(centres), np.stack(axes), np.stack(semi), albedo,
                     bodies.hair[person].copy())
