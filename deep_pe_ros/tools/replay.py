"""Offline rosbag2 replay through the registration pipeline, and demo bags from the synthetic worlds.

``replay`` reads a bag with ``rosbags`` (no ROS runtime), pairs clouds the way a robot would (each scan
against the previous one or a keyframe, KITTI-style pairs at least D metres apart, or two topics by
nearest stamp), registers every pair, and scores it against ground truth from a pose topic or a
KITTI / TUM poses file. Results go to ``pairs.csv`` row by row in pair order (flushed, so an interrupted
run keeps what it did and a rerun resumes after it), ``summary.json`` and two plots; several bags give one
such folder each and ``fleet.json``. Pairs run serially or on Ray workers (``parallel.Engine``); this
process alone writes. ``write_demo_bag`` makes the bags the tests and the README use. Both are ``deep-pe``
subcommands (``replay``, ``make-bag``); see docs/replay.md.
"""

from __future__ import annotations

import csv
import functools
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional, Sequence, Tuple, Union

import numpy as np

from ..config import EVALUATORS, PRESETS, Config, preset
from ..metrics import pose_errors, thresholds_for
from ..structures import verdict
from . import bags, parallel
from .bags import START_NS, BagError, BagReader, IndexedPoses, PoseTrack, format_stamp

TARGET_MODES = ("previous", "keyframe-every")
STAGES = ("features", "matching", "sc2pcr", "evaluation", "refine", "total")
PathLike = Union[str, Path]
EXIT_ERROR = 2                             # a bag that could not be (fully) replayed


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
    eng = s.get("engine") or {}
    if eng.get("engine") == "ray":
        lines.append(f"ran on Ray: {eng['workers']} worker(s) on {eng['nodes']} node(s)"
                     + (f", {eng['retries']} pair(s) retried after a worker died" if eng.get("retries") else ""))
    if s.get("resumed_pairs"):
        lines.append(f"resumed: {s['resumed_pairs']} pairs kept from the earlier run into this folder")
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
    """Test hook: with DEEP_PE_REPLAY_HOLD_AFTER_PAIRS=N, wait after the N-th row this run writes (counted
    over every bag of a fleet, so exactly N rows are on disk, whichever bag's pair came back first) until
    interrupted: a test can interrupt a replay mid-run deterministically, however fast the pairs register.
    """
    import os

    want = os.environ.get(HOLD_ENV, "")
    if want.isdigit() and done == int(want):
        while True:
            time.sleep(0.05)


@dataclass
class ReplayPlan:
    """One bag's replay after pass 1: which clouds pair up, their ground truth, and what a rerun reuses."""

    bag: Path
    out: Path
    source_topic: str
    target_topic: Optional[str]
    pairs: List[Tuple[int, int]]
    src_refs: List[CloudRef]
    tgt_refs: List[CloudRef]
    P_src: np.ndarray
    P_tgt: np.ndarray
    info: dict
    cfg: Config
    plots: bool = True
    reused: List[List[str]] = field(default_factory=list)   # pairs.csv rows of an interrupted run, kept

    @property
    def t0_ns(self) -> int:
        return self.src_refs[self.pairs[0][0]].stamp_ns if self.pairs else 0


def _signature(d: dict) -> str:
    import hashlib

    return hashlib.sha1(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:12]


def _reusable_rows(out: Path, signature: str, pairs: List[Tuple[int, int]]) -> List[List[str]]:
    """Rows of out/pairs.csv that a rerun with the same options keeps: the written prefix of its pairs."""
    try:
        old = json.loads((out / "summary.json").read_text())
        with open(out / "pairs.csv", newline="") as fh:
            rows = list(csv.reader(fh))
    except (OSError, ValueError):
        return []
    if old.get("signature") != signature or not rows or tuple(rows[0]) != tuple(CSV_FIELDS):
        return []
    keep = []
    for k, row in enumerate(rows[1:]):
        if (k >= len(pairs) or len(row) != len(CSV_FIELDS)
                or (row[0], row[1], row[2]) != (str(k), str(pairs[k][0]), str(pairs[k][1]))):
            break
        keep.append(row)
    return keep


