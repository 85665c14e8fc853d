"""``deep-pe loop-closure``: does the map get better or worse when a verifier's answers are used?

For each bag: KISS-ICP odometry on the scans → keyframes (a scan, or a submap of consecutive scans fused
with the odometry) → loop candidates the way SLAM systems propose them (the nearest keyframe within a
radius in the *odometry* estimate and at least N keyframes back, plus the look-alike pairs a place
recogniser would retrieve, from the bag's ``/loop_world``) → every verification policy decides accept /
reject and gives the loop pose → a GTSAM pose graph per policy → loop precision / recall against ground
truth and APE / RPE with ``evo``.

A candidate is **true** when the ground-truth overlap of its two keyframe clouds is at least
``TRUE_OVERLAP``; an accepted loop is **correct** when its pose is within the benchmark's success rule of
the ground-truth relative pose (indoor 15° / 0.3 m, outdoor 5° / 0.6 m) and **wrong** otherwise.
Precision = correct / accepted, recall = accepted true candidates with a correct pose / true candidates.

kiss_icp, gtsam, evo, open3d and torch are imported inside the functions that need them.
"""

from __future__ import annotations

import csv
import json
import signal
import sys
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from ...metrics import pose_errors, thresholds_for
from .. import bags
from ..bags import BagError, BagReader
from .policies import POLICIES, ROBUST

PathLike = Union[str, Path]
TRUE_OVERLAP = 0.3
CAUCHY_K = 3.0          # Cauchy kernel width in whitened units (about the 95 % chi2 radius of 6 dof)
CHI2_6_99 = 16.81       # a robust back end "kept" a loop whose whitened squared residual stays below this
CANDIDATE_FIELDS = (["candidate", "source_kf", "target_kf", "source_scan", "target_scan", "origin", "label",
                     "overlap", "gt_distance_m", "guess_rre_deg", "guess_rte_m",
                     "icp_fitness", "icp_rmse", "icp_rre_deg", "icp_rte_m",
                     "confidence", "failed", "reason", "violation", "hypothesis_confidence", "inliers",
                     "correspondences", "reg_rre_deg", "reg_rte_m", "agrees", "time_ms"]
                    + [f"reg_t{i}{j}" for i in range(4) for j in range(4)]
                    + [f"icp_t{i}{j}" for i in range(4) for j in range(4)]
                    + ["fine_rre_deg", "fine_rte_m"] + [f"fine_t{i}{j}" for i in range(4) for j in range(4)]
                    # the registration's Result.covariance (ROS order x y z rot-x rot-y rot-z, covariance.py)
                    + [f"reg_cov{i}{j}" for i in range(6) for j in range(6)])


# ============================================================================================= settings
@dataclass
class Settings:
    """Everything that shapes one run; defaults per data kind (``for_kind``)."""

    kind: str = "outdoor"
    keyframe_every: int = 3
    submap: int = 1
    radius: float = 8.0              # loop search radius in the odometry estimate (m)
    min_gap: int = 10                # keyframes between a loop's two ends, at least
    alias_radius: float = 4.0        # how close a look-alike keyframe must be to the twin place (m)
    agree_deg: float = 20.0          # a registration agrees with the guess within these
    agree_m: float = 8.0
    icp_fitness: float = 0.3         # ICP gate (overridden by the calibration fit)
    icp_rmse: float = 0.45
    min_inliers: int = 30            # inlier gate
    odom_sigma: Tuple[float, float] = (0.2, 0.05)     # deg, m per odometry edge
    loop_sigma: Tuple[float, float] = (1.0, 0.2)      # deg, m per loop (the fixed-noise graph)
    loop_floor: Tuple[float, float] = (0.1, 0.1)      # deg, voxels: least sigma of a covariance-weighted loop
    loop_cov_scale: float = 1.0      # covariance inflation, fitted on the calibration bags (fit_gates)
    kiss_max_range: float = 80.0
    kiss_min_range: float = 2.5
    kiss_voxel: float = 0.8
    kiss_initial_threshold: float = 2.0   # KISS-ICP's defaults (for LiDAR); indoor: a depth camera's scale
    kiss_min_motion: float = 0.1
    submap_icp_voxel: float = 0.0    # > 0: keyframe submaps refined by ICP at this voxel (make_keyframes)
    alias_noise: Tuple[float, float] = (1.0, 0.3)     # deg, m of the place recogniser's alignment
    loop_lambda: Optional[float] = None  # deep_pe_fit's λ (fitted on calibration bags; None: the config's λ)

    @staticmethod
    def for_kind(kind: str, **over) -> "Settings":
        if kind == "indoor":
            s = Settings(kind="indoor", keyframe_every=25, submap=25, radius=2.5, min_gap=6, alias_radius=1.0,
                         agree_deg=20.0, agree_m=2.5, icp_fitness=0.3, icp_rmse=0.05, min_inliers=30,
                         odom_sigma=(1.0, 0.03), loop_sigma=(1.0, 0.05), kiss_max_range=4.5, kiss_min_range=0.3,
                         kiss_voxel=0.1, kiss_initial_threshold=0.15, kiss_min_motion=0.01, alias_noise=(2.0, 0.1),
                         submap_icp_voxel=0.025)
        else:
            s = Settings()
        for k, v in over.items():
            if v is not None:
                setattr(s, k, v)
        return s


# ============================================================================================= data
@dataclass
class Sequence_:
    """What a bag gives: scans, stamps, ground truth, and the world's facts (aliases, sensor)."""

    name: str
    clouds: List[np.ndarray]
    stamps_ns: np.ndarray
    gt: np.ndarray                      # (N, 4, 4), NaN where unknown
    frame: str
    world: dict


def read_sequence(bag: PathLike, topic: str = "/points", gt_topic: str = "/gt_pose",
                  world_topic: str = "/loop_world", progress: Optional[bool] = None) -> Sequence_:
    """Every cloud of ``topic`` and its ground-truth pose; BagError (one line) for a bad bag or topic."""
    from tqdm import tqdm

    from ...ros.pointcloud2 import PointCloudError

    bag = Path(bag)
    with BagReader(bag) as r:
        r.require(topic, (bags.CLOUD_TYPE,), "cloud topic")
        gt_type = r.require(gt_topic, bags.POSE_TYPES, "ground-truth topic")
        world = {}
        if world_topic in r.topics:
            for _, _, msg in r.messages([world_topic]):
                try:
                    world = json.loads(msg.data)
                except ValueError:
                    raise BagError(f"{bag}: {world_topic} is not JSON") from None
        n = r.count(topic)
        clouds, stamps, frame = [], [], ""
        poses = []
        bar = tqdm(total=n, desc=f"read {bag.name}", unit="scan", disable=_no_bar(progress), leave=False)
        for t, log_ns, msg in r.messages([topic, gt_topic]):
            if t == gt_topic:
                poses.append((msg, gt_type))
                continue
            try:
                clouds.append(bags.cloud_xyz(msg).astype(np.float64))
            except PointCloudError as exc:
                raise BagError(f"{bag}: cloud {len(clouds)} on {topic} is unusable ({exc})") from None
            stamps.append(bags.header_stamp_ns(msg, log_ns))
            frame = msg.header.frame_id
            bar.update()
        bar.close()
    if len(clouds) < 3:
        raise BagError(f"{bag}: {topic} has {len(clouds)} clouds; a loop experiment needs a sequence")
    if not poses:
        raise BagError(f"{bag}: ground-truth topic {gt_topic} has no messages")
    track = bags.poses_from_messages(poses)
    st = np.asarray(stamps, np.int64)
    gt = track.at(st)
    if not np.isfinite(gt).all():
        raise BagError(f"{bag}: ground truth on {gt_topic} does not cover every scan of {topic}")
    return Sequence_(bag.name, clouds, st, gt, frame, world)


