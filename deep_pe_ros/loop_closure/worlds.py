"""Scan sequences that close loops, with look-alike places, exact ground truth, and their rosbag2 bags.

Two worlds, both deterministic from a seed of the synthetic **test** split:

- ``street``: a LiDAR drive down a generated street and back (U-turn at the end, the return in the other
  lane), so every place of the way out is revisited, seen from the opposite direction 2–4 m across. The
  left-hand facades of one stretch (buildings, sidewalk, trees) are copied onto a later stretch: repeated
  facades, while the road, parked cars and the other side differ.
- ``rooms``: a depth camera walked through a row of rooms joined by doorways and back again, looking
  left and right as it goes. The last room is a twin of the first: same size, same wall on one side
  (furniture and decor), different furniture elsewhere (identical hotel / office rooms).

Each look-alike pair is an :class:`Alias`: a rigid world→world map ``C`` from a region to its copy, so the
place-recognition guess of a keyframe at pose ``P_a`` matched to one at ``P_b`` in the copy is
``inv(P_b) @ C @ P_a`` (what a descriptor would align), and its true pose is ``inv(P_b) @ P_a``.

``write_loop_bag`` writes the scans (``/points``), ground truth (``/gt_pose``) and the world's loop facts
(``/loop_world``, one latched ``std_msgs/String`` of JSON: aliases, sensor, keyframe spacing) as a bag.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Union

import numpy as np

WORLDS = ("street", "rooms")
KIND_OF = {"street": "outdoor", "rooms": "indoor"}
WORLD_TOPIC = "/loop_world"
STRING_TYPE = "std_msgs/msg/String"
PathLike = Union[str, Path]


@dataclass
class Alias:
    """A look-alike region: points in ``box`` (world x0, y0, x1, y1) have a copy at ``C @ point``."""

    C: np.ndarray
    box: tuple
    what: str

    def to_dict(self) -> dict:
        return {"C": np.asarray(self.C).tolist(), "box": [float(v) for v in self.box], "what": self.what}

    @staticmethod
    def from_dict(d: dict) -> "Alias":
        return Alias(np.asarray(d["C"], dtype=np.float64).reshape(4, 4), tuple(d["box"]), str(d.get("what", "")))


@dataclass
class LoopSequence:
    """Scans (sensor frame) with their sensor-to-world poses, and how a SLAM system would key-frame them."""

    world: str
    clouds: List[np.ndarray]
    poses: np.ndarray                 # (N, 4, 4)
    frame: str
    voxel: float                      # scan voxel (what the bag carries)
    sensor: Dict[str, object]         # Config sensor_* fields of the device
    aliases: List[Alias]
    keyframe_every: int               # scans between keyframes
    submap: int                       # scans fused into one keyframe cloud (1 = the scan itself)
    meta: Dict[str, object] = field(default_factory=dict)

    @property
    def kind(self) -> str:
        return KIND_OF[self.world]

    def world_info(self) -> dict:
        """What ``/loop_world`` carries: everything the experiment needs besides scans and poses."""
        return {"format": "deep_pe_ros.loop_world/1", "world": self.world, "kind": self.kind,
                "keyframe_every": self.keyframe_every, "submap": self.submap, "sensor": self.sensor,
                "aliases": [a.to_dict() for a in self.aliases], "meta": self.meta}


def _frame(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _rz(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# ============================================================================================= street
def _street_frame(street, x: float) -> np.ndarray:
    """Road frame at station x: on the centre line, on the ground, x along the road."""
    y = float(street.centre_y(x))
    return _frame(_rz(float(street.heading(x))), [x, y, float(street.ground_z(x, y))])


def _ground_triangles(street) -> int:
    """make_street lays its ground heightfield first, on a 1 m grid over x [-40, length+40), y [-50, 50]."""
    nx = len(np.arange(-40.0, street.length + 40.0, 1.0))
    ny = len(np.arange(-50.0, 50.0 + 1e-9, 1.0))
    n = 2 * (nx - 1) * (ny - 1)
    cen = street.vertices[street.triangles[:n]].astype(np.float64).mean(1)
    assert np.abs(cen[:, 2] - street.ground_z(cen[:, 0], cen[:, 1])).max() < 0.3, "street ground layout changed"
    return n


def _copy_facades(street, xa: float, xb: float, width: float):
    """Mesh with the left-hand roadside of [xa, xa+width) copied over [xb, xb+width); (V, T, C)."""
    V = street.vertices.astype(np.float64)
    T = street.triangles.astype(np.int64)
    n_ground = _ground_triangles(street)
    cen = V[T].mean(1)
    lateral = cen[:, 1] - street.centre_y(cen[:, 0])
    roadside = (np.arange(len(T)) >= n_ground) & (lateral > street.road_half + 0.2)
    src = roadside & (cen[:, 0] >= xa) & (cen[:, 0] < xa + width)
    dst = roadside & (cen[:, 0] >= xb) & (cen[:, 0] < xb + width)
    C = _street_frame(street, xb) @ np.linalg.inv(_street_frame(street, xa))
    copied = V[T[src]].reshape(-1, 3) @ C[:3, :3].T + C[:3, 3]
    T_new = np.concatenate([T[~dst], len(V) + np.arange(len(copied)).reshape(-1, 3)])
    return np.concatenate([V, copied]), T_new, C


def _clear_path(street, V: np.ndarray, T: np.ndarray, path_xy: np.ndarray, radius: float = 1.6):
    """Drop the objects (connected mesh parts) the car would drive through: cars frozen in the return lane.

    A part goes when one of its vertices lies within ``radius`` of the path and it reaches below 2.2 m
    above the ground (tree crowns and lamp arms overhead stay).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    n_ground = _ground_triangles(street)
    obj = T[n_ground:]
    rows = np.repeat(obj[:, 0], 2)
    cols = obj[:, 1:].ravel()
    g = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(V), len(V)))
    _, label = connected_components(g, directed=False)
    d, _ = cKDTree(path_xy).query(V[:, :2])
    height = V[:, 2] - street.ground_z(V[:, 0], V[:, 1])
    near = np.zeros(label.max() + 1, bool)
    np.logical_or.at(near, label, d < radius)
    low = np.zeros(label.max() + 1, bool)
    np.logical_or.at(low, label, height < 2.2)
    drop = near & low
    keep = np.ones(len(T), bool)
    keep[n_ground:] = ~drop[label[obj[:, 0]]]
    return T[keep], int(drop.sum())


