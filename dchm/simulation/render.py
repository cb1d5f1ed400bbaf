"""A vectorised numpy ray caster for the synthetic sites.

Every pixel casts one ray through its centre. Ray parameters are camera z-depths: a ray
``origin + t * dir`` has ``dir``'s camera-z component 1, so the hit parameter ``t`` *is* the
z-depth written to the depth maps (metres). Surfaces: the ground plane z = 0 (procedural
paving inside the area, asphalt outside), the facades around the site, static boxes, and
people (ellipsoids, intersected only inside each person's projected bounding box, with an
exact z-test against everything nearer). Shading is Lambertian under one sun plus ambient
light; colours are linear RGB in [0, 1] until the final 8-bit conversion.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..calibration import Camera, GroundArea
from ..geometry import pixel_grid, pixel_rays
from .layouts import StaticBox
from .people import BodyParts

__all__ = [
    "KIND_SKY",
    "KIND_GROUND",
    "KIND_WALL",
    "KIND_OBJECT",
    "KIND_PERSON",
    "Lighting",
    "Background",
    "camera_rays",
    "ground_albedo",
    "render_background",
    "intersect_ellipsoids",
    "PeopleLayer",
    "render_people",
    "cast_shadows",
    "finish_image",
]

#: Surface kinds of the background ``kind`` map.
KIND_SKY, KIND_GROUND, KIND_WALL, KIND_OBJECT, KIND_PERSON = 0, 1, 2, 3, 4

_TILE = 0.6  # metres, paving tile side inside the area
_GROUT = 0.018  # metres, grout half-width
_NEAR = 0.05  # metres: nearest z-depth a surface is rendered at
_BOX_SAMPLES = 16  # points on each ring of a person's bounding cylinder


@dataclass(frozen=True)
class Lighting:
    """One sun and ambient light.

    sun: (3,) unit vector pointing *towards* the sun; ambient, diffuse: shading weights
    (``shade = ambient + diffuse * max(0, n . sun)``); sky_low, sky_high: (3,) RGB of the sky
    at the horizon and overhead; texture: (4, 3) random phases/directions of the ground's
    low-frequency stain pattern; walls: (4, 3) facade albedos (x-min, x-max, y-min, y-max).
    """

    sun: np.ndarray
    ambient: float
    diffuse: float
    sky_low: np.ndarray
    sky_high: np.ndarray
    texture: np.ndarray
    walls: np.ndarray

    @classmethod
    def random(cls, rng: np.random.Generator) -> Lighting:
        az = rng.uniform(-np.pi, np.pi)
        el = np.radians(rng.uniform(40.0, 60.0))
        sun = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        return cls(sun=sun, ambient=0.45, diffuse=0.65,
                   sky_low=np.array([0.78, 0.84, 0.92]), sky_high=np.array([0.42, 0.60, 0.88]),
                   texture=rng.uniform(0, 1, (4, 3)), walls=rng.uniform(0.35, 0.8, (4, 3)))

    def shade(self, normals: np.ndarray) -> np.ndarray:
        """(N, 3) unit normals -> (N,) shading factor."""
        return (self.ambient + self.diffuse * np.clip(normals @ self.sun, 0, None)).astype(
            np.float32)


@dataclass(frozen=True)
class Background:
    """The empty site seen by one camera.

    rgb: (H, W, 3) float32 linear RGB in [0, 1]; depth: (H, W) float32 z-depth metres,
    ``inf`` on sky; kind: (H, W) uint8 surface kind (``KIND_*``).
    """

    rgb: np.ndarray
    depth: np.ndarray
    kind: np.ndarray


def camera_rays(cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Origin (3,) float64 and (H, W, 3) float32 directions with camera-z component 1.

    Pinhole cameras are computed by broadcasting (fast); distorted ones go through
    :func:`dchm.geometry.pixel_rays`.
    """
    if cam.is_distorted:
        o, d = pixel_rays(pixel_grid(cam.height, cam.width), cam)
        return o, d.astype(np.float32).reshape(cam.height, cam.width, 3)
    Kinv = np.linalg.inv(cam.K)
    u = np.arange(cam.width, dtype=np.float64)[None, :]
    v = np.arange(cam.height, dtype=np.float64)[:, None]
    xn = Kinv[0, 0] * u + Kinv[0, 1] * v + Kinv[0, 2]
    yn = Kinv[1, 1] * v + Kinv[1, 2] + 0.0 * u
    R = cam.R
    out = np.empty((cam.height, cam.width, 3), np.float32)
    for k in range(3):  # world direction = R^T (xn, yn, 1)
        out[..., k] = R[0, k] * xn + R[1, k] * yn + R[2, k]
    return cam.center, out