def _no_bar(progress: Optional[bool]) -> bool:
    return not (sys.stderr.isatty() if progress is None else progress)


# ============================================================================================= odometry
def kiss_odometry(clouds: Sequence[np.ndarray], s: Settings, progress: Optional[bool] = None) -> np.ndarray:
    """KISS-ICP poses of every scan (scan 0 at identity); xyz-only clouds, so no deskewing."""
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP
    from tqdm import tqdm

    cfg = KISSConfig()
    cfg.data.max_range, cfg.data.min_range, cfg.data.deskew = s.kiss_max_range, s.kiss_min_range, False
    cfg.mapping.voxel_size = s.kiss_voxel
    cfg.adaptive_threshold.initial_threshold = s.kiss_initial_threshold
    cfg.adaptive_threshold.min_motion_th = s.kiss_min_motion
    cfg.registration.max_num_threads = 1
    odo = KissICP(cfg)
    out = np.empty((len(clouds), 4, 4))
    empty = np.zeros(0)
    for i, c in enumerate(tqdm(clouds, desc="KISS-ICP odometry", unit="scan", disable=_no_bar(progress),
                               leave=False)):
        odo.register_frame(np.ascontiguousarray(c, dtype=np.float64), empty)
        out[i] = odo.last_pose
    return out


# ============================================================================================= keyframes
@dataclass
class Keyframe:
    index: int                 # keyframe number
    scan: int                  # anchor scan
    odom: np.ndarray           # (4, 4) odometry pose of the anchor
    gt: np.ndarray             # (4, 4) ground-truth pose of the anchor
    cloud: np.ndarray          # (N, 3) float32 in the anchor's frame


def make_keyframes(seq: Sequence_, odom: np.ndarray, s: Settings) -> List[Keyframe]:
    """Every ``keyframe_every``-th scan; with ``submap`` > 1 the scans around it fused into one cloud.

    The fused scans are placed by the odometry, then (``submap_icp_voxel`` > 0) each is refined by
    point-to-plane ICP against the part of the submap already built, outward from the anchor, as a
    keyframe-based front end does before it stores a keyframe. KISS-ICP's scan-to-map steps are 0.4-0.9 deg
    off on a narrow depth camera whose gaze sweeps; 20 of them bend a submap by several degrees, and then
    no registration of two submaps can give the anchors' relative pose within 0.3 m.
    """
    from ..data.pairs import voxel_down

    n = len(seq.clouds)
    half = s.submap // 2
    first = half if s.submap > 1 else 0
    out = []
    for k, i in enumerate(range(first, n - (s.submap - 1 - half if s.submap > 1 else 0), s.keyframe_every)):
        if s.submap > 1:
            span = list(range(i - half, i - half + s.submap))
            M = submap_poses(seq.clouds, odom, i, span, s.submap_icp_voxel)
            parts = [seq.clouds[j] @ M[j][:3, :3].T + M[j][:3, 3] for j in span]
            cloud = voxel_down(np.concatenate(parts), 0.02)
            if len(cloud) > 40000:
                cloud = cloud[np.random.default_rng(i).choice(len(cloud), 40000, replace=False)]
        else:
            cloud = seq.clouds[i]
        out.append(Keyframe(k, i, odom[i], seq.gt[i], np.asarray(cloud, dtype=np.float32)))
    return out


def submap_poses(clouds: Sequence[np.ndarray], odom: np.ndarray, anchor: int, span: Sequence[int],
                 voxel: float, max_step: Tuple[float, float] = (10.0, 0.15)) -> Dict[int, np.ndarray]:
    """Pose of every scan of ``span`` in the anchor's frame: odometry, then ICP outward from the anchor.

    Each scan starts where the odometry step from its already placed neighbour puts it and is aligned to
    the scans placed so far (their union, at ``voxel``). A refinement that moves the step by more than
    ``max_step`` (deg, m) is not trusted (a view of one flat wall slides), and the odometry step is kept.
    """
    inv = np.linalg.inv(odom[anchor])
    M = {j: inv @ odom[j] for j in span}
    if voxel <= 0:
        return M
    placed = {anchor: M[anchor]}
    model = _o3d_cloud(clouds[anchor], voxel)
    for side in ([j for j in span if j > anchor], [j for j in reversed(span) if j < anchor]):
        prev = anchor
        for j in side:
            guess = placed[prev] @ (np.linalg.inv(odom[prev]) @ odom[j])
            src = _o3d_cloud(clouds[j], voxel)
            T = _icp(src, model, guess, voxel, (4.0, 2.0, 1.0))
            rre, rte = pose_errors(T, guess)
            placed[j] = T if rre <= max_step[0] and rte <= max_step[1] else guess
            model += src.transform(placed[j])          # normals turn with the points
            model = model.voxel_down_sample(voxel)
            prev = j
    return placed


# ============================================================================================= candidates
@dataclass
class Candidate:
    """A proposed loop: ``source`` (later keyframe) into ``target``; ``guess`` maps source into target."""

    source: int
    target: int
    origin: str                # radius | alias
    guess: np.ndarray
    T_gt: np.ndarray
    overlap: float = 0.0
    label: str = ""            # true | other | aliased


def _rot_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def _perturb(rng: np.random.Generator, deg: float, m: float) -> np.ndarray:
    from ...geometry import rotation_about

    E = np.eye(4)
    E[:3, :3] = rotation_about(rng.normal(size=3), np.deg2rad(deg) * rng.normal())
    E[:3, 3] = rng.normal(0.0, m / np.sqrt(3), 3)
    return E