def _ground_poses(street, px: np.ndarray, py: np.ndarray, yaw: np.ndarray, height: float = 1.73) -> np.ndarray:
    """LiDAR poses at (px, py) heading ``yaw``, tilted with the ground (as ``drive_poses`` does)."""
    e = 1.0
    gz = street.ground_z(px, py)
    pitch = -np.arctan((street.ground_z(px + e * np.cos(yaw), py + e * np.sin(yaw)) - gz) / e)
    roll = np.arctan((street.ground_z(px - e * np.sin(yaw), py + e * np.cos(yaw)) - gz) / e)
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], 1)).as_matrix()
    return np.stack([_frame(R[i], [px[i], py[i], gz[i] + height]) for i in range(len(px))])


def _sweep(lidar, scene, P_prev: np.ndarray, P: np.ndarray, rng, beams: np.ndarray, chunks: int = 16):
    """One revolution of a moving LiDAR, in the frame of its end pose ``P``, without deskewing.

    The head turns once while the car moves from ``P_prev`` to ``P`` (10 Hz: a scan per metre is 36 km/h),
    so each azimuth sector is seen from where the car was at that instant: the motion distortion a real
    sweep has and that the bag's xyz-only clouds give the odometry no timestamps to remove.
    """
    from scipy.spatial.transform import Rotation, Slerp

    az = np.mod(np.arctan2(beams[:, 1], beams[:, 0]), 2 * np.pi)
    sector = np.minimum((az / (2 * np.pi) * chunks).astype(int), chunks - 1)
    slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([P_prev[:3, :3], P[:3, :3]])))
    inv = np.linalg.inv(P)
    out = []
    for k in range(chunks):
        w = (k + 0.5) / chunks
        Pk = _frame(slerp([w]).as_matrix()[0], (1 - w) * P_prev[:3, 3] + w * P[:3, 3])
        pts = lidar.render(scene, Pk, rng, beams[sector == k])
        M = inv @ Pk
        out.append(pts @ M[:3, :3].T + M[:3, 3])
    return np.concatenate(out)