def plan_replay(bag: PathLike, out: PathLike, source_topic: str, target_topic: Optional[str] = None,
                target_mode: str = "previous", keyframe_every: int = 1, min_distance: Optional[float] = None,
                max_dt: Optional[float] = None, gt_topic: Optional[str] = None, gt_poses: Optional[PathLike] = None,
                gt_format: str = "auto", gt_frame: Optional[str] = None, config: Optional[Config] = None,
                limit: Optional[int] = None, plots: bool = True, resume: bool = True) -> ReplayPlan:
    """Check the options and read the bag's plan (pass 1); ValueError (one line) for unusable input.

    ``resume``: rows of an earlier, interrupted run into the same ``out`` with the same options are kept.
    """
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
    # What the rows depend on (not the output options, not --limit: a longer run extends a shorter one).
    info["signature"] = _signature({k: info[k] for k in ("bag", "source_topic", "target_topic", "pairing", "gt",
                                                         "gt_frame")}
                                   | {"max_dt": max_dt, "config": cfg.to_dict()})
    plan = ReplayPlan(Path(bag), out, source_topic, target_topic, pairs, src_refs, tgt_refs, P_src, P_tgt, info,
                      cfg, plots)
    if resume:
        plan.reused = _reusable_rows(out, info["signature"], pairs)
    return plan


def _jobs(plan: ReplayPlan, tag: str) -> Iterator[Tuple[str, tuple]]:
    """Pass 2: (key, job) for every pair not yet done, in pair order, as soon as both clouds are decoded.

    A decoded cloud is kept until the last pair that needs it has been handed out.
    """
    start = len(plan.reused)
    two = bool(plan.target_topic)
    need: Dict[Tuple[str, int], int] = {}
    for s_i, t_i in plan.pairs[start:]:
        for key in (("s", s_i), ("t" if two else "s", t_i)):
            need[key] = need.get(key, 0) + 1
    if not need:
        return
    cache: Dict[Tuple[str, int], Tuple[Optional[np.ndarray], str]] = {}
    k = start
    with BagReader(plan.bag) as reader:
        counters = {plan.source_topic: 0, plan.target_topic: 0}
        topics = [plan.source_topic] + ([plan.target_topic] if two else [])
        for topic, _log, msgtype, raw in reader.raw(topics):
            idx = counters[topic]
            counters[topic] += 1
            key = ("t", idx) if two and topic == plan.target_topic else ("s", idx)
            if need.get(key, 0) <= 0:
                continue
            cache[key] = _decode(raw, msgtype, topic, idx)
            while k < len(plan.pairs):
                s_i, t_i = plan.pairs[k]
                ks, kt = ("s", s_i), ("t" if two else "s", t_i)
                if ks not in cache or kt not in cache:
                    break
                yield f"{tag}#{k}", (k, plan.src_refs[s_i], plan.tgt_refs[t_i], cache[ks], cache[kt],
                                     plan.P_src[s_i], plan.P_tgt[t_i])
                k += 1
                for c in (ks, kt):
                    need[c] -= 1
                    if need[c] <= 0:
                        cache.pop(c, None)
            if k >= len(plan.pairs):
                return


def _make_pipeline(cfg: Config):
    from ..pipeline import Pipeline

    return Pipeline(cfg)


def _replay_task(pipe, job: tuple) -> list:
    """One pair on a worker: the pairs.csv row."""
    return _register(pipe, pipe.config, *job)


@dataclass
class _Output:
    """What the bags of one run share: the progress bar, the echo switch and the count of rows written."""

    bar: Any
    echo: bool
    rows: int = 0


class _BagRun:
    """The driver's side of one bag: writes pairs.csv in pair order as rows arrive, then the summary."""

    def __init__(self, plan: ReplayPlan, output: _Output):
        self.plan, self.output = plan, output
        self.st = _Stats()
        self.waiting: Dict[int, list] = {}
        self.next = 0
        self.submitted = 0
        self.jobs_done = False       # pass 2 handed out every job it will
        self.error: Optional[str] = None
        self.summary: Optional[dict] = None
        self.fh = None

    def start(self) -> None:
        """Open pairs.csv when pass 2 reaches the bag (a fleet keeps few files open), rows kept first."""
        if self.fh is None:
            self.t_start = time.perf_counter()
            self.plan.out.mkdir(parents=True, exist_ok=True)
            self.fh = open(self.plan.out / "pairs.csv", "w", newline="")
            self.writer = csv.writer(self.fh)
            self.writer.writerow(CSV_FIELDS)
            for row in self.plan.reused:
                self._write(row, hold=False)
            self.fh.flush()

    def _write(self, row: list, hold: bool = True) -> None:
        self.writer.writerow(row)
        self.fh.flush()
        self.st.add(*_row_stats(row, self.plan.t0_ns))   # from the text on disk: summary and CSV agree
        self.next += 1
        if hold:
            out = self.output
            out.rows += 1
            out.bar.update(1)
            if out.echo:
                out.bar.write(_echo(row))
            _hold(out.rows)

    def add(self, k: int, row: list) -> None:
        self.waiting[k] = row
        while self.next in self.waiting:
            self._write(self.waiting.pop(self.next))

    @property
    def complete(self) -> bool:
        return self.jobs_done and self.next >= len(self.plan.reused) + self.submitted

    def finish(self, interrupted: bool = False, engine: Optional[dict] = None) -> dict:
        if self.summary is None:
            self.start()
            self.fh.close()
            info = dict(self.plan.info, interrupted=interrupted, error=self.error,
                        resumed_pairs=len(self.plan.reused), engine=engine,
                        wall_s=round(time.perf_counter() - self.t_start, 2))
            self.summary = summarize(self.st, info)
            if self.plan.plots:
                _plots(self.plan.out, self.st, self.summary)
            (self.plan.out / "summary.json").write_text(json.dumps(self.summary, indent=1) + "\n")
        return self.summary