def propose(kfs: List[Keyframe], world: dict, s: Settings, seed: int = 0) -> List[Candidate]:
    """Radius candidates in the odometry estimate, then the look-alike pairs of the world's aliases.

    A world whose meta names ``revisit_m`` (lo, hi) gets ring candidates instead of radius ones: for a
    keyframe, the earlier keyframe of the opposite pass (heading differs by more than 90 deg in the
    odometry) whose odometry distance is nearest a seeded draw in [lo, hi], if one lies in the ring.
    """
    from .worlds import Alias

    pos = np.stack([k.odom[:3, 3] for k in kfs])
    fwd = np.stack([k.odom[:3, 0] for k in kfs])
    ring = (world.get("meta") or {}).get("revisit_m")
    ring_rng = np.random.default_rng([seed, 1])
    out: List[Candidate] = []
    for i in range(len(kfs)):
        j_max = i - s.min_gap
        if j_max < 0:
            continue
        d = np.linalg.norm(pos[:j_max + 1] - pos[i], axis=1)
        if ring is not None:
            lo, hi = float(ring[0]), float(ring[1])
            ok = (d >= lo) & (d <= hi) & (fwd[:j_max + 1] @ fwd[i] < 0.0)
            target = ring_rng.uniform(lo, hi)
            if not ok.any():
                continue
            j = int(np.argmin(np.where(ok, np.abs(d - target), np.inf)))
        else:
            j = int(np.argmin(d))
        if ring is not None or d[j] <= s.radius:
            guess = np.linalg.inv(kfs[j].odom) @ kfs[i].odom
            out.append(Candidate(i, j, "radius", guess, np.linalg.inv(kfs[j].gt) @ kfs[i].gt))
    rng = np.random.default_rng(seed)
    gpos = np.stack([k.gt[:3, 3] for k in kfs])
    seen = set()
    for a_dict in world.get("aliases", []):
        alias = Alias.from_dict(a_dict)
        x0, y0, x1, y1 = alias.box
        for a in range(len(kfs)):
            p = gpos[a]
            if not (x0 <= p[0] < x1 and y0 <= p[1] < y1):
                continue
            twin = alias.C @ kfs[a].gt
            d = np.linalg.norm(gpos - twin[:3, 3], axis=1)
            ang = np.array([_rot_deg(k.gt[:3, :3].T @ twin[:3, :3]) for k in kfs])
            ok = (np.abs(np.arange(len(kfs)) - a) >= s.min_gap) & (ang <= 60.0)
            if not ok.any():
                continue
            b = int(np.argmin(np.where(ok, d, np.inf)))
            if d[b] > s.alias_radius or (min(a, b), max(a, b)) in seen:
                continue
            seen.add((min(a, b), max(a, b)))
            look = np.linalg.inv(kfs[b].gt) @ alias.C @ kfs[a].gt @ _perturb(rng, *s.alias_noise)  # a → b
            src, tgt = (a, b) if a > b else (b, a)
            guess = look if a > b else np.linalg.inv(look)
            out.append(Candidate(src, tgt, "alias", guess, np.linalg.inv(kfs[tgt].gt) @ kfs[src].gt))
    return out


def label_candidates(cands: List[Candidate], kfs: List[Keyframe], voxel: float) -> None:
    """Ground-truth overlap of each candidate's clouds and its label (true / other / aliased)."""
    from scipy.spatial import cKDTree

    from ..data.pairs import voxel_down

    world = {}

    def cloud_world(k: int):
        if k not in world:
            w = voxel_down(kfs[k].cloud.astype(np.float64), voxel) @ kfs[k].gt[:3, :3].T + kfs[k].gt[:3, 3]
            world[k] = (w, cKDTree(w))
        return world[k]

    for c in cands:
        (a, ta), (b, tb) = cloud_world(c.source), cloud_world(c.target)
        ov = max(float((tb.query(a, distance_upper_bound=1.5 * voxel)[0] < np.inf).mean()),
                 float((ta.query(b, distance_upper_bound=1.5 * voxel)[0] < np.inf).mean()))
        c.overlap = ov
        c.label = "aliased" if c.origin == "alias" else ("true" if ov >= TRUE_OVERLAP else "other")


# ============================================================================================= verification
@dataclass
class Check:
    """Every number the policies decide on, for one candidate (one row of candidates.csv)."""

    icp_T: np.ndarray
    icp_fitness: float
    icp_rmse: float
    reg_T: np.ndarray
    confidence: float
    failed: bool
    reason: str
    violation: Optional[float]
    hypothesis_confidence: float
    inliers: int
    correspondences: int
    agrees: bool
    time_ms: float
    fine_T: Optional[np.ndarray] = None    # ICP from the registration's pose (the loop edge of a verified loop)
    reg_cov: Optional[np.ndarray] = None   # the registration's Result.covariance (6x6, ROS convention)

    @property
    def loop_T(self) -> np.ndarray:
        """The pose a registration-verified loop adds: FPFH + SC2-PCR find the basin, ICP the exact pose."""
        return self.reg_T if self.fine_T is None else self.fine_T


def _o3d_cloud(x: np.ndarray, voxel: float):
    """An Open3D cloud of ``x`` at ``voxel`` with normals (3 voxels, 30 neighbours), for point-to-plane ICP."""
    import open3d as o3d

    p = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(x, dtype=np.float64))).voxel_down_sample(voxel)
    p.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel, max_nn=30))
    return p


def _icp(src, tgt, T: np.ndarray, voxel: float, factors: Sequence[float]) -> np.ndarray:
    """Point-to-plane ICP of two ``_o3d_cloud``s from T, one 30-iteration run per threshold (voxels)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    T = np.asarray(T, dtype=np.float64)
    for f in factors:
        T = reg.registration_icp(src, tgt, f * voxel, T, reg.TransformationEstimationPointToPlane(),
                                 reg.ICPConvergenceCriteria(max_iteration=30)).transformation
    return np.asarray(T)


def icp_from_guess(src: np.ndarray, tgt: np.ndarray, guess: np.ndarray, voxel: float):
    """Open3D point-to-plane ICP from the guess, coarse to fine (6, 3, 1.5 voxels); (T, fitness, rmse)."""
    import open3d as o3d

    s, t = _o3d_cloud(src, voxel), _o3d_cloud(tgt, voxel)
    T = _icp(s, t, guess, voxel, (6.0, 3.0, 1.5))
    ev = o3d.pipelines.registration.evaluate_registration(s, t, 1.5 * voxel, T)
    return T, float(ev.fitness), float(ev.inlier_rmse)


def registration_agrees(k: Check, c: Candidate, s: Settings) -> bool:
    """A registration was made (its ICP refinement exists) and agrees with the guess under ``s``'s bounds."""
    return k.fine_T is not None and agrees_with(k.reg_T, c.guess, s)


def agrees_with(T: np.ndarray, guess: np.ndarray, s: Settings) -> bool:
    rre, rte = pose_errors(T, guess)
    return bool(rre <= s.agree_deg and rte <= s.agree_m)


def check_candidate(pipe, kfs: List[Keyframe], c: Candidate, s: Settings) -> Check:
    """ICP from the guess, and one Deep-PE registration with the guess among its candidates."""
    return check_clouds(pipe, (kfs[c.source].cloud, kfs[c.target].cloud, c, s))


def check_clouds(pipe, item) -> Check:
    """``check_candidate`` on (source cloud, target cloud, candidate, settings): what a Ray worker gets."""
    from ...structures import Cloud

    src, tgt, c, s = item
    t0 = time.perf_counter()
    icp_T, fit, rmse = icp_from_guess(src, tgt, c.guess, pipe.config.voxel_size)
    _, hyp_conf, res = pipe.verify(Cloud(points=src), Cloud(points=tgt), c.guess)
    conf = float(res.confidence) if res.confidence is not None else 0.0
    inliers = int(round(res.inlier_fraction * res.num_correspondences)) if res.best >= 0 else 0
    # Keypoint correspondences put the pose in the right basin but leave a few degrees of error on
    # drifted submaps; the loop edge a pose graph gets is the dense ICP from there (as from the guess).
    fine_T = icp_from_guess(src, tgt, res.transform, pipe.config.voxel_size)[0] if res.best >= 0 else None
    cov = getattr(res, "covariance", None)
    return Check(icp_T, fit, rmse, np.asarray(res.transform), conf, bool(res.failed), res.reason, res.visibility,
                 float(hyp_conf or 0.0), inliers, int(res.num_correspondences),
                 res.best >= 0 and agrees_with(res.transform, c.guess, s), (time.perf_counter() - t0) * 1e3, fine_T,
                 np.array(cov, dtype=np.float64) if cov is not None and res.best >= 0 else None)


