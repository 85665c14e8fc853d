"""Offline rosbag2 replay through the registration pipeline, and demo bags from the synthetic worlds.

``replay`` reads a bag with ``rosbags`` (no ROS runtime), pairs clouds the way a robot would (each scan
against the previous one or a keyframe, KITTI-style pairs at least D metres apart, or two topics by
nearest stamp), registers every pair, and scores it against ground truth from a pose topic or a
KITTI / TUM poses file. Results go to ``pairs.csv`` row by row (flushed, so an interrupted run keeps
what it did), ``summary.json`` and two plots. ``write_demo_bag`` makes the bags the tests and the
README use. Both are ``deep-pe`` subcommands (``replay``, ``make-bag``); see docs/replay.md.
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from . import bags
from .bags import BagError, BagReader, IndexedPoses, PoseTrack, format_stamp
from .config import EVALUATORS, PRESETS, Config, preset
from .metrics import pose_errors, thresholds_for

TARGET_MODES = ("previous", "keyframe-every")
STAGES = ("features", "matching", "sc2pcr", "evaluation", "refine", "total")
START_NS = 1_700_000_000 * 1_000_000_000   # stamp of a demo bag's first scan
PathLike = Union[str, Path]


def confidence_proxy(res) -> float:
    """The node's published confidence: the evaluator's, else the refined pose's inlier fraction."""
    conf = res.confidence
    if conf is None:
        conf = res.inlier_fraction if res.best >= 0 else 0.0
    return float(np.clip(conf, 0.0, 1.0)) if np.isfinite(conf) else 0.0


# ============================================================================================= demo bags
@dataclass
class ScanSequence:
    """A scan sequence: clouds in their sensor frame, sensor-to-world poses, and a denser GT track."""

    clouds: List[np.ndarray]
    poses: np.ndarray            # (N, 4, 4) pose of each cloud
    gt_poses: np.ndarray         # (2N-1, 4, 4): at every cloud and half-way between two
    frame: str
    voxel: float


def make_sequence(kind: str = "indoor", scans: int = 10, seed: int = 0) -> ScanSequence:
    """Scans along a trajectory through one synthetic test-split world (a room or a street).

    Indoor: single depth-camera views (200×150 px) every ~0.25 m of a walk around the room, 2.5 cm voxels
    (~5-10k points). Outdoor: HDL-64-like sweeps every 1.5 m of a drive, 0.25 m voxels (~15-20k points).
    Ground-truth poses are sampled at twice the scan rate so replay exercises interpolation while the
    poses at scan stamps stay exact.
    """
    from .data.generate import KINDS, scene_rng, scene_seed
    from .data.pairs import voxel_down
    from .data.scenes import make_room, make_street
    from .data.sensors import PinholeCamera, SpinningLidar, raycasting_scene
    from .data.trajectory import RoomTrajectory, drive_poses

    if kind not in KINDS:
        raise ValueError(f"kind: unknown {kind!r} (use {', '.join(KINDS)})")
    if scans < 2:
        raise ValueError(f"scans: need at least 2, got {scans}")
    s = scene_seed("test", seed, 0)
    rng = scene_rng(kind, s)
    half = np.arange(2 * scans - 1) / 2.0         # GT sample positions in scan units
    if kind == "indoor":
        room = make_room(rng)
        scene = raycasting_scene(room.vertices, room.triangles)
        traj = RoomTrajectory(room, rng, turns=1.5)
        step = 0.25 / max(traj.path_length(), 1.0)
        gt = traj.poses(rng.uniform(0.0, 1.0) + step * half)
        cam = PinholeCamera(width=200, height=150)
        frame, voxel = "camera", 0.025
        render = lambda P: cam.render(scene, P, rng)  # noqa: E731
    else:
        street = make_street(rng, length=40.0 + 1.5 * scans)
        scene = raycasting_scene(street.vertices, street.triangles)
        gt = drive_poses(street, 15.0 + 1.5 * half, rng)
        lidar = SpinningLidar()
        beams = lidar.directions(rng)
        frame, voxel = "lidar", 0.25
        render = lambda P: lidar.render(scene, P, rng, beams)  # noqa: E731
    poses = gt[::2]
    clouds = [voxel_down(render(P), voxel).astype(np.float32) for P in poses]
    for i, c in enumerate(clouds):
        if len(c) < 100:
            raise ValueError(f"make-bag: scan {i} of seed {seed} sees only {len(c)} points; try another seed")
    return ScanSequence(clouds=clouds, poses=poses, gt_poses=gt, frame=frame, voxel=voxel)


def fuse_map(seq: ScanSequence, max_points: int = 30000) -> np.ndarray:
    """All scans in the world frame, voxelised (2× the scan voxel) and capped: a latched target map."""
    from .data.pairs import transform, voxel_down

    world = np.concatenate([transform(P, c.astype(np.float64)) for P, c in zip(seq.poses, seq.clouds)])
    pts = voxel_down(world, 2 * seq.voxel)
    if len(pts) > max_points:
        pts = pts[np.sort(np.random.default_rng(0).choice(len(pts), max_points, replace=False))]
    return pts.astype(np.float32)