def _row_stats(row: list, t0_ns: int) -> tuple:
    """The _Stats.add arguments of a pairs.csv row, parsed from its text."""
    d = dict(zip(CSV_FIELDS, (str(v) for v in row)))

    def f(key):
        return float(d[key]) if d[key] != "" else float("nan")

    timings = {s: float(d[f"time_{s}_ms"]) for s in STAGES if d[f"time_{s}_ms"] != ""}
    return ((bags.parse_stamp(d["source_stamp"]) - t0_ns) * 1e-9, f("confidence"), bool(int(d["failed"])),
            f("rre_deg"), f("rte_m"), f("success"), timings)


def run_replays(plans: Sequence[ReplayPlan], engine=None, progress: Optional[bool] = None,
                echo: bool = False) -> List[dict]:
    """Register every planned pair of every bag (serially, or on ``engine``'s Ray workers); one summary a bag.

    Rows are written by this process only, each bag's in pair order, so pairs.csv is the same whichever
    engine ran it and an interrupted run keeps a prefix that a rerun resumes from. Ctrl-C stops early: the
    rows written so far stay and every unfinished bag gets its summary with ``interrupted: true``. A bag
    that turns out corrupt in pass 2 keeps its rows and gets ``error``; the other bags go on.
    """
    from tqdm import tqdm

    from .parallel import Engine, TaskError

    if len({json.dumps(p.cfg.to_dict(), sort_keys=True) for p in plans}) > 1:
        raise ValueError("replay: the bags of one run share one configuration")
    if engine is None:
        engine = Engine(functools.partial(_make_pipeline, plans[0].cfg if plans else None), _replay_task)
    total = sum(len(p.pairs) for p in plans)
    bar = tqdm(total=total, initial=sum(len(p.reused) for p in plans), desc="replay", unit="pair",
               disable=(not progress) if progress is not None else None, leave=False)
    output = _Output(bar, echo)
    runs: List[_BagRun] = []

    def jobs():
        for i, run in enumerate(runs):
            run.start()
            try:
                for key, job in _jobs(run.plan, str(i)):
                    run.submitted += 1
                    yield key, job
            except BagError as exc:
                run.error = str(exc)
            run.jobs_done = True

    interrupted = False
    try:
        with engine:
            runs += [_BagRun(p, output) for p in plans]   # after the engine started: nothing touched before
            for key, row in engine.imap(jobs()):
                i, k = (int(v) for v in key.split("#"))
                run = runs[i]
                run.add(k, _error_row(run.plan, k, row.message) if isinstance(row, TaskError) else row)
                for r in runs:
                    if r.complete:
                        r.finish(engine=engine.info())
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
        if len(runs) < len(plans) and interrupted:
            runs = [_BagRun(p, output) for p in plans]
        summaries = [r.finish(interrupted=interrupted or not r.complete, engine=engine.info()) for r in runs]
    return summaries


def _error_row(plan: ReplayPlan, k: int, message: str) -> list:
    """The row of a pair whose registration raised: failed, identity, the error as its reason."""
    s_i, t_i = plan.pairs[k]
    return _register(None, plan.cfg, k, plan.src_refs[s_i], plan.tgt_refs[t_i], (None, f"error: {message}"),
                     (None, ""), plan.P_src[s_i], plan.P_tgt[t_i])