def decide(policy: str, c: Candidate, k: Check, s: Settings, lam: float, max_violation: float):
    """(accept, loop pose) of one policy for one candidate (robust back ends: every candidate, ICP pose)."""
    if policy == "odometry":
        return False, None
    if policy == "oracle":
        return c.label == "true", c.T_gt
    if policy in ("accept_all", "robust_cauchy", "gnc"):
        return True, k.icp_T
    if policy == "icp_gate":
        return k.icp_fitness >= s.icp_fitness and k.icp_rmse <= s.icp_rmse, k.icp_T
    if policy == "inlier_gate":
        return registration_agrees(k, c, s) and k.inliers >= s.min_inliers, k.loop_T
    agrees = registration_agrees(k, c, s)        # under this run's (fitted) bounds, not the stored flag
    confident = agrees and k.confidence >= lam
    if policy == "deep_pe":
        return confident, k.loop_T
    fs_ok = k.violation is None or max_violation <= 0 or k.violation <= max_violation
    if policy in ("deep_pe_fs", "deep_pe_cauchy", "deep_pe_gnc"):   # the last two: then a robust graph
        return confident and fs_ok and not k.failed, k.loop_T
    if policy == "deep_pe_fit":                 # λ' ≥ λ, so a failure at λ' > confidence ≥ λ is a gate's
        lam_fit = lam if s.loop_lambda is None else max(lam, s.loop_lambda)
        return agrees and k.confidence >= lam_fit and fs_ok and not k.failed, k.loop_T
    if policy == "deep_pe_guess":
        return k.hypothesis_confidence >= lam, (k.loop_T if agrees else k.icp_T)
    raise ValueError(f"policy: unknown {policy!r}")


# ============================================================================================= pose graph
def loop_covariance(k: Check, T: Optional[np.ndarray], s: Settings, voxel: float) -> Optional[np.ndarray]:
    """The covariance a loop edge of pose ``T`` gets in the covariance-weighted graph, in GTSAM's Pose3 tangent
    convention ([rotation, translation], right perturbation in the source frame): the registration's
    ``Result.covariance`` converted (``covariance.to_right_rot_trans`` at the edge's pose) and floored. None
    (the fixed loop noise) when ``T`` is not the registration's pose (an ICP-from-the-guess or ground-truth
    edge: that covariance belongs to another pose) or the registration has none.

    Scaled by ``s.loop_cov_scale`` (how optimistic the registrations' covariances were on the calibration
    drives, :func:`covariance_scale`), then floored: in every direction at least ``s.loop_floor`` (0.1° and
    0.1 voxel by default), in the metric of those two sigmas (eigenvalues of the whitened covariance raised
    to 1), so an over-confident ICP (its residuals are not independent, covariance.py) cannot pin a loop
    harder than that.
    """
    from ...covariance import to_right_rot_trans

    if k.reg_cov is None or T is None or not (T is k.reg_T or T is k.fine_T):
        return None
    cov = s.loop_cov_scale * to_right_rot_trans(k.reg_cov, T)
    d = np.array([np.deg2rad(s.loop_floor[0])] * 3 + [s.loop_floor[1] * voxel] * 3)
    w, V = np.linalg.eigh(cov / np.outer(d, d))
    out = (V * np.maximum(w, 1.0)) @ V.T * np.outer(d, d)
    return 0.5 * (out + out.T)


def optimize(kfs: List[Keyframe], loops: List[tuple], s: Settings,
             robust: str = "") -> Tuple[np.ndarray, np.ndarray]:
    """GTSAM pose graph: odometry chain + loops (source, target, T source→target); returns (poses, loop weights).

    A loop may carry a fourth element, its covariance in GTSAM's Pose3 tangent convention (``loop_covariance``),
    which then replaces the fixed ``loop_sigma`` noise of that loop (None: the fixed noise).
    ``robust``: "" (Gaussian loops), "cauchy" (Cauchy kernel on loops) or "gnc" (GNC with TLS; odometry
    known inliers). A loop's weight is 1 for Gaussian loops; GNC's own weight; for Cauchy 1 when the
    optimised graph keeps it (whitened squared residual within ``CHI2_6_99``), else 0.
    """
    import gtsam

    def noise(sig):
        deg, m = sig
        return gtsam.noiseModel.Diagonal.Sigmas(np.array([np.deg2rad(deg)] * 3 + [m] * 3))

    graph = gtsam.NonlinearFactorGraph()
    init = gtsam.Values()
    for k in kfs:
        init.insert(k.index, gtsam.Pose3(k.odom))
    graph.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(kfs[0].odom), noise((1e-3, 1e-4))))
    odo = noise(s.odom_sigma)
    for a, b in zip(kfs[:-1], kfs[1:]):
        graph.add(gtsam.BetweenFactorPose3(a.index, b.index, gtsam.Pose3(np.linalg.inv(a.odom) @ b.odom), odo))
    n_fixed = graph.size()
    loop_noise = noise(s.loop_sigma)
    noises = [loop_noise if len(lp) < 4 or lp[3] is None else gtsam.noiseModel.Gaussian.Covariance(
        np.asarray(lp[3], dtype=np.float64)) for lp in loops]
    plain = [gtsam.BetweenFactorPose3(lp[1], lp[0], gtsam.Pose3(lp[2]), nm) for lp, nm in zip(loops, noises)]
    if robust == "cauchy":
        for lp, nm in zip(loops, noises):
            kernel = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(CAUCHY_K), nm)
            graph.add(gtsam.BetweenFactorPose3(lp[1], lp[0], gtsam.Pose3(lp[2]), kernel))
    else:
        for f in plain:
            graph.add(f)
    if robust == "gnc" and loops:
        params = gtsam.GncLMParams(gtsam.LevenbergMarquardtParams())
        params.setLossType(gtsam.GncLossType.TLS)
        params.setKnownInliers(list(range(n_fixed)))
        opt = gtsam.GncLMOptimizer(graph, init, params)
        result = opt.optimize()
        weights = np.asarray(opt.getWeights())[n_fixed:]
    else:
        result = gtsam.LevenbergMarquardtOptimizer(graph, init, gtsam.LevenbergMarquardtParams()).optimize()
        weights = np.ones(len(loops))
        if robust == "cauchy":   # kept: whitened residual consistent with the optimised graph (chi2, 6 dof, 99 %)
            r2 = np.array([2.0 * f.error(result) for f in plain])
            weights = (r2 <= CHI2_6_99).astype(np.float64)
    poses = np.stack([result.atPose3(k.index).matrix() for k in kfs])
    return poses, weights


# ============================================================================================= metrics
def trajectory_errors(est: np.ndarray, gt: np.ndarray, stamps_s: np.ndarray, rpe_delta: int = 1) -> dict:
    """Evo APE (translation, SE(3)-aligned) and RPE (translation, per ``rpe_delta`` keyframes): RMSE in m."""
    from evo.core import metrics
    from evo.core.trajectory import PoseTrajectory3D

    ref = PoseTrajectory3D(poses_se3=list(gt), timestamps=stamps_s)
    tr = PoseTrajectory3D(poses_se3=list(est), timestamps=stamps_s)
    tr.align(ref, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, tr))
    rpe = metrics.RPE(metrics.PoseRelation.translation_part, delta=rpe_delta, delta_unit=metrics.Unit.frames,
                      all_pairs=False)
    rpe.process_data((ref, tr))
    return {"ape_rmse_m": float(ape.get_statistic(metrics.StatisticsType.rmse)),
            "ape_max_m": float(ape.get_statistic(metrics.StatisticsType.max)),
            "rpe_rmse_m": float(rpe.get_statistic(metrics.StatisticsType.rmse)),
            "aligned": np.stack(tr.poses_se3)}


