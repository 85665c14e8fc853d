"""Fragments, scans and pairs: what the sensors see, how much two views share, which pairs to keep.

Overlap convention (documented in docs/data.md): both clouds are voxel-downsampled at the registration
voxel; the directed overlap a→b is the fraction of a's voxel centres within 1.5 voxel of one of b's after
mapping both into one frame with the ground truth; a pair's overlap is the larger of its two directed
overlaps. The maximum keeps a small fragment that lies wholly inside a big one out of the low-overlap bin
(its src→tgt share may be small, but all of it is shared), so "lo" means little is shared either way.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Optional

import numpy as np

from ...geometry import rotation_about
from .objects import TriangulationScanner, make_object, turntable_poses
from .scenes import make_room, make_street
from .sensors import PinholeCamera, SpinningLidar, cast, raycasting_scene
from .trajectory import RoomTrajectory, drive_poses, ground_poses

if TYPE_CHECKING:
    from scipy.spatial import cKDTree


def _kdtree(points: np.ndarray) -> cKDTree:
    """A KD-tree (scipy, imported on first use, so that importing the data package stays cheap)."""
    from scipy.spatial import cKDTree

    return cKDTree(points)

# "none": hard negatives, two views that share (almost) nothing
# "revisit" (outdoor only): not an overlap bin but LiDAR revisits, two passes of a street 5-30 m apart with any
# relative heading (RevisitParams); the overlap range only drops pairs that share almost nothing
BINS = {"hi": (0.30, 1.0), "lo": (0.10, 0.30), "any": (0.10, 1.0), "none": (0.0, 0.02), "revisit": (0.10, 1.0)}
VOXEL = {"indoor": 0.05, "outdoor": 0.30, "object": 0.002}
# scan distance for outdoor "none" pairs; added to OutdoorParams.distance only when that bin is asked for,
# so the manifests of the other bins keep their bytes
OUTDOOR_NONE_DISTANCE = (60.0, 150.0)


def voxel_down(points: np.ndarray, voxel: float) -> np.ndarray:
    """Centroid per occupied voxel, ordered by voxel key: deterministic, unlike hash-map order."""
    if len(points) == 0:
        return np.zeros((0, 3), dtype=points.dtype)
    key = np.floor(points / voxel).astype(np.int64)
    key -= key.min(0)
    span = key.max(0) + 1
    flat = (key[:, 0] * span[1] + key[:, 1]) * span[2] + key[:, 2]
    _, inv, cnt = np.unique(flat, return_inverse=True, return_counts=True)
    out = np.zeros((len(cnt), 3), dtype=np.float64)
    for k in range(3):
        out[:, k] = np.bincount(inv, weights=points[:, k], minlength=len(cnt))
    return (out / cnt[:, None]).astype(points.dtype)


def transform(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ T[:3, :3].T + T[:3, 3]


def overlap_ratio(src: np.ndarray, tgt: np.ndarray, T: np.ndarray, voxel: float,
                  symmetric: bool = True) -> float:
    """Pair overlap under T: max of both directed overlaps (``symmetric``) or the src→tgt one alone."""
    s = transform(np.asarray(T, np.float64), voxel_down(np.asarray(src, np.float64), voxel))
    t = voxel_down(np.asarray(tgt, np.float64), voxel)
    if len(s) == 0 or len(t) == 0:
        return 0.0
    st = _overlap_world(s, _kdtree(t), voxel)
    return max(st, _overlap_world(t, _kdtree(s), voxel)) if symmetric else st


def _overlap_world(a_world: np.ndarray, tree_b: cKDTree, voxel: float) -> float:
    d, _ = tree_b.query(a_world, k=1, distance_upper_bound=1.5 * voxel)
    return float(np.isfinite(d).mean()) if len(a_world) else 0.0


def _cap(points: np.ndarray, n_max: int, rng: np.random.Generator) -> np.ndarray:
    if len(points) <= n_max:
        return points
    idx = np.sort(rng.choice(len(points), size=n_max, replace=False))
    return points[idx]


def _spread_order(values: np.ndarray, lo: float, hi: float, rng: np.random.Generator, bins: int = 7) -> np.ndarray:
    """A random order of candidates that favours rare overlap values, so a bin's overlaps spread evenly.

    Neighbouring fragments overlap by 70-95 %, so plain random picks would crowd the top of every bin;
    weighting each candidate by 1 / (its histogram count) and drawing keys u^(1/w) (weighted sampling
    without replacement) flattens the distribution over [lo, hi].
    """
    if len(values) == 0:
        return np.zeros(0, np.int64)
    k = np.clip(((values - lo) / max(hi - lo, 1e-9) * bins).astype(int), 0, bins - 1)
    w = 1.0 / np.bincount(k, minlength=bins)[k]
    keys = rng.random(len(values)) ** (1.0 / w)
    return np.argsort(-keys, kind="stable")


def relative(T_a_world: np.ndarray, T_b_world: np.ndarray) -> np.ndarray:
    """T mapping points of frame a into frame b, given both sensor-to-world poses."""
    Tb_inv = np.eye(4)
    Tb_inv[:3, :3] = T_b_world[:3, :3].T
    Tb_inv[:3, 3] = -T_b_world[:3, :3].T @ T_b_world[:3, 3]
    return Tb_inv @ T_a_world


@dataclass
class IndoorParams:
    """Knobs of the indoor generator (recorded in the manifest)."""

    camera: PinholeCamera = field(default_factory=PinholeCamera)
    fragments: int = 12              # fragments rendered per room, spread over the trajectory
    views: tuple = (5, 10)           # views fused per fragment (inclusive range, drawn per room)
    view_step: float = 0.012         # trajectory parameter between fused views (fraction of a loop)
    turns: float = 1.5               # loops walked per room
    fragment_voxel: float = 0.02     # pre-downsampling of the fused fragment
    max_points: int = 40000
    pose_jitter_deg: float = 0.3     # per-view pose error of the fusion (rotation, deg)
    pose_jitter_m: float = 0.008     # ... (translation, m)
    clutter: float = 1.0
    pairs_per_scene: int = 4

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "camera"}
        d["views"] = list(self.views)
        d["camera"] = self.camera.params()
        return d


def revisit_direction(heading_deg: float) -> str:
    """``same`` (relative yaw within 45° of 0), ``opposite`` (within 45° of 180°) or ``crossing``."""
    a = abs((float(heading_deg) + 180.0) % 360.0 - 180.0)
    return "same" if a < 45.0 else "opposite" if a > 135.0 else "crossing"


@dataclass(frozen=True)
class RevisitParams:
    """Knobs of LiDAR revisit pairs (``bin="revisit"``): one street scanned from two passes ``distance``
    apart, the second heading anywhere relative to the first (recorded in the manifest).
    """

    distance: tuple = (5.0, 30.0)       # sensor-to-sensor distance (m), uniform
    heading_deg: tuple = (0.0, 360.0)   # yaw of the second pass relative to the first (deg), uniform
    height: tuple = (1.55, 2.05)        # LiDAR mount height above the ground (m), one per pair (KITTI's: 1.73)
    lane: float = 0.3                   # lane centre, road half-widths right of the centre line in the travel direction
    wander: float = 0.4                 # lateral offset within the lane (m), uniform in ±wander
    yaw_wobble_deg: float = 2.0         # sigma of the first pass's heading about the street direction
    clearance: float = 1.0              # a sensor with a surface nearer than this (m) is drawn again

    def __post_init__(self) -> None:
        for name, (a, b), rule in (("distance", self.distance, "0 < min < max"),
                                   ("height", self.height, "0 < min < max"),
                                   ("heading", self.heading_deg, "0 <= min < max <= 360")):
            if not ((a >= 0 if name == "heading" else a > 0) and a < b <= (360.0 if name == "heading" else np.inf)):
                raise ValueError(f"{name}: need {rule}, got {a:g} and {b:g}")

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in
                ((k, getattr(self, k)) for k in self.__dataclass_fields__)}


@dataclass
class OutdoorParams:
    """Knobs of the outdoor generator (recorded in the manifest)."""

    lidar: SpinningLidar = field(default_factory=SpinningLidar)
    street_length: float = 160.0
    min_distance: float = 10.0        # KITTI protocol: pairs at least 10 m apart
    distance: dict = field(default_factory=lambda: {"hi": (10.0, 13.0), "lo": (25.0, 60.0), "any": (10.0, 13.0)})
    station_step: float = 0.5         # scans are taken on a 0.5 m grid of stations
    max_points: int = 120000
    big_voxel: float = 0.10           # pre-downsampling when a scan has more than max_points
    clutter: float = 1.0
    pairs_per_scene: int = 4
    tries_per_pair: int = 6
    revisit: Optional[RevisitParams] = None   # set for bin "revisit" only (other manifests keep their bytes)

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__ if k not in ("lidar", "revisit")}
        d["distance"] = {k: list(v) for k, v in self.distance.items()}
        d["lidar"] = self.lidar.params()
        if self.revisit is not None:
            d["revisit"] = self.revisit.to_dict()
        return d


def _jitter(rng: np.random.Generator, deg: float, m: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rotation_about(rng.normal(size=3), np.deg2rad(deg) * rng.normal())
    T[:3, 3] = rng.normal(0.0, m, 3)
    return T


def indoor_scene_pairs(scene_seed: int, rng: np.random.Generator, lo: float, hi: float,
                       params: IndoorParams, n_max: int) -> list:
    """Up to ``n_max`` fragment pairs of one room with overlap in [lo, hi] (src → tgt)."""
    room = make_room(rng, params.clutter)
    scene = raycasting_scene(room.vertices, room.triangles)
    traj = RoomTrajectory(room, rng, turns=params.turns)
    n_views = int(rng.integers(params.views[0], params.views[1] + 1))
    cam = params.camera
    K = params.fragments
    span = params.view_step * (n_views - 1)
    starts = (np.arange(K) + rng.uniform(0.0, 0.6, K)) * (params.turns - span) / K
    frags, worlds, trees = [], [], []
    voxel = VOXEL["indoor"]
    for s in starts:
        ts = s + params.view_step * np.arange(n_views)
        poses = traj.poses(ts)
        first = poses[0]
        pts = []
        for i, P in enumerate(poses):
            cloud = cam.render(scene, P, rng)
            T_view = relative(P, first)  # view i → first camera
            if i > 0 and params.pose_jitter_deg > 0:
                T_view = _jitter(rng, params.pose_jitter_deg, params.pose_jitter_m) @ T_view
            pts.append(transform(T_view, cloud))
        pts = voxel_down(np.concatenate(pts), params.fragment_voxel)
        pts = _cap(pts, params.max_points, rng).astype(np.float32)
        frags.append((pts, first))
        w = transform(first, voxel_down(pts.astype(np.float64), voxel))  # voxelised in its own frame
        worlds.append(w)
        trees.append(_kdtree(w))
    ov = np.zeros((K, K))
    for i in range(K):
        for j in range(K):
            if i != j:
                ov[i, j] = _overlap_world(worlds[i], trees[j], voxel)
    pair_ov = np.maximum(ov, ov.T)
    cand = [(i, j) for i in range(K) for j in range(K) if i != j and lo <= pair_ov[i, j] <= hi
            and len(frags[i][0]) >= 500 and len(frags[j][0]) >= 500]
    order = _spread_order(np.array([pair_ov[c] for c in cand]), lo, hi, rng)
    chosen, used = [], {}
    for k in order:  # spread pairs over fragments: each fragment in at most two chosen pairs
        i, j = cand[k]
        if used.get(i, 0) >= 2 or used.get(j, 0) >= 2 or (j, i) in chosen:
            continue
        chosen.append((i, j))
        used[i] = used.get(i, 0) + 1
        used[j] = used.get(j, 0) + 1
        if len(chosen) >= n_max:
            break
    sensor = cam.sensor_dict(n_views)
    out = []
    for i, j in chosen:
        out.append({"src": frags[i][0], "tgt": frags[j][0], "T": relative(frags[i][1], frags[j][1]),
                    "overlap": float(pair_ov[i, j]), "kind": "indoor", "voxel": voxel, "sensor": sensor,
                    "meta": {"scene_seed": int(scene_seed), "room_shape": room.shape, "src_fragment": int(i),
                             "tgt_fragment": int(j), "fused_views": n_views,
                             "overlap_src_tgt": round(float(ov[i, j]), 6),
                             "overlap_tgt_src": round(float(ov[j, i]), 6)}})
    return out


def _lidar_scan(params: OutdoorParams, scene, pose: np.ndarray, srng: np.random.Generator, beams: np.ndarray):
    """One scan at ``pose``: (float32 points in the LiDAR frame, world voxel centres, their KD-tree)."""
    pts = params.lidar.render(scene, pose, srng, beams)
    if len(pts) > params.max_points:
        pts = voxel_down(pts, params.big_voxel)
        pts = _cap(pts, params.max_points, srng)
    pts = pts.astype(np.float32)
    w = transform(pose, voxel_down(pts.astype(np.float64), VOXEL["outdoor"]))  # voxelised in its own frame
    return pts, w, _kdtree(w)


def outdoor_scene_pairs(scene_seed: int, rng: np.random.Generator, lo: float, hi: float, bin_name: str,
                        params: OutdoorParams, n_max: int) -> list:
    """Up to ``n_max`` scan pairs of one drive, ≥ min_distance apart, overlap in [lo, hi]."""
    street = make_street(rng, params.street_length, params.clutter)
    scene = raycasting_scene(street.vertices, street.triangles)
    stations = np.arange(0.0, params.street_length + 1e-9, params.station_step)
    poses = drive_poses(street, stations, rng)
    lidar = params.lidar
    beams = lidar.directions(rng)  # one device per drive
    voxel = VOXEL["outdoor"]
    dmin, dmax = params.distance.get(bin_name, params.distance["any"])
    dmin = max(dmin, params.min_distance)
    cache: dict = {}

    def scan(k: int):
        if k not in cache:  # per-station stream: order-independent
            cache[k] = _lidar_scan(params, scene, poses[k], np.random.default_rng([scene_seed, 7, k]), beams)
        return cache[k]

    out, used = [], set()
    for _ in range(n_max * params.tries_per_pair):
        if len(out) >= n_max:
            break
        dist = rng.uniform(dmin, dmax)
        steps = int(round(dist / params.station_step))
        if steps >= len(stations):
            continue
        a = int(rng.integers(0, len(stations) - steps))
        b = a + steps
        if rng.random() < 0.5:
            a, b = b, a
        if (a, b) in used:
            continue
        T = relative(poses[a], poses[b])
        if np.linalg.norm(T[:3, 3]) < params.min_distance:
            continue
        sa, sb = scan(a), scan(b)
        ov_ab, ov_ba = _overlap_world(sa[1], sb[2], voxel), _overlap_world(sb[1], sa[2], voxel)
        ov = max(ov_ab, ov_ba)
        if not (lo <= ov <= hi):
            continue
        used.add((a, b))
        out.append({"src": sa[0], "tgt": sb[0], "T": T, "overlap": ov, "kind": "outdoor", "voxel": voxel,
                    "sensor": lidar.sensor_dict(),
                    "meta": {"scene_seed": int(scene_seed), "src_station": float(stations[a]),
                             "tgt_station": float(stations[b]), "distance": float(np.linalg.norm(T[:3, 3])),
                             "overlap_src_tgt": round(ov_ab, 6), "overlap_tgt_src": round(ov_ba, 6)}})
    return out


def _road_xy(street, x: float, lateral: float) -> np.ndarray:
    """World (x, y) ``lateral`` metres left of the centre line at station x (as ``drive_poses`` places a car)."""
    h = float(street.heading(x))
    return np.array([x - np.sin(h) * lateral, float(street.centre_y(x)) + np.cos(h) * lateral])


def _sensor_is_clear(scene, pose: np.ndarray, height: float, clearance: float) -> bool:
    """Nothing within ``clearance`` around the sensor (horizontal and 14° down rays) and ground below it:
    a revisit pose must not stand inside or on top of a car frozen in the lane.
    """
    az = np.linspace(0.0, 2 * np.pi, 24, endpoint=False)
    rays = [np.stack([np.cos(az) * np.cos(e), np.sin(az) * np.cos(e), np.full_like(az, np.sin(e))], 1)
            for e in (0.0, -0.25)]
    d = np.concatenate(rays + [np.array([[0.0, 0.0, -1.0]])])
    t, _ = cast(scene, pose[:3, 3], d @ pose[:3, :3].T)
    return bool(t[:-1].min() > clearance and abs(t[-1] - height) < 0.3)


def _solve_station(street, xa: float, pa: np.ndarray, lateral: float, d: float, sign: float, length: float):
    """Station of a point ``lateral`` off the centre line, ``d`` metres (3-D, over the ground) from ``pa``
    along the street in direction ``sign``; None if it would leave [0, length].
    """
    za = float(street.ground_z(*pa))
    xb = xa + sign * d
    for _ in range(5):
        pb = _road_xy(street, xb, lateral)
        gap = float(np.sqrt(np.sum((pb - pa) ** 2) + (float(street.ground_z(*pb)) - za) ** 2))
        xb += sign * (d - gap)
    return xb if 0.0 <= xb <= length else None


def revisit_scene_pairs(scene_seed: int, rng: np.random.Generator, lo: float, hi: float, params: OutdoorParams,
                        n_max: int) -> list:
    """Up to ``n_max`` LiDAR revisit pairs of one street: two passes ``params.revisit.distance`` apart, the
    second one heading anywhere relative to the first (uniform yaw), each in the lane of its travel
    direction; overlap in [lo, hi].

    The first pass drives along or against the street (even odds), in the right-hand lane of its
    direction; the second is turned by the drawn relative yaw and placed in the lane of its own direction
    (a crossing car drives near the centre line). Both carry the same LiDAR (one device per street) at one
    mount height per pair, tilted with the ground plus suspension sway. A pose with a surface within
    ``clearance`` (a car frozen in the lane) is drawn again.
    """
    rv = params.revisit if params.revisit is not None else RevisitParams()
    street = make_street(rng, params.street_length, params.clutter)
    scene = raycasting_scene(street.vertices, street.triangles)
    beams = params.lidar.directions(rng)  # one device per street
    voxel = VOXEL["outdoor"]
    hw, L = street.road_half, params.street_length
    out = []
    for attempt in range(n_max * params.tries_per_pair):
        if len(out) >= n_max:
            break
        d = rng.uniform(*rv.distance)
        dpsi = np.deg2rad(rng.uniform(*rv.heading_deg))
        height = rng.uniform(*rv.height)
        xa, back, sign = rng.uniform(0.0, L), rng.random() < 0.5, rng.choice([-1.0, 1.0])
        wander = rng.uniform(-rv.wander, rv.wander, 2)
        psi_a = float(street.heading(xa)) + (np.pi if back else 0.0) + np.deg2rad(rv.yaw_wobble_deg) * rng.normal()
        la = rv.lane * hw * (1.0 if back else -1.0) + wander[0]
        pa = _road_xy(street, xa, la)
        psi_b = psi_a + dpsi
        lb = -rv.lane * hw * np.cos(psi_b - float(street.heading(xa))) + wander[1]
        xb = _solve_station(street, xa, pa, lb, d, sign, L)
        if xb is None:
            sign = -sign
            xb = _solve_station(street, xa, pa, lb, d, sign, L)
        if xb is None:
            continue
        pb = _road_xy(street, xb, lb)
        Pa, Pb = ground_poses(street, [pa[0], pb[0]], [pa[1], pb[1]], [psi_a, psi_b], rng, height)
        T = relative(Pa, Pb)
        dist = float(np.linalg.norm(T[:3, 3]))
        if not (rv.distance[0] <= dist <= rv.distance[1]):
            continue
        if not all(_sensor_is_clear(scene, P, height, rv.clearance) for P in (Pa, Pb)):
            continue
        sa = _lidar_scan(params, scene, Pa, np.random.default_rng([scene_seed, 8, attempt, 0]), beams)
        sb = _lidar_scan(params, scene, Pb, np.random.default_rng([scene_seed, 8, attempt, 1]), beams)
        ov_ab, ov_ba = _overlap_world(sa[1], sb[2], voxel), _overlap_world(sb[1], sa[2], voxel)
        ov = max(ov_ab, ov_ba)
        if not (lo <= ov <= hi):
            continue
        R_rel = Pa[:3, :3].T @ Pb[:3, :3]  # the second sensor's orientation in the first one's frame
        heading = float(np.rad2deg(np.arctan2(R_rel[1, 0], R_rel[0, 0])) % 360.0)
        out.append({"src": sa[0], "tgt": sb[0], "T": T, "overlap": ov, "kind": "outdoor", "voxel": voxel,
                    "sensor": params.lidar.sensor_dict(),
                    "meta": {"scene_seed": int(scene_seed), "src_station": round(float(xa), 4),
                             "tgt_station": round(float(xb), 4), "src_lateral": round(float(la), 4),
                             "tgt_lateral": round(float(lb), 4), "distance": round(dist, 4),
                             "heading_deg": round(heading, 3), "direction": revisit_direction(heading),
                             "sensor_height": round(float(height), 4),
                             "overlap_src_tgt": round(ov_ab, 6), "overlap_tgt_src": round(ov_ba, 6)}})
    return out


OVERLAP_RULES = ("max", "directed")


@dataclass
class ObjectParams:
    """Knobs of the object generator (recorded in the manifest)."""

    scanner: TriangulationScanner = field(default_factory=TriangulationScanner)
    size: tuple = (0.08, 0.30)           # largest extent of the object (m)
    plate: float = 0.3                   # probability of a flat base plate (turntable stand)
    detail: tuple = (0.0003, 0.002)      # rms of the millimetre surface relief (m, ``waves``), drawn per object
    relief: str = "bumps"                # bumps (scattered, non-repeating) | fine (1-4 mm) | waves (before 2026-12-16)
    az_step_deg: tuple = (15.0, 40.0)    # turntable step, drawn per object
    elevation_deg: tuple = (-20.0, 50.0)
    rings: tuple = (1, 2)                # elevation rings per object (inclusive range)
    max_scans: int = 16
    max_points: int = 40000
    min_points: int = 500
    pairs_per_scene: int = 4
    none_other_object: float = 0.5       # share of "none" pairs drawn between two different objects
    overlap: str = "max"                 # the pair's overlap for binning: max of both directions | directed (src → tgt)

    def __post_init__(self) -> None:
        # checked here, before any scene is scanned, not once per scene deep in the pair loop
        if self.overlap not in OVERLAP_RULES:
            raise ValueError(f"overlap: one of {OVERLAP_RULES}, not {self.overlap!r}")
        if not 0.0 <= float(self.plate) <= 1.0:
            raise ValueError(f"plate: a probability in [0, 1], not {float(self.plate):g}")

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "scanner"}
        d = {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}
        d["scanner"] = self.scanner.params()
        return d


def _object_scans(scene_seed: int, rng: np.random.Generator, params: ObjectParams, index: int):
    """One object and its turntable scans: (object, baseline, list of scan dicts)."""
    obj = make_object(rng, params.size, params.plate, params.detail, params.relief)
    scene = raycasting_scene(obj.vertices, obj.triangles)
    scanner = params.scanner
    baseline = float(rng.uniform(*scanner.baseline))  # one device per object
    poses = turntable_poses(obj, rng, scanner, params.az_step_deg, params.elevation_deg, params.rings,
                            params.max_scans)
    voxel = VOXEL["object"]
    scans = []
    for k, (P, dist, az, el) in enumerate(poses):
        srng = np.random.default_rng([scene_seed, 3, index, k])  # per-scan stream
        st = scanner.draw(srng)
        half_tan = scanner.fov_margin * obj.radius / np.sqrt(dist * dist - obj.radius ** 2)
        pts = scanner.render(scene, P, srng, baseline, half_tan, distance=dist, **st)
        pts = _cap(pts, params.max_points, srng).astype(np.float32)
        w = transform(P, voxel_down(pts.astype(np.float64), voxel))  # voxelised in its own frame
        meta = {"azimuth_deg": round(az, 3), "elevation_deg": round(el, 3), "standoff": round(dist, 5),
                **{k2: (round(v, 6) if isinstance(v, float) else v) for k2, v in st.items()}}
        scans.append({"pts": pts, "pose": P, "world": w, "tree": _kdtree(w) if len(w) else None, "meta": meta})
    return obj, baseline, scans


def _scan_overlap(a: dict, b: dict, voxel: float) -> tuple:
    if a["tree"] is None or b["tree"] is None:
        return 0.0, 0.0
    return _overlap_world(a["world"], b["tree"], voxel), _overlap_world(b["world"], a["tree"], voxel)


def _object_meta(obj, baseline: float) -> dict:
    return {"shape": obj.shape, "size": round(obj.size, 6), "parts": int(obj.parts), "plate": obj.plate,
            "baseline": round(baseline, 6)}


def object_scene_pairs(scene_seed: int, rng: np.random.Generator, lo: float, hi: float, bin_name: str,
                       params: ObjectParams, n_max: int) -> list:
    """Up to ``n_max`` scan pairs around one object with overlap in [lo, hi]: the larger of both directions,
    or with ``params.overlap == "directed"`` the source's share that the target saw too (how the real dev
    set bins its pairs; under it a "10–30 %" pair may hold more of the target's side).

    For the ``none`` bin a share ``none_other_object`` of the pairs pairs a scan of this object with one of
    a second, different object; their T composes both scanner poses in a shared object frame (both objects
    stand centred on z = 0), which is as wrong a registration as any.
    """
    voxel = VOXEL["object"]
    obj, baseline, scans = _object_scans(scene_seed, rng, params, 0)
    ok = [len(s["pts"]) >= params.min_points for s in scans]
    K = len(scans)
    ov = np.zeros((K, K))
    for i in range(K):
        for j in range(i + 1, K):
            if ok[i] and ok[j]:
                ov[i, j], ov[j, i] = _scan_overlap(scans[i], scans[j], voxel)
    directed = params.overlap == "directed" and bin_name != "none"   # a "none" pair shares nothing either way
    pair_ov = ov if directed else np.maximum(ov, ov.T)
    cand = [(i, j) for i in range(K) for j in range(K) if i != j and ok[i] and ok[j] and lo <= pair_ov[i, j] <= hi]
    order = _spread_order(np.array([pair_ov[c] for c in cand]), lo, hi, rng)
    n_same = n_max
    cross: list = []
    if bin_name == "none" and params.none_other_object > 0:
        orng = np.random.default_rng(np.random.SeedSequence([int(scene_seed), 3, 1]))
        n_cross = int(np.sum(orng.random(n_max) < params.none_other_object))
        if n_cross:
            obj_b, baseline_b, scans_b = _object_scans(scene_seed, orng, params, 1)
            for i in range(K):
                for j in range(len(scans_b)):
                    if not ok[i] or len(scans_b[j]["pts"]) < params.min_points:
                        continue
                    o_ab, o_ba = _scan_overlap(scans[i], scans_b[j], voxel)
                    if lo <= max(o_ab, o_ba) <= hi:
                        cross.append((i, j, o_ab, o_ba))
            cross = [cross[k] for k in orng.permutation(len(cross))]
            n_same = n_max - min(n_cross, len(cross))
    chosen, used = [], {}
    for k in order:  # each scan in at most two chosen pairs
        i, j = cand[k]
        if len(chosen) >= n_same:
            break
        if used.get(i, 0) >= 2 or used.get(j, 0) >= 2 or (j, i) in chosen:
            continue
        chosen.append((i, j))
        used[i] = used.get(i, 0) + 1
        used[j] = used.get(j, 0) + 1
    cross = cross[:n_max - len(chosen)]  # other-object pairs also fill in for missing same-object ones
    base = {"scene_seed": int(scene_seed), **_object_meta(obj, baseline)}
    out = []
    for i, j in chosen:
        out.append({"src": scans[i]["pts"], "tgt": scans[j]["pts"], "T": relative(scans[i]["pose"], scans[j]["pose"]),
                    "overlap": float(pair_ov[i, j]), "kind": "object", "voxel": voxel, "sensor": {},
                    "meta": {**base, "src_object": 0, "tgt_object": 0, "src_scan": int(i), "tgt_scan": int(j),
                             "src_settings": scans[i]["meta"], "tgt_settings": scans[j]["meta"],
                             "overlap_src_tgt": round(float(ov[i, j]), 6),
                             "overlap_tgt_src": round(float(ov[j, i]), 6)}})
    for i, j, o_ab, o_ba in cross:
        a, b = scans[i], scans_b[j]
        out.append({"src": a["pts"], "tgt": b["pts"], "T": relative(a["pose"], b["pose"]),
                    "overlap": float(max(o_ab, o_ba)), "kind": "object", "voxel": voxel, "sensor": {},
                    "meta": {**base, "src_object": 0, "tgt_object": 1, "src_scan": int(i), "tgt_scan": int(j),
                             "tgt_object_meta": _object_meta(obj_b, baseline_b),
                             "src_settings": a["meta"], "tgt_settings": b["meta"],
                             "overlap_src_tgt": round(float(o_ab), 6), "overlap_tgt_src": round(float(o_ba), 6)}})
    return out
