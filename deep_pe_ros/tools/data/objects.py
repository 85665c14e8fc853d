"""Object-scale data: smooth procedural statuettes and a laser-triangulation range scanner around them.

Real object range scans (Stanford-style: a laser-triangulation scanner, 15 scans around a 20 cm statuette)
look nothing like rooms and streets: smooth curved surfaces at millimetre scale, sub-millimetre noise, and
the triangulation's own missing-return pattern, since a point comes back only when both the camera ray and
the laser ray reach it. This module builds the shapes (deformed blobs, superquadrics, statue-like
compositions of overlapping parts on a stand) as fine triangle meshes for Open3D's ``RaycastingScene`` and
simulates such a scanner; ``pairs.object_scene_pairs`` turns its scans into registration pairs.

Frames: objects stand on z = 0 with +z up (metres); a scan is in its camera's optical frame (x right,
y down, z forward, like ``sensors.PinholeCamera``), the laser emitter at +baseline along the camera's x.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import lru_cache
from typing import Optional

import numpy as np

from .primitives import MeshBuilder
from .sensors import cast

SHAPES = ("blob", "superquadric", "statue")


# --- meshes --------------------------------------------------------------------------------------
@lru_cache(maxsize=None)
def icosphere(level: int) -> tuple:
    """Unit icosphere subdivided ``level`` times: (V float64 (n,3), F int64 (m,3)), outward winding."""
    p = (1.0 + 5 ** 0.5) / 2
    V = np.array([[-1, p, 0], [1, p, 0], [-1, -p, 0], [1, -p, 0], [0, -1, p], [0, 1, p], [0, -1, -p],
                  [0, 1, -p], [p, 0, -1], [p, 0, 1], [-p, 0, -1], [-p, 0, 1]], dtype=np.float64)
    F = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
                  [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9],
                  [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], dtype=np.int64)
    V /= np.linalg.norm(V, axis=1, keepdims=True)
    for _ in range(level):
        edges = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
        uniq, inv = np.unique(np.sort(edges, axis=1), axis=0, return_inverse=True)
        mid = V[uniq[:, 0]] + V[uniq[:, 1]]
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        m = inv.reshape(3, -1).T + len(V)  # midpoints of edges (0-1, 1-2, 2-0) per face
        V = np.concatenate([V, mid])
        a, b, c = F[:, 0], F[:, 1], F[:, 2]
        F = np.concatenate([np.stack([a, m[:, 0], m[:, 2]], 1), np.stack([b, m[:, 1], m[:, 0]], 1),
                            np.stack([c, m[:, 2], m[:, 1]], 1), m])
    V.setflags(write=False)
    F.setflags(write=False)
    return V, F


def random_rotation_matrix(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _fourier(rng: np.random.Generator, d: np.ndarray, n_terms: int, freq: tuple, amp: float) -> np.ndarray:
    """A smooth random function on the unit sphere: sum of plane waves sin(w . d + phase), rms ~ amp."""
    w = rng.normal(size=(n_terms, 3))
    w *= (rng.uniform(*freq, n_terms) / np.linalg.norm(w, axis=1))[:, None]
    ph = rng.uniform(0.0, 2 * np.pi, n_terms)
    a = rng.uniform(0.4, 1.0, n_terms)
    a *= amp * np.sqrt(2.0 / (a * a).sum())
    return (a * np.sin(d @ w.T + ph)).sum(1)


def blob_part(rng: np.random.Generator, radii, level: int = 5, amp: float = 0.12, terms: int = 6) -> tuple:
    """A sphere with low-frequency radial noise, stretched to ``radii``: (V, F) about the origin."""
    d, F = icosphere(level)
    r = np.exp(_fourier(rng, d, terms, (0.8, 3.2), amp))
    return d * r[:, None] * np.asarray(radii, np.float64), F


def superquadric_part(rng: np.random.Generator, radii, level: int = 5, eps: Optional[tuple] = None,
                      amp: float = 0.03) -> tuple:
    """A superellipsoid (exponents e1, e2 in [0.5, 1.3]: rounded box to pinched ellipsoid), gently warped."""
    d, F = icosphere(level)
    e1, e2 = eps if eps is not None else rng.uniform(0.5, 1.3, 2)
    x, y, z = np.abs(d).T
    f = (x ** (2 / e2) + y ** (2 / e2)) ** (e2 / e1) + z ** (2 / e1)
    r = f ** (-e1 / 2)
    if amp > 0:
        r = r * np.exp(_fourier(rng, d, 4, (0.8, 2.5), amp))
    return d * r[:, None] * np.asarray(radii, np.float64), F


def _place(mb: MeshBuilder, part: tuple, R: np.ndarray, t) -> None:
    V, F = part
    mb.add(V @ R.T + np.asarray(t, np.float64), F)


def _tilt(rng: np.random.Generator, max_rad: float) -> np.ndarray:
    """Rotation by up to ``max_rad`` about a random horizontal axis, then a random yaw."""
    ax = rng.normal(size=3)
    ax[2] = 0.0
    ax /= max(np.linalg.norm(ax), 1e-9)
    a = rng.uniform(0.0, max_rad)
    K = np.array([[0, -ax[2], ax[1]], [ax[2], 0, -ax[0]], [-ax[1], ax[0], 0]])
    Rt = np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K
    yaw = rng.uniform(0, 2 * np.pi)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ Rt


def _along(u: np.ndarray) -> np.ndarray:
    """A rotation taking +z to the unit vector ``u``."""
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, u)
    s, c = np.linalg.norm(v), float(z @ u)
    if s < 1e-9:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]]) / s
    a = np.arctan2(s, c)
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


@dataclass
class ObjectMesh:
    """One generated object: triangle soup standing on z = 0, its size and what it is made of."""

    vertices: np.ndarray
    triangles: np.ndarray
    shape: str
    size: float          # largest bounding-box extent (m)
    parts: int
    plate: bool
    center: np.ndarray   # bounding-box centre
    radius: float        # bounding-sphere radius about ``center``


def _statue(rng: np.random.Generator, mb: MeshBuilder) -> int:
    """Body, head, 2-5 limbs, maybe a tail, on a stand: overlapping smooth parts (unit-ish scale)."""
    body = np.array([rng.uniform(0.25, 0.45), rng.uniform(0.2, 0.35), rng.uniform(0.35, 0.6)])
    if rng.random() < 0.5:  # lying animal rather than standing figure
        body = body[[2, 1, 0]]
    stand_h = 0.0
    if rng.random() < 0.7:  # a stand (rounded slab or drum) under the body
        stand_h = rng.uniform(0.06, 0.25)
        stand_r = body[:2].max() * rng.uniform(0.9, 1.4, 2)
        eps = (rng.uniform(0.2, 0.6), rng.uniform(0.5, 1.2))
        _place(mb, superquadric_part(rng, [stand_r[0], stand_r[1], stand_h / 2], eps=eps), _tilt(rng, 0.0),
               [0.0, 0.0, stand_h / 2])
    Rb = _tilt(rng, 0.35)
    cb = np.array([0.0, 0.0, stand_h + 0.8 * body[2]])
    _place(mb, blob_part(rng, body, level=6, amp=rng.uniform(0.05, 0.15)), Rb, cb)
    n = 2
    top = cb + Rb @ [body[0] * rng.uniform(0.3, 0.7), 0.0, body[2] * 0.85]
    hr = rng.uniform(0.12, 0.25) * np.array([rng.uniform(1.0, 1.6), 1.0, rng.uniform(0.9, 1.3)])
    _place(mb, blob_part(rng, hr, amp=rng.uniform(0.05, 0.15)), _tilt(rng, 0.5), top + [0, 0, 0.6 * hr[2]])
    n += 1
    if rng.random() < 0.6:  # neck
        _place(mb, superquadric_part(rng, [0.6 * hr[1], 0.6 * hr[1], 0.5 * np.linalg.norm(top - cb)]),
               _along((top - cb) / np.linalg.norm(top - cb)), 0.5 * (top + cb))
        n += 1
    for _ in range(int(rng.integers(2, 6))):  # limbs, from the body surface outwards and down
        u = rng.normal(size=3)
        u[2] = -abs(u[2]) - 0.3 if rng.random() < 0.7 else abs(u[2])
        u /= np.linalg.norm(u)
        anchor = cb + Rb @ (body * (Rb.T @ u)) * 0.8
        L, w = rng.uniform(0.15, 0.4), rng.uniform(0.05, 0.12)
        part = blob_part(rng, [w, w * rng.uniform(0.7, 1.0), L], amp=0.06) if rng.random() < 0.6 else \
            superquadric_part(rng, [w, w, L], amp=0.04)
        _place(mb, part, _along(u), anchor + 0.7 * L * u)
        n += 1
    if rng.random() < 0.5:  # tail / wing / second mass
        u = Rb @ [-1.0, rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.8)]
        u /= np.linalg.norm(u)
        L = rng.uniform(0.25, 0.5)
        _place(mb, blob_part(rng, [0.07, rng.uniform(0.07, 0.2), L], amp=0.1), _along(u),
               cb + 0.7 * body.max() * u + 0.6 * L * u)
        n += 1
    return n


def vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals of a triangle mesh."""
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    n = np.zeros_like(V)
    for k in range(3):
        np.add.at(n, F[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def surface_detail(rng: np.random.Generator, V: np.ndarray, F: np.ndarray, rms: float,
                   wavelength: tuple = (0.005, 0.04), terms: int = 32) -> np.ndarray:
    """Displace vertices along their normals by a sum of plane waves of ``wavelength`` metres, part of
    them ridged (|sin|): the millimetre relief (scales, folds, carving) that real statues have and that
    FPFH at a few voxels needs; a smooth blob alone gives descriptors that match everywhere.
    """
    if rms <= 0:
        return V
    w = rng.normal(size=(terms, 3))
    w *= (2 * np.pi / rng.uniform(*wavelength, terms) / np.linalg.norm(w, axis=1))[:, None]
    ph = rng.uniform(0.0, 2 * np.pi, terms)
    a = rng.uniform(0.3, 1.0, terms)
    ridged = rng.random(terms) < 0.4
    x = V @ w.T + ph
    waves = np.where(ridged, 2.0 * (np.abs(np.sin(x)) - 2.0 / np.pi), np.sin(x))
    h = waves @ a
    h *= rms / max(float(h.std()), 1e-12)
    return V + vertex_normals(V, F) * h[:, None]


def surface_bumps(rng: np.random.Generator, V: np.ndarray, F: np.ndarray, radius: tuple = (0.0015, 0.008),
                  height: tuple = (0.15, 0.5), spacing: float = 0.005) -> np.ndarray:
    """Displace vertices along their normals by random Gaussian bumps and dents (radius log-uniform in
    ``radius`` m, height ± ``height`` × radius, one per π·``spacing``² of surface).

    Unlike plane waves, which repeat and so give descriptors that match at many places, scattered bumps
    of mixed size make each centimetre of surface different, as the scales, claws and carving of a real
    statuette do: on 15 generated turntable pairs with > 30 % overlap this raised the median FPFH
    inlier ratio from 2.4 to 4.3 % and the share with a correct SC2-PCR candidate from 67 to 80 %
    (the real dragon scans: 100 %; ``docs/findings.md``).
    """
    from scipy.spatial import cKDTree

    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    area = 0.5 * float(np.linalg.norm(fn, axis=1).sum())
    K = int(min(20000, area / (np.pi * spacing ** 2)))
    if K <= 0:
        return V
    r = np.exp(rng.uniform(np.log(radius[0]), np.log(radius[1]), K))
    c = V[rng.integers(0, len(V), K)]
    a = rng.choice([-1.0, 1.0], K) * rng.uniform(*height, K) * r
    near = cKDTree(V).query_ball_point(c, 3.0 * r)
    rows = np.repeat(np.arange(K), [len(n) for n in near])
    cols = np.concatenate([np.asarray(n, np.int64) for n in near]) if len(rows) else np.zeros(0, np.int64)
    d2 = ((V[cols] - c[rows]) ** 2).sum(1)
    h = np.bincount(cols, weights=a[rows] * np.exp(-d2 / (2.0 * r[rows] ** 2)), minlength=len(V))
    return V + vertex_normals(V, F) * h[:, None]


RELIEFS = ("bumps", "fine", "waves")
# "fine": bumps of 1-4 mm radius, 0.3-0.8 radii high, one per π·(3 mm)², so that a 1 cm FPFH
# neighbourhood holds several. Measured against "bumps" on the same 6 objects (directed overlap,
# docs/findings.md): median inlier ratio above 30 % 9.2 vs 7.2 % (real object scans: 9.7 %), but a
# correct candidate in fewer of those pairs (83 vs 94 %) and at 10–30 % about the same (0.32 vs 0.36 %;
# 28 vs 20 %). A network fine-tuned on it did not beat the shipped one on the real dev set
# (benchmarks/real_dev/README.md), so "bumps" stays the default.
FINE_BUMPS = {"radius": (0.001, 0.004), "height": (0.3, 0.8), "spacing": 0.003}


def make_object(rng: np.random.Generator, size_range: tuple = (0.08, 0.30), plate_p: float = 0.3,
                detail: tuple = (0.0003, 0.002), relief: str = "bumps") -> ObjectMesh:
    """A random object (blob, superquadric or statue) scaled to ``size_range`` metres, on z = 0, with a
    millimetre surface relief: ``bumps`` (``surface_bumps``' own sizes; the default since 2026-12-16),
    ``fine`` (``surface_bumps`` at ``FINE_BUMPS``) or ``waves`` (``surface_detail`` with an rms drawn from
    ``detail``, the generator before the bumps). ``detail`` (0, 0) = perfectly smooth.
    """
    if relief not in RELIEFS:
        raise ValueError(f"relief: one of {RELIEFS}, not {relief!r}")
    shape = SHAPES[int(rng.choice(3, p=[0.3, 0.2, 0.5]))]
    mb = MeshBuilder()
    if shape == "blob":
        radii = rng.uniform(0.6, 1.0, 3)
        _place(mb, blob_part(rng, radii, level=6, amp=rng.uniform(0.08, 0.22), terms=int(rng.integers(4, 9))),
               random_rotation_matrix(rng), [0, 0, 0])
        parts = 1
    elif shape == "superquadric":
        _place(mb, superquadric_part(rng, rng.uniform(0.5, 1.0, 3), level=6, amp=rng.uniform(0.0, 0.08)),
               random_rotation_matrix(rng), [0, 0, 0])
        parts = 1
    else:
        parts = _statue(rng, mb)
    V, F = mb.arrays()
    V = V.astype(np.float64)
    size = float(rng.uniform(*size_range))
    V *= size / float((V.max(0) - V.min(0)).max())
    V[:, :2] -= 0.5 * (V[:, :2].max(0) + V[:, :2].min(0))
    V[:, 2] -= V[:, 2].min()
    rms = float(rng.uniform(*detail)) if detail[1] > 0 else 0.0     # drawn either way: same stream after it
    if relief == "waves":
        V = surface_detail(rng, V, F, rms)
    elif rms > 0:
        V = surface_bumps(rng, V, F, **(FINE_BUMPS if relief == "fine" else {}))
    V[:, 2] -= V[:, 2].min()
    plate = bool(rng.random() < plate_p)
    mb = MeshBuilder()
    mb.add(V, F)
    if plate:  # flat turntable / base plate under the object
        r = 0.5 * float(np.hypot(*(V[:, :2].max(0) - V[:, :2].min(0)))) * rng.uniform(1.05, 1.4)
        h = rng.uniform(0.004, 0.012)
        mb.frustum([0.0, 0.0, -h], r, r, h, seg=192)
        parts += 1
    V, F = mb.arrays()
    lo, hi = V.min(0).astype(np.float64), V.max(0).astype(np.float64)
    c = 0.5 * (lo + hi)
    rad = float(np.linalg.norm(V - c, axis=1).max())
    return ObjectMesh(V, F, shape, size, parts, plate, c, rad)


# --- scanner -------------------------------------------------------------------------------------
def look_at(eye, target, roll: float = 0.0, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Optical-frame camera-to-world pose at ``eye`` looking at ``target`` (image y down = world -up)."""
    eye, target = np.asarray(eye, np.float64), np.asarray(target, np.float64)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, np.float64))
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll), np.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], 1)
    T[:3, 3] = eye
    return T


@dataclass(frozen=True)
class TriangulationScanner:
    """Laser-triangulation range scanner: a camera and a laser emitter ``baseline`` apart along camera x.

    A point is returned only where the camera ray and the laser ray both reach it unoccluded and neither
    meets the surface beyond the grazing cutoff. Ranges are per-scan draws (``draw``): stand-off, grazing
    cutoff, noise, point spacing, hole patches and dropout; the baseline is one per device (scene).
    """

    baseline: tuple = (0.05, 0.15)         # m, camera-laser distance
    standoff: tuple = (0.3, 1.0)           # m, camera to object centre
    graze_deg: tuple = (70.0, 85.0)        # incidence beyond which nothing returns (camera and laser)
    noise: tuple = (0.00005, 0.0004)       # m, Gaussian range noise sigma
    spacing: tuple = (0.0004, 0.0016)      # m, point spacing on the object (0.2-0.8 voxels of 2 mm)
    holes: tuple = (0, 4)                  # random hole patches per scan (inclusive)
    hole_radius: tuple = (0.003, 0.015)    # m
    dropout: tuple = (0.0, 0.08)           # random missing-return fraction
    occlusion_tol: float = 0.0005          # m, laser hit this much short of the point counts as blocked
    fov_margin: float = 1.15               # ray grid covers the object's bounding sphere times this

    def draw(self, rng: np.random.Generator) -> dict:
        """Per-scan settings (recorded in the pair meta)."""
        return {"graze_deg": float(rng.uniform(*self.graze_deg)), "noise": float(rng.uniform(*self.noise)),
                "spacing": float(rng.uniform(*self.spacing)),
                "holes": int(rng.integers(self.holes[0], self.holes[1] + 1)),
                "dropout": float(rng.uniform(*self.dropout))}

    def render(self, scene, cam_to_world: np.ndarray, rng: np.random.Generator, baseline: float,
               half_tan: float, spacing: float, distance: float, graze_deg: float = 80.0, noise: float = 0.0002,
               holes: int = 0, dropout: float = 0.0) -> np.ndarray:
        """Noisy points (n, 3) float64 in the camera's optical frame.

        The ray grid spans ±``half_tan`` (tangent of the half field of view) in x and y with a pitch that
        puts the rays ``spacing`` apart at ``distance``.
        """
        pitch = spacing / distance
        n = max(2, int(np.ceil(2 * half_tan / pitch)) + 1)
        g = (np.arange(n) - 0.5 * (n - 1)) * pitch
        u, v = np.meshgrid(g, g)
        d_cam = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], 1)
        R, c = cam_to_world[:3, :3], cam_to_world[:3, 3]
        z, cos_c = cast(scene, c, d_cam @ R.T)
        cmin = np.cos(np.deg2rad(graze_deg))
        ok = np.isfinite(z) & (cos_c >= cmin)
        z, d_cam = z[ok], d_cam[ok]
        p_cam = d_cam * z[:, None]
        laser = np.array([baseline, 0.0, 0.0])
        to_p = p_cam - laser
        dist = np.linalg.norm(to_p, axis=1)
        if len(dist):
            t_l, cos_l = cast(scene, R @ laser + c, (to_p / dist[:, None]) @ R.T)
            lit = (t_l >= dist - self.occlusion_tol) & (cos_l >= cmin)
        else:
            lit = np.zeros(0, bool)
        z, d_cam = z[lit], d_cam[lit]
        if dropout > 0:
            keep = rng.random(len(z)) >= dropout
            z, d_cam = z[keep], d_cam[keep]
        z = z + rng.normal(0.0, noise, len(z)) / np.linalg.norm(d_cam, axis=1)  # sigma along the ray
        p = d_cam * z[:, None]
        if holes > 0 and len(p) > holes:
            centres = p[rng.choice(len(p), holes, replace=False)]
            radii = rng.uniform(*self.hole_radius, holes)
            d2 = ((p[:, None, :] - centres[None]) ** 2).sum(-1)
            p = p[(d2 > radii[None] ** 2).all(1)]
        return p

    def params(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


def turntable_poses(obj: ObjectMesh, rng: np.random.Generator, scanner: TriangulationScanner,
                    az_step_deg: tuple, elevation_deg: tuple, rings: tuple, max_scans: int) -> list:
    """Scanner poses on 1-2 elevation rings around the object: list of (cam_to_world, distance, az, el)."""
    step = rng.uniform(*az_step_deg)
    n_az = int(np.ceil(360.0 / step - 1e-6))
    n_rings = int(rng.integers(rings[0], rings[1] + 1))
    els = np.sort(rng.uniform(*elevation_deg, n_rings))
    stations = []
    for el in els:
        az0 = rng.uniform(0.0, 360.0)
        stations += [(el + rng.normal(0.0, 2.0), (az0 + k * step + rng.normal(0.0, 1.5)) % 360.0)
                     for k in range(n_az)]
    if len(stations) > max_scans:
        keep = np.sort(rng.choice(len(stations), max_scans, replace=False))
        stations = [stations[k] for k in keep]
    out = []
    for el, az in stations:
        dist = max(rng.uniform(*scanner.standoff), 2.5 * obj.radius)
        e, a = np.deg2rad(el), np.deg2rad(az)
        eye = obj.center + dist * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
        aim = obj.center + rng.normal(0.0, 0.05 * obj.radius, 3)
        out.append((look_at(eye, aim, roll=np.deg2rad(rng.normal(0.0, 3.0))), float(dist), float(az), float(el)))
    return out