def loop_correct(T: Optional[np.ndarray], c: Candidate, kind: str, voxel: float) -> bool:
    if T is None:
        return False
    th = thresholds_for(kind, voxel)
    rre, rte = pose_errors(T, c.T_gt)
    return bool(rre < th.rre_deg and rte < th.rte_m)


# ============================================================================================= run
@dataclass
class RunResult:
    name: str
    kind: str
    summary: dict
    rows: List[dict] = field(default_factory=list)


def _fmt(v, spec="{:.6g}"):
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return ""
    return spec.format(v)


def _cand_row(i: int, c: Candidate, k: Check, kfs: List[Keyframe]) -> list:
    g_rre, g_rte = pose_errors(c.guess, c.T_gt)
    i_rre, i_rte = pose_errors(k.icp_T, c.T_gt)
    r_rre, r_rte = pose_errors(k.reg_T, c.T_gt)
    return ([i, c.source, c.target, kfs[c.source].scan, kfs[c.target].scan, c.origin, c.label, _fmt(c.overlap),
             _fmt(float(np.linalg.norm(c.T_gt[:3, 3]))), _fmt(g_rre), _fmt(g_rte), _fmt(k.icp_fitness),
             _fmt(k.icp_rmse),
             _fmt(i_rre), _fmt(i_rte), _fmt(k.confidence), int(k.failed), k.reason, _fmt(k.violation),
             _fmt(k.hypothesis_confidence), k.inliers, k.correspondences, _fmt(r_rre), _fmt(r_rte), int(k.agrees),
             _fmt(k.time_ms, "{:.1f}")]
            + [f"{v:.9g}" for v in k.reg_T.ravel()] + [f"{v:.9g}" for v in k.icp_T.ravel()]
            + ([_fmt(v) for v in pose_errors(k.fine_T, c.T_gt)] + [f"{v:.9g}" for v in k.fine_T.ravel()]
               if k.fine_T is not None else [""] * 18)
            + ([f"{v:.9g}" for v in k.reg_cov.ravel()] if k.reg_cov is not None else [""] * 36))


def verifier_identity(cfg, kfs: Sequence[Keyframe] = ()) -> str:
    """Digest of everything a candidate's check depends on: the configuration, the Deep-PE weights file,
    its trust head and the keyframe clouds (a change to how submaps are built changes every check).
    ``--resume`` reuses rows only under the same digest.
    """
    import hashlib

    from ...confidence import resolve_head
    from ...model.weights import weights_path_for

    h = hashlib.sha256(repr(cfg).encode())
    for k in kfs:
        h.update(np.ascontiguousarray(k.cloud).tobytes())
    if cfg.evaluator == "deep_pe":
        w = weights_path_for(cfg)
        h.update(w.read_bytes() if w.exists() else str(w).encode())
        head = resolve_head(cfg.calibration, w, cfg.preset)
        h.update(json.dumps(head.to_dict() if head is not None else None, sort_keys=True).encode())
    if cfg.features != "fpfh":          # matching with the learned descriptor: its weights decide the candidates
        from ...descriptor import weights_path as descriptor_path

        d = descriptor_path(cfg.descriptor_weights)
        h.update(d.read_bytes() if d.exists() else str(d).encode())
    return h.hexdigest()


def reusable_rows(path: Path, cands: List[Candidate], kfs: List[Keyframe]) -> Dict[int, Tuple[Check, list]]:
    """Checks of an earlier run's candidates.csv, by row, where the row is this run's candidate (same keyframes,
    scans, origin and label; odometry and proposals are deterministic, so a rerun on the same bag matches).
    """
    if not path.exists():
        return {}
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    out: Dict[int, Tuple[Check, list]] = {}      # row → (its Check, its text as written, kept verbatim)
    for r in rows:
        try:
            i = int(r["candidate"])
            c = cands[i]
            same = (int(r["source_kf"]), int(r["target_kf"]), int(r["source_scan"]), int(r["target_scan"]),
                    r["origin"], r["label"]) == (c.source, c.target, kfs[c.source].scan, kfs[c.target].scan,
                                                 c.origin, c.label)
            if same:
                out[i] = (check_from_row(r), [r[f] for f in CANDIDATE_FIELDS])
        except (KeyError, ValueError, IndexError, TypeError):
            continue                                  # a torn last row (Ctrl-C) or another run's file
    return out


def check_from_row(r: dict) -> Check:
    """A Check back from a candidates.csv row (so policies can be re-decided without re-registering)."""
    def f(key):
        return float(r[key]) if r[key] != "" else float("nan")

    reg_T = np.array([float(r[f"reg_t{i}{j}"]) for i in range(4) for j in range(4)]).reshape(4, 4)
    fine = [r[f"fine_t{i}{j}"] for i in range(4) for j in range(4)]    # KeyError: a file from before ICP edges
    fine_T = None if "" in fine else np.array([float(v) for v in fine]).reshape(4, 4)
    icp_T = np.array([float(r[f"icp_t{i}{j}"]) for i in range(4) for j in range(4)]).reshape(4, 4)
    cov = [r[f"reg_cov{i}{j}"] for i in range(6) for j in range(6)]    # KeyError: a file from before covariances
    v = r["violation"]
    return Check(icp_T, f("icp_fitness"), f("icp_rmse"), reg_T, f("confidence"), bool(int(r["failed"])), r["reason"],
                 None if v == "" else float(v), f("hypothesis_confidence"), int(r["inliers"]),
                 int(r["correspondences"]), bool(int(r["agrees"])), f("time_ms"), fine_T,
                 None if "" in cov else np.array([float(x) for x in cov]).reshape(6, 6))


def evaluate_policies(kfs: List[Keyframe], cands: List[Candidate], checks: List[Check], s: Settings, lam: float,
                      max_violation: float, voxel: float, policies: Sequence[str] = POLICIES) -> Dict[str, dict]:
    """Pose graph, loop precision / recall and trajectory errors of every policy."""
    gt = np.stack([k.gt for k in kfs])
    stamps = np.arange(len(kfs), dtype=np.float64)
    n_true = sum(c.label == "true" for c in cands[:len(checks)])
    out = {}
    for policy in policies:
        loops, used, covs = [], [], []
        for c, k in zip(cands, checks):
            acc, T = decide(policy, c, k, s, lam, max_violation)
            if acc:
                loops.append((c.source, c.target, T))
                used.append(c)
                covs.append(loop_covariance(k, T, s, voxel))
        robust = ROBUST.get(policy, "")
        poses, w = optimize(kfs, loops, s, robust)
        # The same loops weighted by their registration's covariance (edges without one keep the fixed noise).
        n_cov = sum(cv is not None for cv in covs)
        err_cov = trajectory_errors(optimize(kfs, [lp + (cv,) for lp, cv in zip(loops, covs)], s, robust)[0], gt,
                                    stamps) if n_cov else None
        kept = w > 0.5              # what a robust back end effectively accepted
        correct = [loop_correct(T, c, s.kind, voxel) for (_, _, T), c in zip(loops, used)]
        acc_n = int(kept.sum())
        good = int(sum(ok for ok, k_ in zip(correct, kept) if k_))
        true_found = int(sum(ok and c.label == "true" for ok, k_, c in zip(correct, kept, used) if k_))
        err = trajectory_errors(poses, gt, stamps)
        ec = err_cov or err                      # no covariance-weighted edge: the same graph
        out[policy] = {"accepted": acc_n, "correct": good, "wrong": acc_n - good,
                       "precision": (good / acc_n) if acc_n else None,
                       "recall": (true_found / n_true) if n_true else None,
                       "wrong_aliased": int(sum((not ok) and c.label == "aliased"
                                                for ok, k_, c in zip(correct, kept, used) if k_)),
                       "ape_rmse_m": err["ape_rmse_m"], "ape_max_m": err["ape_max_m"],
                       "rpe_rmse_m": err["rpe_rmse_m"], "cov_edges": n_cov,
                       "ape_rmse_cov_m": ec["ape_rmse_m"], "ape_max_cov_m": ec["ape_max_m"],
                       "rpe_rmse_cov_m": ec["rpe_rmse_m"],
                       "poses": poses, "aligned": err["aligned"],
                       "loops": [(c.source, c.target, ok) for c, ok, k_ in zip(used, correct, kept) if k_]}
    return out