def street_sequence(seed: int = 0, length: float = 100.0, step: float = 1.0, alias: bool = True,
                    keyframe_every: int = 3, turn_step: float = 0.35) -> LoopSequence:
    """A drive of ``length`` metres down a street and back; scans every ``step`` metres (``turn_step``
    in the U-turn, where the car slows down).
    """
    from ..data.generate import scene_rng, scene_seed
    from ..data.pairs import voxel_down
    from ..data.scenes import make_street
    from ..data.sensors import SpinningLidar, raycasting_scene
    from ..data.trajectory import drive_poses

    if length < 30.0:
        raise ValueError(f"length: a street loop needs at least 30 m, got {length:g}")
    rng = scene_rng("outdoor", scene_seed("test", seed, 0))
    street_len = length + 30.0
    street = make_street(rng, length=street_len)
    aliases = []
    V, T = street.vertices.astype(np.float64), street.triangles.astype(np.int64)
    x0 = 5.0
    if alias:
        width = 0.25 * length
        xa, xb = x0 + 0.12 * length, x0 + 0.57 * length
        V, T, C = _copy_facades(street, xa, xb, width)
        aliases.append(Alias(C, (xa, -1e4, xa + width, 1e4), "left-hand facades, sidewalk and trees of "
                             f"stations [{xa:.1f}, {xa + width:.1f}) m copied to [{xb:.1f}, {xb + width:.1f}) m"))
    xs = np.arange(x0, x0 + length + 1e-9, step)
    out = drive_poses(street, xs, rng, lane=-0.3)
    back = drive_poses(street, xs[::-1], rng, lane=0.3) @ _frame(_rz(np.pi), [0, 0, 0])
    # U-turn: half an ellipse ahead of the end, from the outbound lane into the return lane.
    p0, p1 = out[-1, :2, 3], back[0, :2, 3]
    lat = (p1 - p0) / np.linalg.norm(p1 - p0)
    fwd = np.array([lat[1], -lat[0]])
    r, b = 0.5 * np.linalg.norm(p1 - p0), 6.0
    n_turn = max(6, int(np.ceil(0.5 * np.pi * (r + b) / turn_step)))
    th = np.linspace(0.0, np.pi, n_turn + 2)[1:-1]
    pos = 0.5 * (p0 + p1) - r * np.cos(th)[:, None] * lat + b * np.sin(th)[:, None] * fwd
    tan = r * np.sin(th)[:, None] * lat + b * np.cos(th)[:, None] * fwd
    turn = _ground_poses(street, pos[:, 0], pos[:, 1], np.arctan2(tan[:, 1], tan[:, 0]))
    poses = np.concatenate([out, turn, back])
    dense = np.concatenate([np.linspace(a, b, 5, endpoint=False) for a, b in zip(poses[:-1, :2, 3], poses[1:, :2, 3])])
    T, cleared = _clear_path(street, V, T, dense)
    scene = raycasting_scene(V, T)
    lidar = SpinningLidar()
    beams = lidar.directions(rng)
    voxel = 0.25
    clouds = [voxel_down(_sweep(lidar, scene, poses[max(i - 1, 0)], P, rng, beams), voxel).astype(np.float32)
              for i, P in enumerate(poses)]
    sensor = {"sensor_model": "spherical", "sensor_height": lidar.beams, "sensor_h_res_deg": lidar.h_res_deg,
              "sensor_v_min_deg": float(lidar.v_fov_deg[0]), "sensor_v_max_deg": float(lidar.v_fov_deg[1]),
              "sensor_max_range": float(lidar.max_range)}
    meta = {"seed": int(seed), "length_m": float(length), "step_m": float(step), "uturn_scans": int(n_turn),
            "road_half_m": float(street.road_half), "objects_cleared_from_path": cleared, "lanes": "out at -0.3, back at +0.3 road half-widths"}
    return LoopSequence("street", clouds, poses, "lidar", voxel, sensor, aliases, keyframe_every, 1, meta)