def write_demo_bag(out: PathLike, storage: str = "mcap", kind: str = "indoor", scans: int = 10, seed: int = 0,
                   rate: float = 2.0, map_cloud: bool = False, topic: str = "/points", gt_topic: str = "/gt_pose",
                   map_topic: str = "/map_cloud") -> dict:
    """Write a bag: clouds on ``topic``, PoseStamped ground truth on ``gt_topic`` (frame ``world``, twice
    the scan rate), and optionally one latched fused map on ``map_topic`` (frame ``world``, first stamp).

    Returns a description (paths, counts, stamps, poses) that tests use as the answer key.
    """
    if not (rate > 0 and np.isfinite(rate)):
        raise ValueError(f"rate: must be > 0 Hz, got {rate}")
    if storage not in bags.STORAGES:
        raise ValueError(f"storage: unknown {storage!r} (use {', '.join(bags.STORAGES)})")
    out = Path(out)
    if out.exists():
        raise ValueError(f"{out}: exists already (a bag is a new directory; remove it or pick another)")
    seq = make_sequence(kind, scans, seed)
    period = int(round(1e9 / rate))
    stamps = START_NS + period * np.arange(len(seq.clouds), dtype=np.int64)
    gt_stamps = START_NS + (period // 2) * np.arange(len(seq.gt_poses), dtype=np.int64)
    gt_stamps[::2] = stamps                       # exact at the scans even for an odd period
    with bags.BagWriter(out, storage) as w:
        w.add_topic(topic, bags.CLOUD_TYPE)
        w.add_topic(gt_topic, "geometry_msgs/msg/PoseStamped")
        if map_cloud:
            w.add_topic(map_topic, bags.CLOUD_TYPE, latched=True)
            w.write(map_topic, int(stamps[0]), bags.pointcloud2(fuse_map(seq), "world", int(stamps[0])))
        gi = 0
        for i, (ns, cloud) in enumerate(zip(stamps, seq.clouds)):
            while gi < len(gt_stamps) and gt_stamps[gi] <= ns:
                w.write(gt_topic, int(gt_stamps[gi]), bags.pose_stamped(seq.gt_poses[gi], "world", int(gt_stamps[gi])))
                gi += 1
            w.write(topic, int(ns), bags.pointcloud2(cloud, seq.frame, int(ns)))
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    return {"bag": str(out), "storage": storage, "kind": kind, "scans": len(seq.clouds), "topic": topic,
            "gt_topic": gt_topic, "map_topic": map_topic if map_cloud else None, "frame": seq.frame,
            "stamps_ns": stamps.tolist(), "gt_stamps_ns": gt_stamps.tolist(), "poses": seq.poses,
            "points": [len(c) for c in seq.clouds], "bytes": int(size)}


# ============================================================================================= planning
@dataclass
class CloudRef:
    """Where a cloud sits in the bag (its n-th message on its topic) and what pose it had."""

    index: int
    log_ns: int
    stamp_ns: int
    frame: str


@dataclass
class Plan:
    """Which clouds pair up; ``pairs`` hold (source index, target index) into ``src`` / ``tgt``."""

    src: List[CloudRef]
    tgt: List[CloudRef]
    pairs: List[Tuple[int, int]]
    two_topic: bool
    unpaired: int = 0
    description: str = ""


def plan_single(clouds: List[CloudRef], mode: str = "previous", every: int = 1,
                min_distance: Optional[float] = None, positions: Optional[np.ndarray] = None) -> List[Tuple[int, int]]:
    """Pairs of one topic, each scan against an earlier one.

    ``previous``: scan i against scan i-1. ``keyframe-every N``: keyframes are scans 0, N, 2N, …; every
    scan is registered against the newest keyframe before it. ``min_distance`` D (needs positions): the
    KITTI protocol of FCGF / 3DFeat-Net — from scan i, the first later scan j at least D metres away
    forms (j → i), and the search restarts at j + 1 (scans without ground truth are skipped).
    """
    n = len(clouds)
    if min_distance is not None:
        pos = np.asarray(positions, dtype=np.float64)
        pairs, i = [], 0
        while i < n:
            if not np.isfinite(pos[i]).all():
                i += 1
                continue
            d = np.linalg.norm(pos[i + 1:] - pos[i], axis=1)
            far = np.nonzero(np.nan_to_num(d, nan=-1.0) >= min_distance)[0]
            if not len(far):
                break
            j = i + 1 + int(far[0])
            pairs.append((j, i))
            i = j + 1
        return pairs
    if mode == "previous":
        return [(i, i - 1) for i in range(1, n)]
    if mode == "keyframe-every":
        pairs, kf = [], 0
        for i in range(1, n):
            pairs.append((i, kf))
            if i % every == 0:
                kf = i
        return pairs
    raise ValueError(f"target-mode: unknown {mode!r} (use previous or keyframe-every N)")


def plan_two_topic(src: List[CloudRef], tgt: List[CloudRef], max_dt_ns: Optional[int] = None):
    """Every source with the target of nearest stamp (ties → the earlier target); (pairs, unpaired)."""
    if not tgt:
        return [], len(src)
    ts = np.array([c.stamp_ns for c in tgt], dtype=np.int64)
    order = np.argsort(ts, kind="stable")
    ts_sorted = ts[order]
    pairs, unpaired = [], 0
    for i, s in enumerate(src):
        k = int(np.searchsorted(ts_sorted, s.stamp_ns))
        cands = [c for c in (k - 1, k) if 0 <= c < len(ts_sorted)]
        best = min(cands, key=lambda c: (abs(int(ts_sorted[c]) - s.stamp_ns), c))
        if max_dt_ns is not None and abs(int(ts_sorted[best]) - s.stamp_ns) > max_dt_ns:
            unpaired += 1
            continue
        pairs.append((i, int(order[best])))
    return pairs, unpaired


# ============================================================================================= replay
CSV_FIELDS = (["pair", "source_index", "target_index", "source_stamp", "target_stamp"]
              + [f"t{r}{c}" for r in range(4) for c in range(4)]
              + ["confidence", "failed", "reason", "num_correspondences", "num_candidates"]
              + [f"time_{s}_ms" for s in STAGES] + ["rre_deg", "rte_m", "success"])


@dataclass
class _Stats:
    """What the summary and plots need, accumulated pair by pair."""

    t: List[float] = field(default_factory=list)
    conf: List[float] = field(default_factory=list)
    failed: List[bool] = field(default_factory=list)
    rre: List[float] = field(default_factory=list)
    rte: List[float] = field(default_factory=list)
    success: List[float] = field(default_factory=list)     # 1, 0 or NaN (no ground truth)
    timings: Dict[str, List[float]] = field(default_factory=lambda: {s: [] for s in STAGES})

    def add(self, t: float, conf: float, failed: bool, rre: float, rte: float, success: float,
            timings: Dict[str, float]) -> None:
        self.t.append(t)
        self.conf.append(conf)
        self.failed.append(failed)
        self.rre.append(rre)
        self.rte.append(rte)
        self.success.append(success)
        for name in STAGES:
            if name in timings:
                self.timings[name].append(float(timings[name]))


def _gt_for(refs: List[CloudRef], gt, frame: str, by_index: bool) -> np.ndarray:
    """Sensor-to-world pose of each cloud (NaN where unknown); a cloud in the world frame is at identity."""
    if gt is None:
        return np.full((len(refs), 4, 4), np.nan)
    if by_index:
        P = gt.at_index(np.array([r.index for r in refs], dtype=np.int64))
    else:
        P = gt.at(np.array([r.stamp_ns for r in refs], dtype=np.int64))
    in_world = np.array([bool(frame) and r.frame == frame for r in refs], dtype=bool)
    P[in_world] = np.eye(4)
    return P


def _percentiles(v: Sequence[float]) -> dict:
    a = np.asarray(v, dtype=np.float64)
    if not len(a):
        return {"p50": None, "p90": None, "max": None, "mean": None}
    return {"p50": round(float(np.percentile(a, 50)), 2), "p90": round(float(np.percentile(a, 90)), 2),
            "max": round(float(a.max()), 2), "mean": round(float(a.mean()), 2)}


def _share(mask: np.ndarray, among: np.ndarray) -> Optional[float]:
    return round(float(mask[among].mean()), 4) if among.any() else None


def summarize(st: _Stats, info: dict) -> dict:
    """Summary numbers: pairs, registration recall, failure-flag shares, errors, latency."""
    failed = np.asarray(st.failed, dtype=bool)
    succ = np.asarray(st.success, dtype=np.float64)
    has_gt = np.isfinite(succ)
    ok = has_gt & (succ > 0.5)
    bad = has_gt & (succ < 0.5)
    rre, rte = np.asarray(st.rre), np.asarray(st.rte)
    out = dict(info)
    out.update({
        "pairs": int(len(failed)),
        "pairs_with_gt": int(has_gt.sum()),
        "successes": int(ok.sum()),
        "registration_recall": round(float(ok.sum() / has_gt.sum()), 4) if has_gt.any() else None,
        "flagged_failed": int(failed.sum()),
        # FSRR-like: how well the failure flag separates the unsuccessful pairs from the successful ones.
        "flagged_among_unsuccessful": _share(failed, bad),
        "flagged_among_successful": _share(failed, ok),
        "rre_deg_median_successful": round(float(np.median(rre[ok])), 4) if ok.any() else None,
        "rte_m_median_successful": round(float(np.median(rte[ok])), 4) if ok.any() else None,
        "rre_deg_median": round(float(np.nanmedian(rre)), 4) if has_gt.any() else None,
        "rte_m_median": round(float(np.nanmedian(rte)), 4) if has_gt.any() else None,
        "confidence_mean": round(float(np.mean(st.conf)), 4) if st.conf else None,
        "latency_ms": _percentiles(st.timings["total"]),
        "stage_ms_mean": {s: (round(float(np.mean(v)), 2) if v else None) for s, v in st.timings.items()},
    })
    return out


def format_summary(s: dict) -> str:
    """The printed summary (a few lines)."""
    def pct(x):
        return "n/a" if x is None else f"{100 * x:.1f} %"

    where = s["source_topic"] + (f" -> {s['target_topic']}" if s.get("target_topic") else f" ({s['pairing']})")
    lines = [f"replay {s['bag']}: {s['pairs']} pairs, {where}, evaluator {s['evaluator']}, "
             f"config {s['config']}, voxel {s['voxel_size']:g} m"
             + ("   [INTERRUPTED]" if s.get("interrupted") else "")
             + (f"   [ERROR: {s['error']}]" if s.get("error") else "")]
    if not s["pairs"]:
        lines.append(f"nothing registered ({s['pairs_planned']} pairs planned from {s['source_clouds']} source clouds)")
    elif s["pairs_with_gt"]:
        th = s["thresholds"]
        lines.append(f"registration recall {s['successes']}/{s['pairs_with_gt']} = {pct(s['registration_recall'])}"
                     f"   (RRE < {th['rre_deg']:g} deg and RTE < {th['rte_m']:g} m)")
        if s["rre_deg_median_successful"] is not None:
            lines.append(f"successful pairs: median RRE {s['rre_deg_median_successful']:.3f} deg, "
                         f"median RTE {100 * s['rte_m_median_successful']:.2f} cm")
        n_bad = s["pairs_with_gt"] - s["successes"]
        lines.append(f"failure flag (confidence < lambda {s['lambda']:g}): {s['flagged_failed']} flagged; "
                     f"{pct(s['flagged_among_unsuccessful'])} of {n_bad} unsuccessful, "
                     f"{pct(s['flagged_among_successful'])} of {s['successes']} successful")
    else:
        lines.append(f"no ground truth; {s['flagged_failed']} of {s['pairs']} pairs flagged failed "
                     f"(confidence < lambda {s['lambda']:g})")
    lat = s["latency_ms"]
    if lat["p50"] is not None:
        lines.append(f"latency (registration) p50 {lat['p50']:.0f} ms   p90 {lat['p90']:.0f} ms   "
                     f"max {lat['max']:.0f} ms")
    plots = ", errors.png, confidence.png" if s.get("plots") else ""
    lines.append(f"wrote {s['out']}/pairs.csv, summary.json{plots}")
    return "\n".join(lines)


def _plots(out: Path, st: _Stats, s: dict) -> None:
    """errors.png (RRE/RTE over time) and confidence.png (confidence, λ, failure marks), Agg only."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    t = np.asarray(st.t)
    failed = np.asarray(st.failed, dtype=bool)
    succ = np.asarray(st.success, dtype=np.float64)
    title = f"{Path(s['bag']).name}: {s['pairs']} pairs, {s['evaluator']}"

    fig = Figure(figsize=(9, 5.5), constrained_layout=True)
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 1, sharex=True)
    th = s["thresholds"]
    for ax, vals, limit, label in ((axes[0], np.asarray(st.rre), th["rre_deg"], "RRE (deg)"),
                                   (axes[1], 100 * np.asarray(st.rte), 100 * th["rte_m"], "RTE (cm)")):
        if np.isfinite(vals).any():
            ax.plot(t, vals, color="0.6", lw=0.8, zorder=1)
            fin = np.isfinite(vals)
            for mask, style in ((succ > 0.5, dict(s=14, color="tab:green", label="success")),
                                (fin & ~(succ > 0.5), dict(s=14, color="tab:red", label="no success")),
                                (fin & failed, dict(s=40, marker="x", color="k", label="flagged failed"))):
                if mask.any():
                    ax.scatter(t[mask], vals[mask], zorder=3, **style)
            ax.axhline(limit, ls="--", color="tab:red", lw=0.8)
            ax.set_yscale("symlog", linthresh=max(limit / 10, 1e-3))
            ax.set_ylim(bottom=0)
            ax.legend(loc="best", fontsize=7)
        else:
            ax.text(0.5, 0.5, "no ground truth", ha="center", va="center", transform=ax.transAxes)
        ax.set_ylabel(label)
    axes[0].set_title(title + (f", RR {100 * s['registration_recall']:.1f} %" if s["registration_recall"] is not None
                               else ""))
    axes[1].set_xlabel("source stamp (s from first pair)")
    fig.savefig(out / "errors.png", dpi=110)

    fig = Figure(figsize=(9, 3.5), constrained_layout=True)
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    conf = np.asarray(st.conf)
    if len(conf):
        ax.plot(t, conf, "-o", ms=3, lw=0.8, color="tab:blue", label="confidence")
        unsucc = np.isfinite(succ) & (succ < 0.5)
        for mask, style in ((failed, dict(s=50, marker="x", color="tab:red", label="flagged failed")),
                            (unsucc, dict(s=80, facecolors="none", edgecolors="k", label="no success (GT)"))):
            if mask.any():
                ax.scatter(t[mask], conf[mask], zorder=3, **style)
    ax.axhline(s["lambda"], ls="--", color="tab:red", lw=0.8, label=f"lambda {s['lambda']:g}")
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("source stamp (s from first pair)")
    ax.set_ylabel("confidence")
    ax.set_title(title)
    ax.legend(loc="best", fontsize=7)
    fig.savefig(out / "confidence.png", dpi=110)


def _read_plan(bag: BagReader, source_topic: str, target_topic: Optional[str], gt_topic: Optional[str]):
    """Pass 1: stamp and frame of every cloud (points are not decoded yet), and the pose messages."""
    refs: Dict[str, List[CloudRef]] = {source_topic: []}
    if target_topic:
        refs[target_topic] = []
    poses = []
    for topic, log_ns, msg in bag.messages(list(refs) + ([gt_topic] if gt_topic else [])):
        if topic in refs:
            lst = refs[topic]
            lst.append(CloudRef(len(lst), log_ns, bags.header_stamp_ns(msg, log_ns), msg.header.frame_id))
        else:
            poses.append(msg)
    return refs, poses


HOLD_ENV = "DEEP_PE_REPLAY_HOLD_AFTER_PAIRS"


def _hold(done: int) -> None:
    """Test hook: with DEEP_PE_REPLAY_HOLD_AFTER_PAIRS=N, wait after the N-th pair until interrupted,
    so a test can interrupt a replay mid-run deterministically, however fast the pairs register.
    """
    import os

    want = os.environ.get(HOLD_ENV, "")
    if want.isdigit() and done == int(want):
        while True:
            time.sleep(0.05)


def replay(bag: PathLike, out: PathLike, source_topic: str, target_topic: Optional[str] = None,
           target_mode: str = "previous", keyframe_every: int = 1, min_distance: Optional[float] = None,
           max_dt: Optional[float] = None, gt_topic: Optional[str] = None, gt_poses: Optional[PathLike] = None,
           gt_format: str = "auto", gt_frame: Optional[str] = None, config: Optional[Config] = None,
           limit: Optional[int] = None, progress: Optional[bool] = None, plots: bool = True,
           echo: bool = False) -> dict:
    """Replay ``bag`` into ``out``; returns the summary (also written to ``out/summary.json``).

    Raises ValueError (one line) for unusable input. Ctrl-C stops early: the rows written so far stay,
    the summary and plots of those pairs are written, and the result has ``interrupted: true``.
    ``progress`` None shows a tqdm bar only on a terminal.
    """
    from tqdm import tqdm

    t_start = time.perf_counter()
    cfg = (config or preset("indoor")).validate()
    if target_topic is not None and target_topic == source_topic:
        raise ValueError(f"target-topic: same as source-topic {source_topic} (omit it for single-topic replay)")
    if target_mode not in TARGET_MODES:
        raise ValueError(f"target-mode: unknown {target_mode!r} (use previous or keyframe-every N)")
    if target_mode == "keyframe-every" and keyframe_every < 1:
        raise ValueError(f"target-mode: keyframe-every needs N >= 1, got {keyframe_every}")
    if min_distance is not None and target_topic:
        raise ValueError("min-distance: pairs one topic by distance; it cannot be used with --target-topic")
    if min_distance is not None and not (min_distance > 0):
        raise ValueError(f"min-distance: must be > 0 m, got {min_distance}")
    if gt_topic and gt_poses:
        raise ValueError("ground truth: give --gt-topic or --gt-poses, not both")
    if min_distance is not None and not (gt_topic or gt_poses):
        raise ValueError("min-distance: needs ground truth (--gt-topic or --gt-poses) to measure distances")
    if limit is not None and limit < 1:
        raise ValueError(f"limit: must be >= 1, got {limit}")
    gt_file = bags.load_poses(gt_poses, gt_format, frame=gt_frame or "world") if gt_poses else None
    if isinstance(gt_file, IndexedPoses) and target_topic:
        raise ValueError("gt-poses: KITTI poses are indexed by scan order of one topic; with --target-topic "
                         "use stamped poses (a TUM file or --gt-topic)")

    with BagReader(bag) as reader:
        reader.require(source_topic, [bags.CLOUD_TYPE], "source topic")
        if target_topic:
            reader.require(target_topic, [bags.CLOUD_TYPE], "target topic")
        gt_type = reader.require(gt_topic, bags.POSE_TYPES, "ground-truth topic") if gt_topic else None
        refs, pose_msgs = _read_plan(reader, source_topic, target_topic, gt_topic)
        src_refs = refs[source_topic]
        tgt_refs = refs[target_topic] if target_topic else src_refs
        if not src_refs:
            raise ValueError(f"{bag}: source topic {source_topic} has no messages")
        gt: Union[PoseTrack, IndexedPoses, None] = gt_file
        if gt_topic:
            gt = bags.poses_from_messages((m, gt_type) for m in pose_msgs)
        world = gt_frame or (gt.frame if isinstance(gt, PoseTrack) else "")
        by_index = isinstance(gt, IndexedPoses)
        if by_index and len(gt) < len(src_refs):
            raise ValueError(f"gt-poses: {gt_poses} has {len(gt)} poses but {source_topic} has {len(src_refs)} "
                             "clouds (KITTI rows are one per scan)")
        P_src = _gt_for(src_refs, gt, world, by_index)
        P_tgt = _gt_for(tgt_refs, gt, world, by_index) if target_topic else P_src
        if target_topic:
            pairs, unpaired = plan_two_topic(src_refs, tgt_refs, None if max_dt is None else int(max_dt * 1e9))
            pairing = "nearest stamp"
        else:
            pairs = plan_single(src_refs, target_mode, keyframe_every, min_distance, P_src[:, :3, 3])
            unpaired = 0
            pairing = (f"min-distance {min_distance:g} m" if min_distance is not None else
                       target_mode + (f" {keyframe_every}" if target_mode == "keyframe-every" else ""))
        planned = len(pairs)
        if limit is not None:
            pairs = pairs[:limit]

        out = Path(out)
        if out.exists() and not out.is_dir():
            raise ValueError(f"out: {out} exists and is not a directory")
        out.mkdir(parents=True, exist_ok=True)
        th = thresholds_for(cfg.preset, cfg.voxel_size)
        info = {"bag": str(bag), "out": str(out), "source_topic": source_topic, "target_topic": target_topic,
                "pairing": pairing, "gt": gt_topic or (str(gt_poses) if gt_poses else None),
                "gt_frame": world or None, "config": cfg.preset, "evaluator": cfg.evaluator,
                "voxel_size": cfg.voxel_size, "lambda": cfg.lambda_,
                "thresholds": {"rre_deg": th.rre_deg, "rte_m": th.rte_m},
                "source_clouds": len(src_refs), "target_clouds": len(tgt_refs) if target_topic else None,
                "clouds_without_gt": (int((~np.isfinite(P_src).all(axis=(1, 2))).sum())
                                      + (int((~np.isfinite(P_tgt).all(axis=(1, 2))).sum()) if target_topic else 0))
                if gt is not None else None,
                "pairs_planned": planned, "clouds_unpaired": unpaired, "interrupted": False, "error": None,
                "plots": plots}
        from .pipeline import Pipeline

        pipe = Pipeline(cfg)
        st = _Stats()
        # Reference counts: a decoded cloud is kept until the last pair that needs it has run.
        need: Dict[Tuple[str, int], int] = {}
        for s_i, t_i in pairs:
            for key in (("s", s_i), ("t" if target_topic else "s", t_i)):
                need[key] = need.get(key, 0) + 1
        cache: Dict[Tuple[str, int], Tuple[Optional[np.ndarray], str]] = {}
        t0_ns = src_refs[pairs[0][0]].stamp_ns if pairs else 0
        bar = tqdm(total=len(pairs), desc="replay", unit="pair", disable=(not progress) if progress is not None
                   else None, leave=False)
        next_pair = 0
        error: Optional[str] = None
        with open(out / "pairs.csv", "w", newline="") as fh:
            writer = csv.writer(fh)
            writer.writerow(CSV_FIELDS)
            fh.flush()
            try:
                counters = {source_topic: 0, target_topic: 0}
                topics = [source_topic] + ([target_topic] if target_topic else [])
                for topic, _log, _type, raw in (reader.raw(topics) if pairs else ()):
                    idx = counters[topic]
                    counters[topic] += 1
                    keys = [("s", idx)] if topic == source_topic else []
                    if target_topic and topic == target_topic:
                        keys = [("t", idx)]
                    keys = [k for k in keys if need.get(k, 0) > 0]
                    if not keys:
                        continue
                    cache[keys[0]] = _decode(raw, _type, topic, idx)
                    while next_pair < len(pairs):
                        s_i, t_i = pairs[next_pair]
                        ks, kt = ("s", s_i), ("t" if target_topic else "s", t_i)
                        if ks not in cache or kt not in cache:
                            break
                        row, rec = _register(pipe, cfg, next_pair, src_refs[s_i], tgt_refs[t_i], cache[ks],
                                             cache[kt], P_src[s_i], P_tgt[t_i], t0_ns)
                        writer.writerow(row)
                        fh.flush()
                        st.add(*rec)          # after the row is on disk: summary and CSV always agree
                        bar.update(1)
                        if echo:
                            bar.write(_echo(row))
                        next_pair += 1
                        _hold(next_pair)
                        for k in (ks, kt):
                            need[k] -= 1
                            if need[k] <= 0:
                                cache.pop(k, None)
                    if next_pair >= len(pairs):
                        break
            except KeyboardInterrupt:
                info["interrupted"] = True
            except BagError as exc:
                error = str(exc)
            finally:
                bar.close()
        info["error"] = error
        info["wall_s"] = round(time.perf_counter() - t_start, 2)
        summary = summarize(st, info)
        if plots:
            _plots(out, st, summary)
        (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    if error:
        raise ValueError(error + f" (partial results of {summary['pairs']} pairs in {out})")
    return summary


def _decode(raw, msgtype: str, topic: str, idx: int) -> Tuple[Optional[np.ndarray], str]:
    """(points, "") or (None, why) for one cloud message."""
    try:
        msg = bags.typestore().deserialize_cdr(raw, msgtype)
        return bags.cloud_xyz(msg), ""
    except bags.PointCloudError as exc:
        return None, f"{topic}[{idx}]: {exc}"
    except Exception as exc:
        raise BagError(f"cannot decode {topic} message {idx} ({type(exc).__name__}: {exc})") from None


def _register(pipe, cfg: Config, k: int, sref: CloudRef, tref: CloudRef, s, t, P_s, P_t, t0_ns: int):
    """Register one pair and score it; returns (CSV row, the _Stats.add arguments)."""
    from .structures import Cloud

    (src_pts, src_err), (tgt_pts, tgt_err) = s, t
    T, conf, failed, reason, n_corr, n_cand = np.eye(4), 0.0, True, src_err or tgt_err, 0, 0
    timings: Dict[str, float] = {}
    if not reason:
        try:
            res = pipe.register(Cloud(points=src_pts, frame=sref.frame), Cloud(points=tgt_pts, frame=tref.frame))
        except ValueError as exc:
            reason = str(exc).strip().splitlines()[0] if str(exc).strip() else "cannot register"
        else:
            T, conf = res.transform, confidence_proxy(res)
            failed = bool(res.failed) or conf < cfg.lambda_
            reason = res.reason or (f"confidence {conf:.3f} < lambda {cfg.lambda_:g}" if failed else "")
            n_corr, n_cand, timings = int(res.num_correspondences), int(len(res.candidates)), res.timings_ms
    rre = rte = np.nan
    success: float = np.nan
    if np.isfinite(P_s).all() and np.isfinite(P_t).all():
        T_gt = bags.relative_gt(P_s, P_t)
        rre, rte = (float(v) for v in pose_errors(T, T_gt))
        th = thresholds_for(cfg.preset, cfg.voxel_size)
        success = float(rre < th.rre_deg and rte < th.rte_m)
    rec = ((sref.stamp_ns - t0_ns) * 1e-9, conf, failed, rre, rte, success, dict(timings))

    def num(v, fmt="{:.6g}"):
        return "" if v is None or (isinstance(v, float) and not np.isfinite(v)) else fmt.format(v)

    row = ([k, sref.index, tref.index, format_stamp(sref.stamp_ns), format_stamp(tref.stamp_ns)]
           + [f"{v:.9g}" for v in np.asarray(T, dtype=np.float64).ravel()]
           + [f"{conf:.6f}", int(failed), reason, n_corr, n_cand]
           + [num(timings.get(s_), "{:.2f}") for s_ in STAGES]
           + [num(rre), num(rte), "" if not np.isfinite(success) else int(success)])
    return row, rec


def _echo(row: list) -> str:
    d = dict(zip(CSV_FIELDS, row))
    err = f"  RRE {float(d['rre_deg']):.2f} deg  RTE {100 * float(d['rte_m']):.1f} cm" if d["rre_deg"] != "" else ""
    return (f"pair {d['pair']}: {d['source_index']} -> {d['target_index']}  conf {d['confidence']}  "
            f"failed {d['failed']}{err}")


def read_pairs_csv(path: PathLike) -> List[dict]:
    """Rows of a pairs.csv with numbers parsed; ``T`` is the 4×4 transform, stamps are integer ns."""
    rows = []
    with open(path, newline="") as fh:
        for r in csv.DictReader(fh):
            d: dict = dict(r)
            d["T"] = np.array([float(r[f"t{i}{j}"]) for i in range(4) for j in range(4)]).reshape(4, 4)
            d["source_stamp_ns"] = bags.parse_stamp(r["source_stamp"])
            d["target_stamp_ns"] = bags.parse_stamp(r["target_stamp"])
            for key in ("pair", "source_index", "target_index", "failed", "num_correspondences", "num_candidates"):
                d[key] = int(r[key])
            for key in ["confidence", "rre_deg", "rte_m"] + [f"time_{s}_ms" for s in STAGES]:
                d[key] = float(r[key]) if r[key] != "" else float("nan")
            d["success"] = None if r["success"] == "" else bool(int(r["success"]))
            rows.append(d)
    return rows


# ============================================================================================= CLI
def add_cli_replay(sub) -> None:
    """``deep-pe replay``."""
    p = sub.add_parser("replay", help="replay a rosbag2 bag through the registration",
                       description="Register the clouds of a rosbag2 bag (MCAP or sqlite3) pair by pair and score "
                       "them against ground truth. Writes OUT/pairs.csv, summary.json, errors.png, confidence.png.")
    p.add_argument("bag", nargs="?", help="bag directory (or its .mcap / .db3 file)")
    p.add_argument("--source-topic", required=True, help="PointCloud2 topic of the source clouds")
    p.add_argument("--target-topic", help="PointCloud2 topic of the targets (paired by nearest stamp); "
                   "without it each source is registered against an earlier cloud of its own topic")
    p.add_argument("--target-mode", nargs="+", metavar="MODE", default=None,
                   help="single-topic pairing: 'previous' (default) or 'keyframe-every N'")
    p.add_argument("--min-distance", type=float, help="single topic: KITTI-style pairs at least D metres apart "
                   "(needs ground truth)")
    p.add_argument("--max-dt", type=float, help="two topics: largest stamp difference (s) of a pair (default: any)")
    p.add_argument("--gt-topic", help="ground truth topic: PoseStamped, TransformStamped, Odometry or "
                   "PoseWithCovarianceStamped (pose of the cloud's frame in a world frame)")
    p.add_argument("--gt-poses", help="ground truth file: KITTI (12 numbers a row, scan order) or TUM "
                   "(t x y z qx qy qz qw)")
    p.add_argument("--gt-format", choices=("auto", "kitti", "tum"), default="auto", help="poses file format")
    p.add_argument("--gt-frame", help="world frame of the ground truth; clouds in it sit at identity "
                   "(default: the pose topic's frame_id, 'world' for files)")
    p.add_argument("--config", choices=PRESETS, default="indoor", help="parameter preset (default indoor)")
    p.add_argument("--evaluator", choices=EVALUATORS, help="pose evaluator (default: the preset's)")
    p.add_argument("--voxel-size", type=float, help="voxel size in metres")
    p.add_argument("--lambda", dest="lam", type=float, help="failure threshold on the confidence")
    p.add_argument("--weights", help="Deep-PE weights file")
    p.add_argument("--calibration", help="Deep-PE trust head: auto (default), none (raw network) or a .trust.json")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), help="torch device")
    p.add_argument("--limit", type=int, help="register at most N pairs")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--no-plots", action="store_true", help="skip errors.png and confidence.png")
    p.add_argument("--progress", dest="progress", action="store_true", default=None, help="force the progress bar")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    p.add_argument("--verbose", action="store_true", help="print one line per pair")
    p.set_defaults(func=run_cli_replay)


def _target_mode(values: Optional[List[str]]) -> Tuple[str, int]:
    if not values:
        return "previous", 1
    mode = values[0].replace("_", "-")
    if mode.startswith("keyframe-every="):
        mode, values = "keyframe-every", ["keyframe-every", mode.split("=", 1)[1]]
    if mode == "previous" and len(values) == 1:
        return "previous", 1
    if mode == "keyframe-every" and len(values) == 2:
        try:
            n = int(values[1])
        except ValueError:
            n = 0
        if n >= 1:
            return mode, n
        raise ValueError(f"target-mode: keyframe-every needs a positive integer N, got {values[1]!r}")
    raise ValueError(f"target-mode: expected 'previous' or 'keyframe-every N', got {' '.join(values)!r}")


def run_cli_replay(args) -> int:
    values = list(args.target_mode or [])
    if args.bag is None and values:
        # ``--target-mode keyframe-every 5 BAG``: argparse's "+" swallowed the bag path; take it back.
        n = 2 if values[0].replace("_", "-") == "keyframe-every" else 1
        if len(values) == n + 1:
            args.bag = values.pop()
    mode, every = _target_mode(values)
    if args.bag is None:
        raise ValueError("replay: give the BAG to replay (a rosbag2 directory, .mcap or .db3)")
    if args.target_mode and args.target_topic:
        raise ValueError("target-mode: applies to single-topic replay; with --target-topic pairs are by stamp")
    if args.target_mode and args.min_distance is not None:
        raise ValueError("target-mode: --min-distance picks the targets itself; give one or the other")
    cfg = preset(args.config, voxel_size=args.voxel_size, evaluator=args.evaluator, lambda_=args.lam,
                 weights=args.weights, calibration=args.calibration, device=args.device)
    summary = replay(args.bag, args.out, args.source_topic, target_topic=args.target_topic, target_mode=mode,
                     keyframe_every=every, min_distance=args.min_distance, max_dt=args.max_dt, gt_topic=args.gt_topic,
                     gt_poses=args.gt_poses, gt_format=args.gt_format, gt_frame=args.gt_frame, config=cfg,
                     limit=args.limit, progress=args.progress, plots=not args.no_plots, echo=args.verbose)
    print(format_summary(summary), flush=True)
    return 130 if summary["interrupted"] else 0


def add_cli_make_bag(sub) -> None:
    """``deep-pe make-bag``."""
    p = sub.add_parser("make-bag", help="write a demo rosbag2 bag from the synthetic worlds",
                       description="Write a rosbag2 bag: a cloud sequence along a trajectory through a synthetic "
                       "room (indoor, /points in frame camera) or street (outdoor, frame lidar), with "
                       "geometry_msgs/PoseStamped ground truth on /gt_pose (frame world) and optionally a latched "
                       "fused map on /map_cloud.")
    p.add_argument("out", help="bag directory to create (must not exist)")
    p.add_argument("--storage", choices=bags.STORAGES, default="mcap", help="storage plugin (default mcap)")
    p.add_argument("--kind", choices=("indoor", "outdoor"), default="indoor", help="world (default indoor)")
    p.add_argument("--scans", type=int, default=10, help="clouds in the sequence (default 10)")
    p.add_argument("--seed", type=int, default=0, help="world seed in the test split (default 0)")
    p.add_argument("--rate", type=float, default=2.0, help="scan rate in Hz: stamps are 1/rate apart (default 2)")
    p.add_argument("--map", action="store_true", help="also write a latched fused map on /map_cloud")
    p.add_argument("--topic", default="/points", help="cloud topic (default /points)")
    p.add_argument("--loop", action="store_true", help="a sequence that closes loops, with look-alike places "
                   "(outdoor: a street and back; indoor: rooms and back; --scans is ignored): deep-pe loop-closure")
    p.add_argument("--loop-scale", type=float, default=1.0, help="with --loop: length factor (default 1)")
    p.set_defaults(func=run_cli_make_bag)


def run_cli_make_bag(args) -> int:
    if args.loop:
        from .loop_closure.worlds import run_cli_make_loop_bag

        return run_cli_make_loop_bag(args)
    info = write_demo_bag(args.out, args.storage, args.kind, args.scans, args.seed, args.rate, args.map, args.topic)
    extra = f", latched map on {info['map_topic']} [world]" if info["map_topic"] else ""
    print(f"wrote {info['bag']} ({info['storage']}, {info['bytes'] / 1e6:.2f} MB): {info['scans']} clouds on "
          f"{info['topic']} [{info['frame']}] ({min(info['points'])}-{max(info['points'])} points), "
          f"{len(info['gt_stamps_ns'])} poses on {info['gt_topic']} [world]{extra}")
    return 0