class _Interrupt:
    """SIGINT sets a flag; the candidate loop stops after the one in progress and everything is written."""

    def __init__(self):
        self.hit = False
        self._old = None

    def __enter__(self):
        try:
            self._old = signal.signal(signal.SIGINT, self._handle)
        except ValueError:         # not the main thread
            self._old = None
        return self

    def _handle(self, *_):
        self.hit = True

    def __exit__(self, *exc):
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)


@dataclass
class LoopCandidates:
    """A bag taken as far as its labelled loop candidates: what every verification of them starts from."""

    seq: Sequence_
    kind: str
    settings: Settings
    config: object                       # the registration Config (deep_pe_ros.config)
    keyframes: List[Keyframe]
    candidates: List[Candidate]
    odometry_seconds: float


def loop_candidates(bag: PathLike, topic: str = "/points", gt_topic: str = "/gt_pose",
                    settings: Optional[Settings] = None, config=None, kind: Optional[str] = None,
                    progress: Optional[bool] = None, seed: int = 0) -> LoopCandidates:
    """Read ``bag``, run KISS-ICP odometry, build the keyframe submaps, propose the loop candidates and label
    them against the ground truth (``settings`` / ``config``: the kind's defaults and the bag's sensor when
    left out). Deterministic: the same bag gives the same candidates (``reusable_rows`` relies on it).
    """
    from ...config import preset

    seq = read_sequence(bag, topic, gt_topic, progress=progress)
    kind = kind or seq.world.get("kind") or "outdoor"
    s = settings or Settings.for_kind(kind)
    s.kind = kind
    if seq.world:
        s.keyframe_every = int(seq.world.get("keyframe_every", s.keyframe_every))
        s.submap = int(seq.world.get("submap", s.submap))
    cfg = config if config is not None else preset(kind, **seq.world.get("sensor", {}))
    t0 = time.perf_counter()
    odom = kiss_odometry(seq.clouds, s, progress)
    t_odom = time.perf_counter() - t0
    kfs = make_keyframes(seq, odom, s)
    cands = propose(kfs, seq.world, s, seed)
    label_candidates(cands, kfs, cfg.voxel_size)
    return LoopCandidates(seq, kind, s, cfg, kfs, cands, t_odom)


def run_sequence(bag: PathLike, out: PathLike, topic: str = "/points", gt_topic: str = "/gt_pose",
                 settings: Optional[Settings] = None, config=None, kind: Optional[str] = None,
                 progress: Optional[bool] = None, plots: bool = True, limit: Optional[int] = None,
                 seed: int = 0, interrupt: Optional[_Interrupt] = None, workers: Optional[int] = None,
                 address: Optional[str] = None, resume: bool = False) -> RunResult:
    """The whole experiment on one bag; writes OUT/candidates.csv (row by row), policies.csv, summary.json.

    ``workers`` / ``address``: verify the candidates on Ray (see ``deep_pe_ros.tools.parallel``). ``resume``:
    keep the rows of an existing OUT/candidates.csv that belong to this run's candidates (see
    :func:`reusable_rows`) and were checked by the same verifier (``verifier_identity``, in
    OUT/verifier.txt), and verify only the others, e.g. after Ctrl-C or to re-decide new policies.
    """
    from tqdm import tqdm

    from ...pipeline import Pipeline
    from ..parallel import Engine, TaskError

    out = Path(out)
    lc = loop_candidates(bag, topic, gt_topic, settings, config, kind, progress, seed)
    seq, kind, s, cfg, kfs, cands, t_odom = lc.seq, lc.kind, lc.settings, lc.config, lc.keyframes, lc.candidates, \
        lc.odometry_seconds
    out.mkdir(parents=True, exist_ok=True)
    if limit is not None:
        cands = cands[:limit]
    checks: List[Check] = []
    ident = verifier_identity(cfg, kfs)
    same_verifier = (out / "verifier.txt").exists() and (out / "verifier.txt").read_text().strip() == ident
    prior = reusable_rows(out / "candidates.csv", cands, kfs) if resume and same_verifier else {}
    (out / "verifier.txt").write_text(ident + "\n")
    intr = interrupt or _Interrupt()
    # One task per candidate: serial in this process by default, on Ray workers (each builds its
    # Pipeline once) with ``workers`` / ``address``. Only this process writes, rows in candidate order.
    def items():                             # Ctrl-C stops handing out candidates; checked ones are kept
        for i, c in enumerate(cands):
            if intr.hit:
                return
            if i in prior:
                continue
            yield str(i), (kfs[c.source].cloud, kfs[c.target].cloud, c, s)

    with Engine(partial(Pipeline, cfg), check_clouds, workers=workers, address=address) as eng, \
            open(out / "candidates.csv", "w", newline="") as fh, (intr if interrupt is None else _Null()):
        w = csv.writer(fh)
        w.writerow(CANDIDATE_FIELDS)
        fh.flush()
        done: Dict[int, Check] = {i: k for i, (k, _) in prior.items()}
        bar = tqdm(total=len(cands), initial=len(prior), desc=f"verify {seq.name}", unit="cand",
                   disable=_no_bar(progress), leave=False)

        def write_prefix():                          # the finished prefix, in candidate order
            while len(checks) in done:
                i = len(checks)
                checks.append(done.pop(i))
                w.writerow(prior[i][1] if i in prior else _cand_row(i, cands[i], checks[-1], kfs))
                fh.flush()

        write_prefix()
        for key, k in eng.imap(items()):
            if isinstance(k, TaskError):
                raise RuntimeError(f"candidate {key}: {k.message}")
            done[int(key)] = k
            bar.update(1)
            write_prefix()
        bar.close()
    engine = eng.info()
    res = evaluate_policies(kfs, cands, checks, s, cfg.lambda_, cfg.max_violation, cfg.voxel_size)
    counts = {lab: sum(c.label == lab for c in cands[:len(checks)]) for lab in ("true", "other", "aliased")}
    summary = {"bag": str(bag), "name": seq.name, "kind": kind, "world": seq.world.get("world", ""),
               "scans": len(seq.clouds), "keyframes": len(kfs), "candidates": len(cands),
               "candidates_checked": len(checks), "labels": counts, "interrupted": bool(intr.hit),
               "engine": engine,
               "odometry_seconds": round(t_odom, 1),
               "verify_ms_mean": round(float(np.mean([k.time_ms for k in checks])), 1) if checks else None,
               "path_length_m": round(float(np.linalg.norm(np.diff(seq.gt[:, :3, 3], axis=0), axis=1).sum()), 2),
               "settings": {k: (list(v) if isinstance(v, tuple) else v) for k, v in s.__dict__.items()},
               "lambda": cfg.lambda_, "max_violation": cfg.max_violation, "voxel": cfg.voxel_size,
               "true_overlap": TRUE_OVERLAP,
               "policies": {p: {k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()
                                if k not in ("poses", "aligned", "loops")} for p, r in res.items()}}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    write_policies_csv(out / "policies.csv", [(seq.name, kind, summary["policies"])])
    if plots:
        from .report import plot_sequence

        plot_sequence(out / "trajectories.png", kfs, res, seq.name)
    return RunResult(seq.name, kind, summary, list(zip(cands, checks)))