# ============================================================================================= rooms
def _furnish_wall(mb, rng, placer, p0, p1, n_in, H) -> None:
    """A wall with baseboard, decor and furniture standing against it (as ``make_room`` furnishes)."""
    from ..data.scenes import WALL_ITEMS, _aabb, _local, _place, _wall_decor
    from ..data.primitives import rot_z

    p0, p1, n_in = (np.asarray(v, dtype=np.float64) for v in (p0, p1, n_in))
    L = float(np.linalg.norm(p1 - p0))
    d = (p1 - p0) / L
    yaw = float(np.arctan2(-n_in[0], n_in[1]))
    mb.wall(p0, p1, 0.0, H)
    bb_h = rng.uniform(0.05, 0.1)
    c2 = p0 + d * L / 2 + n_in * 0.008
    mb.box([c2[0], c2[1], bb_h / 2], [L, 0.016, bb_h], rot_z(yaw))
    _wall_decor(mb, rng, p0, d, n_in, L, H, [])
    names = list(WALL_ITEMS)
    p = np.array([WALL_ITEMS[k][1] for k in names])
    for _ in range(int(rng.poisson(L / 1.1))):
        fn = WALL_ITEMS[str(rng.choice(names, p=p / p.sum()))][0]
        part, (w, dep, h) = _local(fn, rng, 1.0)
        if w > L - 0.1:
            continue
        for _ in range(8):
            u = rng.uniform(w / 2 + 0.02, L - w / 2 - 0.02)
            c2 = p0 + d * u + n_in * (dep / 2 + 0.01)
            if placer.try_add(_aabb(c2, w, dep, yaw), pad=0.02):
                _place(mb, part, c2, yaw)
                break


def _furnish_floor(mb, rng, placer, cell) -> None:
    """Free-standing furniture and loose clutter on a room's floor (outside the reserved walkway)."""
    from ..data.scenes import FREE_ITEMS, _aabb, _local, _place, clutter

    names = list(FREE_ITEMS)
    p = np.array([FREE_ITEMS[k][1] for k in names])
    lo, hi = np.asarray(cell[:2]), np.asarray(cell[2:])
    area = float(np.prod(hi - lo))
    for _ in range(int(rng.poisson(area / 3.0)) + 1):
        part, (w, dep, h) = _local(FREE_ITEMS[str(rng.choice(names, p=p / p.sum()))][0], rng, 1.0)
        yaw = rng.uniform(0, 2 * np.pi)
        for _ in range(8):
            c2 = rng.uniform(lo, hi)
            if placer.try_add(_aabb(c2, w, dep, yaw), pad=0.08):
                _place(mb, part, c2, yaw)
                break
    for _ in range(int(rng.poisson(area / 2.0))):
        c2 = rng.uniform(lo, hi)
        box = _aabb(c2, 0.35, 0.35, 0.0)
        if placer.try_add(box, pad=0.0):
            clutter(mb, rng, box[0], box[1], box[2], box[3], 0.0, 1, max_size=0.4)


def _rooms_mesh(rng, n_rooms: int, alias: bool):
    """A row of rooms along x joined by doorways; with ``alias`` the last one twins the first."""
    from ..data.primitives import MeshBuilder
    from ..data.scenes import _Placer

    D, H = rng.uniform(3.8, 4.6), rng.uniform(2.5, 3.0)
    W = rng.uniform(3.8, 5.0, n_rooms)
    twin_seed = int(rng.integers(2 ** 31))
    seeds = rng.integers(2 ** 31, size=(n_rooms, 3))
    if alias:
        W[-1] = W[0]
    x0s = np.concatenate([[0.0], np.cumsum(W)])
    total = float(x0s[-1])
    mb = MeshBuilder()
    mb.quad([[0, 0, 0], [total, 0, 0], [total, D, 0], [0, D, 0]])
    mb.quad([[0, 0, H], [0, D, H], [total, D, H], [total, 0, H]])
    door = (D / 2 - 0.55, D / 2 + 0.55, 0.0, 2.1)
    for k in range(n_rooms + 1):                  # cross walls; inner ones have a doorway on the walkway
        x = float(x0s[k])
        mb.wall([x, 0.0], [x, D], 0.0, H, [] if k in (0, n_rooms) else [door])
    for k in range(n_rooms):
        x0, x1 = float(x0s[k]), float(x0s[k + 1])
        placer = _Placer(np.array([[x0, 0.0, x1, D]]))
        placer.boxes.append(np.array([x0, D / 2 - 0.8, x1, D / 2 + 0.8]))    # the walkway stays clear
        far_seed = twin_seed if alias and k in (0, n_rooms - 1) else int(seeds[k, 0])
        # The far (+y) wall first, from its own stream and a fresh placer: identical in twin rooms.
        _furnish_wall(mb, np.random.default_rng(far_seed), placer, [x1, D], [x0, D], [0, -1], H)
        _furnish_wall(mb, np.random.default_rng(int(seeds[k, 1])), placer, [x0, 0.0], [x1, 0.0], [0, 1], H)
        _furnish_floor(mb, np.random.default_rng(int(seeds[k, 2])), placer, [x0, 0.0, x1, D])
    V, T = mb.arrays()
    return V, T, D, H, x0s