def _hash01(i: np.ndarray, j: np.ndarray, salt: int) -> np.ndarray:
    """Deterministic integer hash of lattice cells -> float32 in [0, 1)."""
    h = (i.astype(np.int64) * 73856093) ^ (j.astype(np.int64) * 19349663) ^ (salt * 83492791)
    h = (h ^ (h >> 13)) * 1274126177
    h = h ^ (h >> 16)
    return ((h & 0xFFFF).astype(np.float32)) / np.float32(65536.0)


def ground_albedo(x: np.ndarray, y: np.ndarray, area: GroundArea, texture: np.ndarray,
                  ) -> np.ndarray:
    """Ground colour at world points (x, y) (N,) metres -> (N, 3) float32 RGB.

    Inside the area: square paving tiles with per-tile brightness and hue, darker grout
    and low-frequency stains; outside: grainy asphalt with the same stains.
    """
    x = x.astype(np.float32)
    y = y.astype(np.float32)
    stain = np.zeros_like(x)
    for a, b, c in texture[:3]:
        ang = 2 * np.pi * a
        freq = np.float32(0.15 + 0.5 * b)
        stain += np.sin(freq * (np.cos(ang) * x + np.sin(ang) * y) + np.float32(2 * np.pi * c))
    stain = np.float32(1.0) + np.float32(0.05) * stain
    inside = area.contains(np.stack([x, y], 1))
    out = np.empty((x.shape[0], 3), np.float32)
    # Paving.
    xi, yi = x[inside] / _TILE, y[inside] / _TILE
    ti, tj = np.floor(xi), np.floor(yi)
    r1 = _hash01(ti, tj, 1)
    r2 = _hash01(ti, tj, 2)
    base = np.array([0.62, 0.58, 0.52], np.float32)
    col = base[None] * (0.82 + 0.3 * r1)[:, None]
    col[:, 2] *= 0.9 + 0.2 * r2
    fx, fy = xi - ti, yi - tj
    edge = np.minimum(np.minimum(fx, 1 - fx), np.minimum(fy, 1 - fy)) * _TILE
    col[edge < _GROUT] *= np.float32(0.55)
    out[inside] = col * stain[inside, None]
    # Asphalt.
    xo, yo = x[~inside], y[~inside]
    g = _hash01(np.floor(xo / 0.05), np.floor(yo / 0.05), 3)
    col = np.array([0.30, 0.30, 0.32], np.float32)[None] * (0.85 + 0.3 * g)[:, None]
    out[~inside] = col * stain[~inside, None]
    return out