class _Null:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return None


def write_policies_csv(path: PathLike, items) -> None:
    keys = ("accepted", "correct", "wrong", "wrong_aliased", "precision", "recall", "ape_rmse_m", "ape_max_m",
            "rpe_rmse_m", "ape_rmse_cov_m", "ape_max_cov_m", "rpe_rmse_cov_m", "cov_edges")
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(("sequence", "kind", "policy") + keys)
        for name, kind, pol in items:
            for p, r in pol.items():
                w.writerow([name, kind, p] + [_fmt(r.get(k)) if isinstance(r.get(k), float) else
                                               ("" if r.get(k) is None else r.get(k)) for k in keys])


# ============================================================================================= gates
CHI2_6_MEDIAN = 5.348                # median of a chi-square with 6 degrees of freedom


def covariance_scale(items: List[Tuple[Candidate, Check]], ok: np.ndarray) -> float:
    """How optimistic the registrations' covariances are: the median over the correct loops (``ok``) of the
    squared Mahalanobis error of the loop edge against the ground truth, over χ²₆'s median, at least 1.

    The error is the edge's right perturbation in GTSAM's convention (rotation vector of Rᵀ·R_gt, then
    Rᵀ·(t_gt − t)), the convention of :func:`loop_covariance` before its scale and floor. A covariance
    whose errors are unit-variance under it gives 1; the ICP covariance assumes independent residuals, so
    it comes out above 1. The median keeps one odd loop from setting it.
    """
    from scipy.spatial.transform import Rotation

    from ...covariance import to_right_rot_trans

    d2 = []
    for (c, k), good in zip(items, ok):
        T = k.loop_T
        if not good or k.reg_cov is None or T is None:
            continue
        C = to_right_rot_trans(k.reg_cov, T)
        R = T[:3, :3]
        xi = np.r_[Rotation.from_matrix(R.T @ c.T_gt[:3, :3]).as_rotvec(), R.T @ (c.T_gt[:3, 3] - T[:3, 3])]
        d2.append(float(xi @ np.linalg.solve(C, xi)))
    return max(1.0, float(np.median(d2)) / CHI2_6_MEDIAN) if d2 else 1.0


def fit_gates(items: List[Tuple[Candidate, Check]], kind: str, voxel: float, lam: float = 0.5,
              max_violation: float = 0.0, agree_margin: float = 1.25) -> dict:
    """Thresholds from generated calibration candidates, each the most recall with no wrong loop accepted
    (the F1-best when no threshold is clean): the ICP gate, the inlier gate, ``deep_pe_fit``'s λ (never
    below the shipped ``lam``, which ``deep_pe`` / ``deep_pe_fs`` keep), and the covariance scale of the
    covariance-weighted loops (:func:`covariance_scale`).

    First the agreement bounds: how far a registration may stand from the odometry's guess is how far the
    odometry drifted between the two ends of a true loop on the calibration drives (the largest guess
    error, times ``agree_margin``), never tighter than the kind's defaults. KISS-ICP on the depth camera
    drifts tens of degrees in a lap; a fixed 20 deg rejected correct registrations of later loops.
    """
    def best(values: np.ndarray, ok: np.ndarray, true: np.ndarray, higher: bool = True):
        """One threshold on ``values`` (accept >= t, or <= t): (t, recall, wrong)."""
        cands = np.unique(values[np.isfinite(values)])
        best_t, best_key = None, None
        for t in cands:
            acc = values >= t if higher else values <= t
            wrong = int((acc & ~ok).sum())
            hits = int((acc & ok & true).sum())
            prec = 1.0 if not acc.any() else float((acc & ok).sum() / acc.sum())
            rec = hits / max(int(true.sum()), 1)
            f1 = 0.0 if prec + rec == 0 else 2 * prec * rec / (prec + rec)
            key = (wrong == 0, rec if wrong == 0 else f1)
            if best_key is None or key > best_key:
                best_t, best_key = float(t), key
        return best_t

    true = np.array([c.label == "true" for c, _ in items])
    base = Settings.for_kind(kind)
    drift = np.array([pose_errors(c.guess, c.T_gt) for c, _ in items]).reshape(-1, 2)
    agree_deg, agree_m = base.agree_deg, base.agree_m
    if true.any():
        agree_deg = max(agree_deg, agree_margin * float(drift[true, 0].max()))
        agree_m = max(agree_m, agree_margin * float(drift[true, 1].max()))
    s = Settings.for_kind(kind, agree_deg=agree_deg, agree_m=agree_m)
    agrees = np.array([registration_agrees(k, c, s) for c, k in items])
    icp_ok = np.array([loop_correct(k.icp_T, c, kind, voxel) for c, k in items])
    reg_ok = np.array([loop_correct(k.loop_T, c, kind, voxel) for c, k in items]) & agrees
    fit = np.array([k.icp_fitness for _, k in items])
    rmse = np.array([k.icp_rmse for _, k in items])
    inl = np.where(agrees, [k.inliers for _, k in items], -np.inf).astype(np.float64)
    # ICP: the fitness threshold first, then the tightest RMSE bound that keeps its accepted loops clean.
    t_fit = best(fit, icp_ok, true)
    sel = fit >= t_fit if t_fit is not None else np.ones(len(items), bool)
    t_rmse = best(np.where(sel, rmse, np.inf), icp_ok, true & sel, higher=False)
    # deep_pe_fit: what deep_pe_fs would accept at any λ >= lam (agreeing, free space and gates passed).
    fs_ok = np.array([k.violation is None or max_violation <= 0 or k.violation <= max_violation for _, k in items])
    passed = np.array([not k.failed for _, k in items])       # at the shipped λ: above it, and every gate
    conf = np.array([k.confidence for _, k in items], dtype=np.float64)
    eligible = agrees & fs_ok & passed
    loop_lambda = lam                              # a clean calibration keeps the shipped λ
    if (eligible & ~reg_ok).any():
        t = best(np.where(eligible, conf, -np.inf), reg_ok, true)
        loop_lambda = lam if t is None else max(lam, t)
    return {"icp_fitness": t_fit, "icp_rmse": t_rmse,
            "min_inliers": None if (t := best(inl, reg_ok, true)) is None else int(t),
            "agree_deg": agree_deg, "agree_m": agree_m,
            "loop_lambda": loop_lambda, "loop_cov_scale": covariance_scale(items, reg_ok & true),
            "fitted_on": int(len(items))}