def _walk_poses(x_start: float, x_end: float, y0: float, step: float, rng, sweep_deg: float = 70.0,
                sweep_len: float = 2.5, turn_frames: int = 24) -> np.ndarray:
    """Camera poses walking x_start → x_end and back along y ≈ y0, gaze sweeping left and right."""
    from ..data.trajectory import look_rotation

    n = int(np.floor((x_end - x_start) / step)) + 1
    x = x_start + step * np.arange(n)
    xs = np.concatenate([x, np.full(turn_frames, x[-1]), x[::-1]])
    heading = np.concatenate([np.zeros(n), np.linspace(0.0, np.pi, turn_frames + 2)[1:-1], np.full(n, np.pi)])
    s = np.concatenate([step * np.arange(n), np.full(turn_frames, step * (n - 1)), step * (n - 1 + np.arange(1, n + 1))])
    ph = rng.uniform(0, 2 * np.pi, 4)
    ys = y0 + 0.15 * np.sin(2 * np.pi * s / 3.1 + ph[0])
    yaw = heading + np.deg2rad(sweep_deg) * np.sin(2 * np.pi * s / sweep_len + ph[1])
    pitch = -0.35 + 0.08 * np.sin(2 * np.pi * s / 1.7 + ph[2])
    roll = 0.03 * np.sin(2 * np.pi * s / 2.3 + ph[3])
    T = np.tile(np.eye(4), (len(xs), 1, 1))
    T[:, :3, :3] = look_rotation(yaw, pitch, roll)
    T[:, 0, 3], T[:, 1, 3] = xs, ys
    T[:, 2, 3] = 1.45 + 0.04 * np.sin(2 * np.pi * s / 1.3 + ph[0])
    return T


def rooms_sequence(seed: int = 0, rooms: int = 3, step: float = 0.05, alias: bool = True,
                   keyframe_every: int = 25, submap: int = 25, sweep_deg: float = 50.0) -> LoopSequence:
    """A walk through ``rooms`` rooms and back; a depth view every ``step`` metres (and during the turn)."""
    from ..data.generate import scene_rng, scene_seed
    from ..data.pairs import voxel_down
    from ..data.sensors import PinholeCamera, raycasting_scene

    if rooms < 2:
        raise ValueError(f"rooms: need at least 2, got {rooms}")
    rng = scene_rng("indoor", scene_seed("test", seed, 0))
    V, T, D, H, x0s = _rooms_mesh(rng, rooms, alias)
    aliases = []
    if alias:
        shift = float(x0s[-2] - x0s[0])
        aliases.append(Alias(_frame(np.eye(3), [shift, 0.0, 0.0]), (float(x0s[0]), 0.0, float(x0s[1]), float(D)),
                             f"room 1 and room {rooms} are twins: same size and far wall (furniture, decor), "
                             "other furniture different"))
    scene = raycasting_scene(V, T)
    poses = _walk_poses(0.9, float(x0s[-1]) - 0.9, D / 2, step, rng, sweep_deg=sweep_deg)
    cam = PinholeCamera(width=200, height=150)
    voxel = 0.025
    clouds = [voxel_down(cam.render(scene, P, rng), voxel).astype(np.float32) for P in poses]
    for i, c in enumerate(clouds):
        if len(c) < 100:
            raise ValueError(f"rooms: view {i} of seed {seed} sees only {len(c)} points; try another seed")
    sensor = {"sensor_model": "pinhole", "sensor_width": cam.width, "sensor_height": cam.height,
              "sensor_fx": float(cam.fx), "sensor_fy": float(cam.fy), "sensor_min_range": cam.min_range,
              "sensor_max_range": cam.max_range}
    meta = {"seed": int(seed), "rooms": int(rooms), "room_widths_m": np.diff(x0s).round(3).tolist(),
            "depth_m": round(float(D), 3), "height_m": round(float(H), 3), "step_m": float(step)}
    return LoopSequence("rooms", clouds, poses, "camera", voxel, sensor, aliases, keyframe_every, submap, meta)