def replay(bag: PathLike, out: PathLike, source_topic: str, target_topic: Optional[str] = None,
           target_mode: str = "previous", keyframe_every: int = 1, min_distance: Optional[float] = None,
           max_dt: Optional[float] = None, gt_topic: Optional[str] = None, gt_poses: Optional[PathLike] = None,
           gt_format: str = "auto", gt_frame: Optional[str] = None, config: Optional[Config] = None,
           limit: Optional[int] = None, progress: Optional[bool] = None, plots: bool = True,
           echo: bool = False, engine=None) -> dict:
    """Replay ``bag`` into ``out``; returns the summary (also written to ``out/summary.json``).

    Raises ValueError (one line) for unusable input. Ctrl-C stops early: the rows written so far stay,
    the summary and plots of those pairs are written, and the result has ``interrupted: true``; a rerun
    with the same options resumes after them. ``progress`` None shows a tqdm bar only on a terminal.
    """
    plan = plan_replay(bag, out, source_topic, target_topic, target_mode, keyframe_every, min_distance, max_dt,
                       gt_topic, gt_poses, gt_format, gt_frame, config, limit, plots)
    (summary,) = run_replays([plan], engine, progress, echo)
    if summary["error"]:
        raise ValueError(summary["error"] + f" (partial results of {summary['pairs']} pairs in {out})")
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


def _register(pipe, cfg: Config, k: int, sref: CloudRef, tref: CloudRef, s, t, P_s, P_t) -> list:
    """Register one pair and score it; returns its pairs.csv row."""
    from ..structures import Cloud

    (src_pts, src_err), (tgt_pts, tgt_err) = s, t
    T, conf, failed, reason, n_corr, n_cand = np.eye(4), 0.0, True, src_err or tgt_err, 0, 0
    timings: Dict[str, float] = {}
    if not reason:
        try:
            res = pipe.register(Cloud(points=src_pts, frame=sref.frame), Cloud(points=tgt_pts, frame=tref.frame))
        except ValueError as exc:
            reason = str(exc).strip().splitlines()[0] if str(exc).strip() else "cannot register"
        else:
            T = res.transform
            conf, failed, reason = verdict(res, cfg.lambda_)
            n_corr, n_cand, timings = int(res.num_correspondences), int(len(res.candidates)), res.timings_ms
    rre = rte = np.nan
    success: float = np.nan
    if np.isfinite(P_s).all() and np.isfinite(P_t).all():
        T_gt = bags.relative_gt(P_s, P_t)
        rre, rte = (float(v) for v in pose_errors(T, T_gt))
        th = thresholds_for(cfg.preset, cfg.voxel_size)
        success = float(rre < th.rre_deg and rte < th.rte_m)
    def num(v, fmt="{:.6g}"):
        return "" if v is None or (isinstance(v, float) and not np.isfinite(v)) else fmt.format(v)

    row = ([k, sref.index, tref.index, format_stamp(sref.stamp_ns), format_stamp(tref.stamp_ns)]
           + [f"{v:.9g}" for v in np.asarray(T, dtype=np.float64).ravel()]
           + [f"{conf:.6f}", int(failed), reason, n_corr, n_cand]
           + [num(timings.get(s_), "{:.2f}") for s_ in STAGES]
           + [num(rre), num(rte), "" if not np.isfinite(success) else int(success)])
    return row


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
    p = sub.add_parser("replay", help="replay rosbag2 bags through the registration",
                       description="Register the clouds of a rosbag2 bag (MCAP or sqlite3) pair by pair and score "
                       "them against ground truth. Writes OUT/pairs.csv, summary.json, errors.png, confidence.png; "
                       "with several bags (or a folder of bags) one such folder per bag, OUT/BAG/, and OUT/fleet.json. "
                       "A rerun with the same options resumes after the pairs already written.")
    p.add_argument("bag", nargs="*", help="bag directories (or .mcap / .db3 files), or folders holding bags")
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
    parallel.add_cli_args(p)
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


def find_bags(paths: Sequence[PathLike]) -> List[Path]:
    """The bags named: a bag directory (metadata.yaml) or file (.mcap, .db3) as is; a folder of bags expands
    to the bags directly inside it, sorted. Anything else is kept, for the reader to reject in one line.
    """
    found: List[Path] = []
    for p in map(Path, paths):
        if p.is_dir() and not (p / "metadata.yaml").exists():
            inside = sorted(c for c in p.iterdir() if (c.is_dir() and (c / "metadata.yaml").exists())
                            or (c.is_file() and c.suffix in (".mcap", ".db3")))
            if inside:
                found += inside
                continue
        found.append(p)
    return found


def _fleet_outs(out: Path, bag_paths: List[Path]) -> List[Path]:
    """OUT/NAME per bag (the bag's directory name or file stem; -2, -3 … where names repeat)."""
    outs, seen = [], {}
    for b in bag_paths:
        name = b.stem if b.is_file() else b.name
        seen[name] = seen.get(name, 0) + 1
        outs.append(out / (name if seen[name] == 1 else f"{name}-{seen[name]}"))
    return outs