# ============================================================================================= CLI
def add_cli(sub) -> None:
    """``deep-pe loop-closure``."""
    p = sub.add_parser("loop-closure", help="SLAM loop-closure experiment on rosbag2 loop sequences",
                       description="KISS-ICP odometry, loop candidates, every verification policy, a GTSAM pose graph "
                       "per policy, loop precision / recall and APE / RPE (evo). Writes OUT/report.md, policies.csv, "
                       "summary.json and per bag OUT/NAME/{candidates.csv,policies.csv,summary.json,trajectories.png}.")
    p.add_argument("bags", nargs="+", help="bag directories (or .mcap / .db3 files) from deep-pe make-bag --loop")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--calibration-bags", nargs="+", default=[], help="generated bags (other seeds) the ICP and "
                   "inlier gates, the agreement bounds and deep_pe_fit's lambda are fitted on; without them "
                   "they keep their defaults")
    p.add_argument("--topic", default="/points", help="cloud topic (default /points)")
    p.add_argument("--gt-topic", default="/gt_pose", help="ground-truth pose topic (default /gt_pose)")
    p.add_argument("--kind", choices=("indoor", "outdoor"), help="data kind (default: the bag's /loop_world)")
    p.add_argument("--lambda", dest="lam", type=float, help="Deep-PE failure threshold (default: the preset's 0.5)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), help="torch device")
    p.add_argument("--limit", type=int, help="check at most N candidates per bag")
    p.add_argument("--no-plots", action="store_true", help="skip trajectories.png")
    p.add_argument("--resume", action="store_true", help="keep the rows of OUT/NAME/candidates.csv that belong to "
                   "this run's candidates and verify only the rest (after Ctrl-C, or to re-decide the policies)")
    p.add_argument("--progress", dest="progress", action="store_true", default=None, help="force progress bars")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bars")
    from ..parallel import add_cli_args

    add_cli_args(p)
    p.set_defaults(func=run_cli)


def _config_for(kind: str, world: dict, lam, device):
    from ...config import preset

    return preset(kind, lambda_=lam, device=device, **world.get("sensor", {}))


def run_experiment(bags_: Sequence[PathLike], out: PathLike, calibration_bags: Sequence[PathLike] = (),
                   topic: str = "/points", gt_topic: str = "/gt_pose", kind: Optional[str] = None,
                   lam: Optional[float] = None, device: Optional[str] = None, limit: Optional[int] = None,
                   plots: bool = True, progress: Optional[bool] = None, workers: Optional[int] = None,
                   address: Optional[str] = None, resume: bool = False) -> dict:
    """Calibrate the gates on ``calibration_bags``, run every bag, write the report; returns its summary."""
    from .report import totals, write_report

    out = Path(out)
    for b in list(bags_) + list(calibration_bags):
        if not Path(b).exists():
            raise BagError(f"{b}: no such file or directory")
    out.mkdir(parents=True, exist_ok=True)
    intr = _Interrupt()
    gates: Dict[str, dict] = {}
    summaries = []
    with intr:
        cal: Dict[str, list] = {}
        cal_cfg: Dict[str, Tuple[float, float]] = {}
        for b in calibration_bags:
            if intr.hit:
                break
            r = _run_one(b, out / "calibration" / Path(b).name.replace(".", "_"), topic, gt_topic, kind, lam, device,
                         None, limit, False, progress, intr, workers, address, resume)
            cal.setdefault(r.kind, []).extend(r.rows)
            cal_cfg[r.kind] = (r.summary["lambda"], r.summary["max_violation"])
        for k, items in cal.items():
            gates[k] = fit_gates(items, k, 0.05 if k == "indoor" else 0.3, *cal_cfg[k])
        if gates:
            (out / "gates.json").write_text(json.dumps(gates, indent=1))
        for b in bags_:
            if intr.hit:
                break
            r = _run_one(b, out / Path(b).name.replace(".", "_"), topic, gt_topic, kind, lam, device, gates, limit,
                         plots, progress, intr, workers, address, resume)
            summaries.append(r.summary)
            print(_line(r.summary), flush=True)
    report = {"sequences": [s["name"] for s in summaries], "gates": gates, "interrupted": intr.hit,
              "totals": totals(summaries) if summaries else {}}
    (out / "summary.json").write_text(json.dumps({"report": report, "sequences": summaries}, indent=1))
    if summaries:
        write_policies_csv(out / "policies.csv", [(s["name"], s["kind"], s["policies"]) for s in summaries])
        flat = {k: {kk: vv for kk, vv in g.items() if kk != "fitted_on"} for k, g in gates.items()}
        write_report(out, summaries, {f"{k} {kk}": vv for k, g in flat.items() for kk, vv in g.items()} or None)
    return report


def _run_one(bag, out, topic, gt_topic, kind, lam, device, gates, limit, plots, progress, intr, workers=None,
             address=None, resume=False) -> RunResult:
    seq_world = _peek_world(bag, topic, gt_topic)
    k = kind or seq_world.get("kind") or "outdoor"
    s = Settings.for_kind(k, **((gates or {}).get(k) and {kk: vv for kk, vv in gates[k].items()
                                                          if kk != "fitted_on"} or {}))
    cfg = _config_for(k, seq_world, lam, device)
    return run_sequence(bag, out, topic, gt_topic, s, cfg, k, progress, plots, limit, interrupt=intr, workers=workers,
                        address=address, resume=resume)


def _peek_world(bag, topic, gt_topic) -> dict:
    with BagReader(bag) as r:
        r.require(topic, (bags.CLOUD_TYPE,), "cloud topic")
        r.require(gt_topic, bags.POSE_TYPES, "ground-truth topic")
        if "/loop_world" not in r.topics:
            return {}
        for _, _, msg in r.messages(["/loop_world"]):
            try:
                return json.loads(msg.data)
            except ValueError:
                raise BagError(f"{bag}: /loop_world is not JSON") from None
    return {}


def _line(s: dict) -> str:
    p = s["policies"]

    def pr(name):
        r = p[name]
        prec = "n/a" if r["precision"] is None else f"{100 * r['precision']:.0f}%"
        rec = "n/a" if r["recall"] is None else f"{100 * r['recall']:.0f}%"
        cov = f" (cov {r['ape_rmse_cov_m']:.3f})" if r.get("cov_edges") else ""
        return f"{name} P {prec} R {rec} APE {r['ape_rmse_m']:.3f}{cov}"

    lab = s["labels"]
    flag = " [INTERRUPTED]" if s["interrupted"] else ""
    return (f"{s['name']}: {s['candidates_checked']} candidates ({lab['true']} true, {lab['aliased']} aliased){flag}; "
            + "; ".join(pr(n) for n in ("odometry", "accept_all", "icp_gate", "deep_pe_fs", "oracle")))


def run_cli(args) -> int:
    from ..parallel import check_args

    check_args(args)                       # a bad --workers, or no Ray, is one line before any work
    rep = run_experiment(args.bags, args.out, args.calibration_bags, args.topic, args.gt_topic, args.kind, args.lam,
                         args.device, args.limit, not args.no_plots, args.progress, args.workers, args.ray_address,
                         args.resume)
    print(f"wrote {args.out}/report.md, policies.csv, summary.json" + (" [INTERRUPTED]" if rep["interrupted"] else ""))
    return 130 if rep["interrupted"] else 0


def from_loop_sequence(ls, name: str = "sequence") -> Sequence_:
    """A generated LoopSequence as if read from its bag (tests, notebooks)."""
    return Sequence_(name, [np.asarray(c, dtype=np.float64) for c in ls.clouds],
                     np.arange(len(ls.clouds), dtype=np.int64), np.asarray(ls.poses), ls.frame, ls.world_info())