def loop_sequence(world: str, seed: int = 0, scale: float = 1.0, alias: bool = True) -> LoopSequence:
    """One of the worlds; ``scale`` < 1 shortens it (tests)."""
    if world == "street":
        return street_sequence(seed, length=max(30.0, 100.0 * scale), alias=alias)
    if world == "rooms":
        return rooms_sequence(seed, rooms=max(2, int(round(3 * scale))), alias=alias)
    raise ValueError(f"world: unknown {world!r} (use {', '.join(WORLDS)})")


# ============================================================================================= bags
def write_loop_bag(out: PathLike, storage: str = "mcap", world: str = "street", seed: int = 0, rate: float = 10.0,
                   scale: float = 1.0, topic: str = "/points", gt_topic: str = "/gt_pose",
                   seq: Optional[LoopSequence] = None) -> dict:
    """Write a loop sequence as a bag: clouds, PoseStamped ground truth at every scan, ``/loop_world``."""
    from .. import bags
    from ..replay import START_NS

    if not (rate > 0 and np.isfinite(rate)):
        raise ValueError(f"rate: must be > 0 Hz, got {rate}")
    out = Path(out)
    if out.exists():
        raise ValueError(f"{out}: exists already (a bag is a new directory; remove it or pick another)")
    seq = seq or loop_sequence(world, seed, scale)
    stamps = START_NS + int(round(1e9 / rate)) * np.arange(len(seq.clouds), dtype=np.int64)
    types = bags.typestore().types
    with bags.BagWriter(out, storage) as w:
        w.add_topic(topic, bags.CLOUD_TYPE)
        w.add_topic(gt_topic, "geometry_msgs/msg/PoseStamped")
        w.add_topic(WORLD_TOPIC, STRING_TYPE, latched=True)
        w.write(WORLD_TOPIC, int(stamps[0]), types[STRING_TYPE](data=json.dumps(seq.world_info())))
        for ns, P, cloud in zip(stamps, seq.poses, seq.clouds):
            w.write(gt_topic, int(ns), bags.pose_stamped(P, "world", int(ns)))
            w.write(topic, int(ns), bags.pointcloud2(cloud, seq.frame, int(ns)))
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    return {"bag": str(out), "storage": storage, "world": seq.world, "kind": seq.kind, "scans": len(seq.clouds),
            "topic": topic, "gt_topic": gt_topic, "frame": seq.frame, "aliases": len(seq.aliases),
            "points": [len(c) for c in seq.clouds], "bytes": int(size), "stamps_ns": stamps.tolist(),
            "poses": seq.poses}


def run_cli_make_loop_bag(args) -> int:
    """``deep-pe make-bag OUT --loop``."""
    world = "street" if args.kind == "outdoor" else "rooms"
    if not args.loop_scale > 0:
        raise ValueError(f"loop-scale: must be > 0, got {args.loop_scale}")
    info = write_loop_bag(args.out, args.storage, world, args.seed, rate=args.rate, scale=args.loop_scale,
                          topic=args.topic)
    print(f"wrote {info['bag']} ({info['storage']}, {info['bytes'] / 1e6:.2f} MB): {world} loop, {info['scans']} clouds "
          f"on {info['topic']} [{info['frame']}] ({min(info['points'])}-{max(info['points'])} points), "
          f"{info['scans']} poses on {info['gt_topic']} [world], {info['aliases']} look-alike region(s) on {WORLD_TOPIC}")
    return 0