def _slab(o: np.ndarray, inv: tuple[np.ndarray, np.ndarray, np.ndarray], lo: np.ndarray,
          hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ray / axis-aligned box (slab test) for rays ``o + t d`` given ``inv = 1 / d`` per
    axis ((N,) each, no zeros in d): entry t (N,) (``inf`` if missed) and entry axis (N,)."""
    t_in = np.full(inv[0].shape, -np.inf, np.float32)
    t_out = np.full(inv[0].shape, np.inf, np.float32)
    axis = np.zeros(inv[0].shape, np.int8)
    for k in range(3):
        t1 = (np.float32(lo[k] - o[k])) * inv[k]
        t2 = (np.float32(hi[k] - o[k])) * inv[k]
        near = np.minimum(t1, t2)
        axis[near > t_in] = k
        np.maximum(t_in, near, out=t_in)
        np.minimum(t_out, np.maximum(t1, t2), out=t_out)
    return np.where((t_out >= t_in) & (t_in > _NEAR), t_in, np.inf), axis


def render_background(cam: Camera, area: GroundArea, boxes: Sequence[StaticBox],
                      lighting: Lighting, wall_margin: float, wall_height: float,
                      rays: tuple[np.ndarray, np.ndarray] | None = None) -> Background:
    """Ray-cast the empty site (ground, facades, static boxes, sky) for one camera."""
    o, dirs = rays if rays is not None else camera_rays(cam)
    H, W = cam.height, cam.width
    d = dirs.reshape(-1, 3)
    n = d.shape[0]
    lo = np.array([area.x_range[0] - wall_margin, area.y_range[0] - wall_margin, -1.0])
    hi = np.array([area.x_range[1] + wall_margin, area.y_range[1] + wall_margin,
                   wall_height])
    depth = np.full(n, np.inf, np.float32)
    kind = np.zeros(n, np.uint8)
    normal = np.zeros((n, 3), np.float32)
    # Facades (the ray leaves the enclosure through one of its four walls).
    dsafe = np.where(np.abs(d) < 1e-12, np.float32(1e-12), d)
    inv = (1.0 / dsafe[:, 0], 1.0 / dsafe[:, 1], 1.0 / dsafe[:, 2])
    tx = np.where(d[:, 0] > 0, (hi[0] - o[0]) * inv[0], (lo[0] - o[0]) * inv[0])
    ty = np.where(d[:, 1] > 0, (hi[1] - o[1]) * inv[1], (lo[1] - o[1]) * inv[1])
    t_wall = np.minimum(tx, ty).astype(np.float32)
    z_wall = o[2] + t_wall * d[:, 2]
    on_wall = (z_wall >= 0) & (z_wall <= wall_height) & (t_wall > _NEAR)
    depth[on_wall] = t_wall[on_wall]
    kind[on_wall] = KIND_WALL
    # Ground plane.
    with np.errstate(divide="ignore", invalid="ignore"):
        t_g = np.where(d[:, 2] < 0, -o[2] / d[:, 2], np.inf).astype(np.float32)
    g = t_g < depth
    depth[g] = t_g[g]
    kind[g] = KIND_GROUND
    normal[g] = (0.0, 0.0, 1.0)
    # Static boxes.
    box_id = np.full(n, -1, np.int32)
    for b, box in enumerate(boxes):
        t_in, axis = _slab(o, inv, np.asarray(box.lo), np.asarray(box.hi))
        hit = t_in < depth
        depth[hit] = t_in[hit]
        kind[hit] = KIND_OBJECT
        box_id[hit] = b
        nrm = np.zeros((int(hit.sum()), 3), np.float32)
        ax = axis[hit]
        nrm[np.arange(ax.shape[0]), ax] = -np.sign(d[hit, ax])
        normal[hit] = nrm
    rgb = np.empty((n, 3), np.float32)
    # Sky.
    sky = kind == KIND_SKY
    el = np.clip(d[sky, 2] / np.linalg.norm(d[sky], axis=1), 0, 1)[:, None]
    rgb[sky] = (1 - el) * lighting.sky_low + el * lighting.sky_high
    # Ground.
    pts = o[None].astype(np.float32) + d * np.where(np.isfinite(depth), depth, 0)[:, None]
    rgb[g] = ground_albedo(pts[g, 0], pts[g, 1], area, lighting.texture) * \
        lighting.shade(normal[g])[:, None]
    # Walls: facade colour per side, a window grid, a darker plinth.
    w = kind == KIND_WALL
    side = np.where(tx[w] < ty[w], np.where(d[w, 0] > 0, 1, 0), np.where(d[w, 1] > 0, 3, 2))
    nrm = np.zeros((int(w.sum()), 3), np.float32)
    nrm[side == 0, 0], nrm[side == 1, 0] = 1.0, -1.0
    nrm[side == 2, 1], nrm[side == 3, 1] = 1.0, -1.0
    along = np.where(side < 2, pts[w, 1], pts[w, 0])
    zw = pts[w, 2]
    col = lighting.walls[side].astype(np.float32)
    fu = (along / 2.5) % 1.0
    fz = (zw / 3.0) % 1.0
    window = (fu > 0.2) & (fu < 0.8) & (fz > 0.3) & (fz < 0.8) & (zw > 1.0)
    col[window] = col[window] * 0.35 + np.array([0.12, 0.16, 0.22], np.float32)
    col[zw < 0.5] *= 0.6
    rgb[w] = col * lighting.shade(nrm)[:, None]
    # Boxes.
    ob = kind == KIND_OBJECT
    if np.any(ob):
        alb = np.array([bx.albedo for bx in boxes], np.float32)[box_id[ob]]
        rgb[ob] = alb * lighting.shade(normal[ob])[:, None]
    return Background(np.clip(rgb, 0, 1).reshape(H, W, 3), depth.reshape(H, W),
                      kind.reshape(H, W))


def intersect_ellipsoids(origin: np.ndarray, dirs: np.ndarray, parts: BodyParts,
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest hit of rays with a person's ellipsoids.

    Parameters
    ----------
    origin: (3,) or (N, 3) ray origin(s), metres.
    dirs: (N, 3) float32 directions (the hit parameter is in units of ``dirs``).

    Returns
    -------
    t: (N,) float32 hit parameter (``inf`` where missed; only ``t > 0.05`` counts);
    part: (N,) int part index (-1 where missed); normal: (N, 3) float32 world unit normals.
    """
    n = dirs.shape[0]
    best = np.full(n, np.inf, np.float32)
    part = np.full(n, -1, np.int64)
    local = np.zeros((n, 3), np.float32)
    o = np.asarray(origin, np.float64)
    for k in range(parts.centres.shape[0]):
        M = (parts.axes[k] / parts.semi[k][None]).T  # diag(1/semi) Q^T
        oc = ((o - parts.centres[k]) @ M.T).astype(np.float32)
        dl = dirs @ M.T.astype(np.float32)
        a = np.einsum("ij,ij->i", dl, dl)
        if oc.ndim == 1:
            b = dl @ oc
            c = np.float32(oc @ oc - 1.0)
        else:
            b = np.einsum("ij,ij->i", dl, oc)
            c = np.einsum("ij,ij->i", oc, oc) - np.float32(1.0)
        disc = b * b - a * c
        hit = disc >= 0
        if not np.any(hit):
            continue
        idx = np.flatnonzero(hit)
        t = (-b[idx] - np.sqrt(disc[idx])) / a[idx]
        better = (t > _NEAR) & (t < best[idx])
        idx, t = idx[better], t[better]
        best[idx] = t
        part[idx] = k
        loc = (oc if oc.ndim == 1 else oc[idx]) + t[:, None] * dl[idx]
        local[idx] = loc
    normal = np.zeros((n, 3), np.float32)
    hit = part >= 0
    if np.any(hit):
        k = part[hit]
        # Gradient of |M (x - c)|^2 is M^T p_local, i.e. Q diag(1/semi) p_local.
        g = np.einsum("nij,nj->ni", parts.axes[k] / parts.semi[k][:, None, :],
                      local[hit])
        normal[hit] = g / np.linalg.norm(g, axis=1, keepdims=True)
    return best, part, normal


@dataclass
class PeopleLayer:
    """Per-view result of :func:`render_people`.

    rgb: (H, W, 3) float32; depth: (H, W) float32 (``inf`` on sky); labels: (H, W) int32
    person id + 1 (0 = not a person); windows: person id -> (v0, v1, u0, u1) pixel window
    that was ray-cast for that person.
    """

    rgb: np.ndarray
    depth: np.ndarray
    labels: np.ndarray
    windows: dict[int, tuple[int, int, int, int]]


def _pixel_window(cam: Camera, pts: np.ndarray) -> tuple[int, int, int, int] | None:
    """Pixel window (v0, v1, u0, u1) covering world points (N, 3) that bound a shape; None
    if all lie behind the camera or off the image, the whole image when some lie behind."""
    xc = pts @ cam.R.T + cam.t
    z = xc[:, 2]
    if np.all(z <= _NEAR):
        return None
    if np.any(z <= _NEAR):
        return 0, cam.height, 0, cam.width
    uv = xc[:, :2] / z[:, None] @ cam.K[:2, :2].T + cam.K[:2, 2]
    u0 = max(int(np.floor(uv[:, 0].min())), 0)
    u1 = min(int(np.ceil(uv[:, 0].max())) + 1, cam.width)
    v0 = max(int(np.floor(uv[:, 1].min())), 0)
    v1 = min(int(np.ceil(uv[:, 1].max())) + 1, cam.height)
    if u0 >= u1 or v0 >= v1:
        return None
    return v0, v1, u0, u1


def _window(cam: Camera, xy: np.ndarray, radius: float, top: float,
            ) -> tuple[int, int, int, int] | None:
    """Pixel window covering a vertical cylinder (radius, 0..top) or None if unseen."""
    a = np.linspace(0, 2 * np.pi, _BOX_SAMPLES, endpoint=False)
    ring = np.stack([xy[0] + radius * np.cos(a), xy[1] + radius * np.sin(a)], 1)
    pts = np.concatenate([np.c_[ring, np.zeros(_BOX_SAMPLES)], np.c_[ring, np.full(
        _BOX_SAMPLES, top)]])
    return _pixel_window(cam, pts)


def _part_window(cam: Camera, centre: np.ndarray, axes: np.ndarray, semi: np.ndarray,
                 ) -> tuple[int, int, int, int] | None:
    """Pixel window of one ellipsoid's oriented bounding box; None if unseen; the whole
    image when the box reaches behind the camera."""
    signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
    pts = centre + (signs * semi) @ axes.T
    return _pixel_window(cam, pts)


def _cast_person(cam: Camera, origin: np.ndarray, planes: np.ndarray,
                 win: tuple[int, int, int, int], parts: BodyParts,
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fast path of :func:`intersect_ellipsoids` over an image window.

    planes: (3, H, W) float32 ray directions (x, y, z planes). Each ellipsoid is only
    tested inside the window of its own projected bounding box. Returns t (h, w) float32
    (``inf`` = miss), part (h, w) int8 (-1 = miss) and normals (h, w, 3) float32 of the
    window ``win = (v0, v1, u0, u1)``.
    """
    v0, v1, u0, u1 = win
    shape = (v1 - v0, u1 - u0)
    best = np.full(shape, np.inf, np.float32)
    part = np.full(shape, -1, np.int8)
    normal = np.zeros(shape + (3,), np.float32)
    for k in range(parts.centres.shape[0]):
        kw = _part_window(cam, parts.centres[k], parts.axes[k], parts.semi[k])
        if kw is None:
            continue
        a0, a1 = max(kw[0], v0), min(kw[1], v1)
        b0, b1 = max(kw[2], u0), min(kw[3], u1)
        if a0 >= a1 or b0 >= b1:
            continue
        Q = parts.axes[k]
        M = (Q / parts.semi[k][None]).T  # diag(1/semi) Q^T
        oc = (origin - parts.centres[k]) @ M.T
        Mf = M.astype(np.float32)
        dx, dy, dz = planes[0, a0:a1, b0:b1], planes[1, a0:a1, b0:b1], planes[2, a0:a1, b0:b1]
        lx = Mf[0, 0] * dx + Mf[0, 1] * dy + Mf[0, 2] * dz
        ly = Mf[1, 0] * dx + Mf[1, 1] * dy + Mf[1, 2] * dz
        lz = Mf[2, 0] * dx + Mf[2, 1] * dy + Mf[2, 2] * dz
        a = lx * lx + ly * ly + lz * lz
        b = np.float32(oc[0]) * lx + np.float32(oc[1]) * ly + np.float32(oc[2]) * lz
        c = np.float32(oc @ oc - 1.0)
        disc = b * b - a * c
        hit = disc >= 0
        if not np.any(hit):
            continue
        rr, cc = np.nonzero(hit)
        aa, bb = a[rr, cc], b[rr, cc]
        t = (-bb - np.sqrt(disc[rr, cc])) / aa
        sub_best = best[a0 - v0:a1 - v0, b0 - u0:b1 - u0]
        better = (t > _NEAR) & (t < sub_best[rr, cc])
        if not np.any(better):
            continue
        rr, cc, t = rr[better], cc[better], t[better]
        sub_best[rr, cc] = t
        part[a0 - v0 + rr, b0 - u0 + cc] = k
        loc = np.stack([lx[rr, cc], ly[rr, cc], lz[rr, cc]], 1) * t[:, None] + oc.astype(
            np.float32)
        g = loc @ (Q / parts.semi[k][None]).T.astype(np.float32)
        normal[a0 - v0 + rr, b0 - u0 + cc] = g / np.linalg.norm(g, axis=1, keepdims=True)
    return best, part, normal


def render_people(cam: Camera, rays: tuple[np.ndarray, np.ndarray], background: Background,
                  people: Sequence[tuple[int, BodyParts, np.ndarray, float, float]],
                  lighting: Lighting, planes: np.ndarray | None = None) -> PeopleLayer:
    """Composite people over a background with an exact per-pixel z-test.

    people: tuples ``(person_id, parts, xy (2,), bounding radius m, top m)``.
    planes: optional (3, H, W) float32 copy of ``rays[1]`` split by component (faster).
    """
    o, dirs = rays
    if planes is None:
        planes = np.ascontiguousarray(np.moveaxis(dirs, 2, 0))
    rgb = background.rgb.copy()
    depth = background.depth.copy()
    labels = np.zeros((cam.height, cam.width), np.int32)
    windows: dict[int, tuple[int, int, int, int]] = {}
    for pid, parts, xy, radius, top in people:
        win = _window(cam, xy, radius, top)
        if win is None:
            continue
        v0, v1, u0, u1 = win
        windows[pid] = win
        t, part, normal = _cast_person(cam, o, planes, win, parts)
        rr, cc = np.nonzero(t < depth[v0:v1, u0:u1])
        if rr.size == 0:
            continue
        k = part[rr, cc]
        nrm = normal[rr, cc]
        alb = parts.albedo[k].astype(np.float32)
        hair = (k == 0) & (nrm[:, 2] > 0.25)
        alb[hair] = parts.hair
        rows, cols = v0 + rr, u0 + cc
        rgb[rows, cols] = alb * lighting.shade(nrm)[:, None]
        depth[rows, cols] = t[rr, cc]
        labels[rows, cols] = pid + 1
    return PeopleLayer(rgb, depth, labels, windows)


def _shadow_mask(x: np.ndarray, y: np.ndarray, parts: BodyParts, sun: np.ndarray,
                 ) -> np.ndarray:
    """(N,) bool: ground points (x, y, 0) from which the ray towards ``sun`` meets an
    ellipsoid of ``parts``.

    For ``q = M (P - c)`` and ``m = M sun`` (``M = diag(1/semi) Q^T``) the ray ``P + s sun``
    touches the ellipsoid iff ``min_s |q + s m|^2 = |q|^2 - (q . m)^2 / |m|^2 <= 1``: the
    sun's parallel projection of each ellipsoid onto the ground is an exact ellipse.
    """
    out = np.zeros(x.shape, bool)
    for k in range(parts.centres.shape[0]):
        M = (parts.axes[k] / parts.semi[k][None]).T
        m = M @ sun
        c0 = -(M @ parts.centres[k])
        Mf = M.astype(np.float32)
        q0 = Mf[0, 0] * x + Mf[0, 1] * y + np.float32(c0[0])
        q1 = Mf[1, 0] * x + Mf[1, 1] * y + np.float32(c0[1])
        q2 = Mf[2, 0] * x + Mf[2, 1] * y + np.float32(c0[2])
        qm = q0 * np.float32(m[0]) + q1 * np.float32(m[1]) + q2 * np.float32(m[2])
        out |= (q0 * q0 + q1 * q1 + q2 * q2 - qm * qm / np.float32(m @ m)) <= 1.0
    return out


def cast_shadows(cam: Camera, rays: tuple[np.ndarray, np.ndarray], background: Background,
                 layer: PeopleLayer,
                 people: Sequence[tuple[int, BodyParts, np.ndarray, float, float]],
                 lighting: Lighting, strength: float) -> None:
    """Darken (in place, same chromaticity) ground pixels of ``layer`` from which the sun
    is blocked by a person. Only visible ground (label 0) is shaded."""
    o, dirs = rays
    s = lighting.sun
    shadowed = np.zeros((cam.height, cam.width), bool)
    ground = (background.kind == KIND_GROUND) & (layer.labels == 0)
    for _pid, parts, xy, radius, top in people:
        # The shadow footprint: the bounding cylinder pushed along -sun onto z = 0, inside
        # a circle around the middle of its base and its shifted top.
        shift = -s[:2] / s[2] * top
        centre = np.asarray(xy) + shift / 2
        reach = radius + float(np.linalg.norm(shift)) / 2
        win = _window(cam, centre, reach, 0.0)
        if win is None:
            continue
        v0, v1, u0, u1 = win
        rr, cc = np.nonzero(ground[v0:v1, u0:u1])
        if rr.size == 0:
            continue
        d = dirs[v0 + rr, u0 + cc]
        t = background.depth[v0 + rr, u0 + cc]
        x = np.float32(o[0]) + d[:, 0] * t
        y = np.float32(o[1]) + d[:, 1] * t
        near = (x - np.float32(centre[0])) ** 2 + (y - np.float32(centre[1])) ** 2 \
            <= np.float32(reach * reach)
        if not np.any(near):
            continue
        rr, cc, x, y = rr[near], cc[near], x[near], y[near]
        blocked = _shadow_mask(x, y, parts, s)
        shadowed[v0 + rr[blocked], u0 + cc[blocked]] = True
    layer.rgb[shadowed] *= np.float32(strength)


def finish_image(rgb: np.ndarray, gain: float | np.ndarray, noise_sigma: float,
                 rng: np.random.Generator | None) -> np.ndarray:
    """Linear float RGB (H, W, 3) in [0, 1] -> uint8 RGB after exposure gain (a number, or
    (3,) per channel) and Gaussian sensor noise of ``noise_sigma`` grey levels (needs
    ``rng`` when > 0)."""
    if np.ndim(gain) == 0:
        x = rgb * np.float32(255.0 * float(gain))
    else:
        x = rgb * (255.0 * np.asarray(gain, np.float64)).astype(np.float32)
    if noise_sigma > 0:
        if rng is None:
            raise ValueError("finish_image: noise needs a random generator")
        x += rng.standard_normal(x.shape, dtype=np.float32) * np.float32(noise_sigma)
    return np.clip(x + np.float32(0.5), 0, 255).astype(np.uint8)