def fleet_summary(summaries: List[dict]) -> dict:
    """Totals over the bags of one run (registration recall over every pair with ground truth)."""
    with_gt = sum(s["pairs_with_gt"] for s in summaries)
    ok = sum(s["successes"] for s in summaries)
    return {"bags": len(summaries), "pairs": sum(s["pairs"] for s in summaries), "pairs_with_gt": with_gt,
            "successes": ok, "registration_recall": round(ok / with_gt, 4) if with_gt else None,
            "flagged_failed": sum(s["flagged_failed"] for s in summaries),
            "bags_with_error": [s["bag"] for s in summaries if s.get("error")],
            "interrupted": any(s.get("interrupted") for s in summaries),
            "engine": summaries[0].get("engine") if summaries else None,
            "per_bag": [{k: s.get(k) for k in ("bag", "out", "pairs", "successes", "pairs_with_gt",
                                                "registration_recall", "flagged_failed", "interrupted", "error")}
                        for s in summaries]}


def run_cli_replay(args) -> int:
    parallel.check_args(args)
    values = list(args.target_mode or [])
    if not args.bag and values:
        # ``--target-mode keyframe-every 5 BAG``: argparse's "+" swallowed the bag path; take it back.
        n = 2 if values[0].replace("_", "-") == "keyframe-every" else 1
        if len(values) > n:
            args.bag = values[n:]
            del values[n:]
    mode, every = _target_mode(values)
    if not args.bag:
        raise ValueError("replay: give the BAG to replay (a rosbag2 directory, .mcap or .db3, or a folder of bags)")
    if args.target_mode and args.target_topic:
        raise ValueError("target-mode: applies to single-topic replay; with --target-topic pairs are by stamp")
    if args.target_mode and args.min_distance is not None:
        raise ValueError("target-mode: --min-distance picks the targets itself; give one or the other")
    cfg = preset(args.config, voxel_size=args.voxel_size, evaluator=args.evaluator, lambda_=args.lam,
                 weights=args.weights, calibration=args.calibration, device=args.device)
    bag_paths = find_bags(args.bag)
    fleet = len(bag_paths) > 1 or len(args.bag) > 1
    outs = _fleet_outs(Path(args.out), bag_paths) if fleet else [Path(args.out)]
    plans, failed = [], []
    for bag, out in zip(bag_paths, outs):
        try:
            plans.append(plan_replay(bag, out, args.source_topic, target_topic=args.target_topic,
                                     target_mode=mode, keyframe_every=every, min_distance=args.min_distance,
                                     max_dt=args.max_dt, gt_topic=args.gt_topic, gt_poses=args.gt_poses,
                                     gt_format=args.gt_format, gt_frame=args.gt_frame, config=cfg, limit=args.limit,
                                     plots=not args.no_plots))
        except ValueError as exc:
            if not fleet:
                raise
            failed.append({"bag": str(bag), "out": str(out), "pairs": 0, "successes": 0, "pairs_with_gt": 0,
                           "flagged_failed": 0, "error": str(exc).splitlines()[0]})
            print(f"replay: skipping {bag}: {failed[-1]['error']}", file=sys.stderr, flush=True)
    engine = parallel.engine_from_args(args, functools.partial(_make_pipeline, cfg), _replay_task)
    summaries = run_replays(plans, engine, progress=args.progress, echo=args.verbose) if plans else []
    for s in summaries:
        print(format_summary(s), flush=True)
    if fleet:
        total = fleet_summary(summaries + failed)
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / "fleet.json").write_text(json.dumps(total, indent=1) + "\n")
        rr = "n/a" if total["registration_recall"] is None else f"{100 * total['registration_recall']:.1f} %"
        print(f"fleet: {total['bags']} bags, {total['pairs']} pairs, registration recall {total['successes']}/"
              f"{total['pairs_with_gt']} = {rr}, {total['flagged_failed']} flagged failed"
              + (f", {len(total['bags_with_error'])} bag(s) with errors" if total["bags_with_error"] else "")
              + f"; wrote {args.out}/fleet.json", flush=True)
    elif summaries and summaries[0]["error"]:
        s = summaries[0]
        raise ValueError(s["error"] + f" (partial results of {s['pairs']} pairs in {args.out})")
    if any(s.get("interrupted") for s in summaries):
        return 130
    return EXIT_ERROR if failed or any(s.get("error") for s in summaries) else 0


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
    p.add_argument("--revisit-m", metavar="LO,HI", help="with --loop --kind outdoor: loop candidates pair a "
                   "keyframe of the way back with one of the way out LO-HI metres away (e.g. 10,25)")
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
