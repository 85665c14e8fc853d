"""One place for every parameter of the pipeline, with the indoor and outdoor presets.

Every metric threshold is a multiple of ``voxel_size`` so that a room at 5 cm, a street at 30 cm and a
hand-held object at 2 mm register with the same code by changing one number. An explicit override
(``*_m`` fields) wins over the factor when it is set.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from .kernels import COUNT_GEMM_PATHS  # kernels imports torch only inside its functions

EVALUATORS = ("cc", "mae", "mse", "fs_tcd", "fsv", "deep_pe")
FEATURES = ("fpfh", "learned", "fpfh+learned")
PRESCORES = ("cc", "msac", "nms")
SENSOR_MODELS = ("auto", "none", "pinhole", "spherical")
DEVICES = ("auto", "cpu", "cuda")
PRESETS = ("indoor", "outdoor", "object")


class ConfigError(ValueError):
    """A parameter value that cannot be used; the message names the parameter."""


@dataclass
class Config:
    """Parameters of one registration. Field docs double as ROS parameter descriptions."""

    preset: str = "indoor"
    voxel_size: float = 0.05
    # --- features (radii in voxels) -------------------------------------------------------------
    normal_radius_factor: float = 2.0
    normal_max_nn: int = 30
    fpfh_radius_factor: float = 5.0
    fpfh_max_nn: int = 100
    orient_normals: bool = True
    viewpoint: tuple = (0.0, 0.0, 0.0)
    max_keypoints: int = 0
    # matching descriptor: fpfh, learned (deep_pe_ros/descriptor.py: a patch network over the keypoints'
    # FPFH and normals, trained on generated pairs), or fpfh+learned (both matches of every matched source
    # row, up to twice the correspondences); Deep-PE's own inputs stay FPFH either way
    features: str = "fpfh"
    descriptor_weights: str = ""        # learned descriptor weights; empty = the shipped file
    # --- matching -------------------------------------------------------------------------------
    mutual: bool = False
    max_correspondences: int = 2500
    # --- SC2-PCR (thresholds in voxels) ---------------------------------------------------------
    d_thr_factor: float = 2.0
    nms_radius_factor: float = 2.0
    inlier_factor: float = 2.0
    refine_factor: float = 2.0
    seed_ratio: float = 0.2
    k1: int = 30
    k2: int = 20
    n_pow: int = 10
    refine_iters: int = 20
    # --- candidate sources (deep_pe_ros/sources.py): comma-separated, sc2pcr first; the others' poses join
    # the shortlist (kiss_matcher: KISS-Matcher on the raw clouds; ransac: Open3D RANSAC on the same FPFH
    # correspondences, seeded; sc2pcr_r3: SC2-PCR on FPFH at 3 voxels, ranked by CC with SC2-PCR's)
    candidate_sources: str = "sc2pcr"
    # --- final ICP (point-to-plane on the keypoints; distance in voxels; 0 iterations = off) ----------
    icp_iters: int = 20
    icp_factor: float = 1.0
    # --- evaluation -----------------------------------------------------------------------------
    evaluator: str = "deep_pe"
    delta: float = 0.4
    # what ranks the candidates for the δ shortlist: cc (correspondence count), msac (the truncated
    # quadratic sum, a softer count) or nms (CC order, near-duplicate poses after every distinct one)
    shortlist_prescore: str = "cc"
    # the m candidates the raw Deep-PE network rates highest also join the shortlist (0 = off); the network
    # then scores every candidate, not only the shortlisted ones: it ranks a correct pose first where the
    # pre-score leaves it out (generated LiDAR revisits), and the head still judges a shortlist of δ·|H| + ≤ m
    shortlist_raw_top: int = 0
    lambda_: float = 0.5
    k: int = 16
    t_factor: float = 2.0
    fs_tcd_shortlist: int = 50
    fs_tcd_k_rel: int = 100
    fs_tcd_sigma_factor: float = 1.0
    min_inliers: int = 3
    weights: str = ""
    calibration: str = "auto"           # trust head: auto = the one fitted for the weights, none = raw network
    device: str = "auto"
    # SC2-PCR's 0/1 count product: auto = chosen on this machine (deep_pe_ros/kernels.py), int8, float32,
    # sparse; every path gives identical counts
    count_gemm: str = "auto"
    # Deep-PE on the CPU: threads that score disjoint slices of the candidates at once, each on one torch
    # thread; 0 = auto (min(2, torch's CPU threads)), 1 = serial
    deep_pe_workers: int = 0
    # numpy's BLAS threads while a pair registers: 0 = auto (one: its idle threads spin and slow the Open3D
    # and torch work that follows; deep_pe_ros/kernels.py), n = n threads, -1 = left as it is
    blas_threads: int = 0
    seed: int = 0
    # --- sensor model (free-space / visibility reasoning; the sensor sits at the cloud frame origin
    # unless sensor_pose says otherwise) -----------------------------------------------------------
    sensor_model: str = "auto"          # auto = what the cloud carries (pair files); none; pinhole; spherical
    sensor_width: int = 0               # pinhole pixels; spherical azimuth bins (0 = 360/h_res)
    sensor_height: int = 0              # pinhole pixels; spherical beams (rings)
    sensor_fx: float = 0.0              # pinhole focal lengths (px); 0 = from hfov/vfov
    sensor_fy: float = 0.0
    sensor_cx: float = -1.0             # principal point (px); < 0 = image centre
    sensor_cy: float = -1.0
    sensor_hfov_deg: float = 0.0        # pinhole horizontal FoV; spherical horizontal FoV (0 = 360)
    sensor_vfov_deg: float = 0.0        # pinhole vertical FoV
    sensor_v_min_deg: float = -24.9     # spherical: lowest and highest beam elevation
    sensor_v_max_deg: float = 2.0
    sensor_h_res_deg: float = 0.0       # spherical azimuth step (used when sensor_width is 0)
    sensor_min_range: float = 0.0
    sensor_max_range: float = 0.0       # 0 = unlimited
    sensor_pose: tuple = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)   # x y z roll pitch yaw of the sensor in the cloud frame
    visibility_margin_factor: float = 2.0   # "clearly in front" = more than this many voxels
    visibility_window: int = 2          # range image keeps the min over a (2w+1)^2 window
    visibility_points: int = 2000       # keypoints tested per side (seeded subset)
    visibility_symmetric: bool = True   # also test the target against the source's image (inverse pose)
    fsv_weight: float = 100.0           # fsv score = ln(CC) - fsv_weight * violation, i.e. CC * exp(-w v)
    max_violation: float = 0.0          # fail a pose whose free-space violation share exceeds it (0 = off)
    # with a sensor and a trust head's free-space stage: the m most confident candidates are refined and
    # tested for violation, and the most confident after that test wins (1 = only the first is tested)
    free_space_rerank: int = 4
    # Deep-PE with a trust head: candidates whose free-space violation exceeds max_violation are not chosen
    # while another shortlisted candidate passes (the gate would fail them anyway)
    free_space_screen: bool = False
    # ... with points "clearly in front" at more than this many voxels: an unrefined candidate is still
    # correct up to 6 voxels off (the object / indoor success rule), so the screen allows that much
    screen_margin_factor: float = 6.0
    # a cloud without a sensor model comes from a parallel-projection scanner looking along the z axis of
    # its frame, in a sense that is not known (both are tested; the object preset's turntable scans)
    parallel_scanner_fallback: bool = False
    # --- explicit metre overrides (0 = derive from voxel_size) ----------------------------------
    d_thr_m: float = 0.0
    inlier_threshold_m: float = 0.0
    nms_radius_m: float = 0.0
    refine_threshold_m: float = 0.0
    icp_distance_m: float = 0.0
    t_m: float = 0.0
    extra: dict = field(default_factory=dict)

    # Derived thresholds -------------------------------------------------------------------------
    def _m(self, override: float, factor: float) -> float:
        return float(override) if override > 0 else float(factor) * self.voxel_size

    @property
    def normal_radius(self) -> float:
        return self.normal_radius_factor * self.voxel_size

    @property
    def fpfh_radius(self) -> float:
        return self.fpfh_radius_factor * self.voxel_size

    @property
    def d_thr(self) -> float:
        return self._m(self.d_thr_m, self.d_thr_factor)

    @property
    def nms_radius(self) -> float:
        return self._m(self.nms_radius_m, self.nms_radius_factor)

    @property
    def inlier_threshold(self) -> float:
        return self._m(self.inlier_threshold_m, self.inlier_factor)

    @property
    def refine_threshold(self) -> float:
        return self._m(self.refine_threshold_m, self.refine_factor)

    @property
    def icp_distance(self) -> float:
        return self._m(self.icp_distance_m, self.icp_factor)

    @property
    def t(self) -> float:
        """Deep-PE neighbour distance threshold t (paper: 0.1 m at a 5 cm voxel)."""
        return self._m(self.t_m, self.t_factor)

    @property
    def fs_tcd_sigma(self) -> float:
        return self.fs_tcd_sigma_factor * self.voxel_size

    @property
    def visibility_margin(self) -> float:
        return self.visibility_margin_factor * self.voxel_size

    @property
    def screen_margin(self) -> float:
        return self.screen_margin_factor * self.voxel_size

    def sensor_override(self) -> Optional[dict]:
        """The configured sensor as a dict for ``visibility.sensor_from_dict``; None = use the cloud's."""
        m = self.sensor_model
        if m == "auto":
            return None
        if m == "none":
            return {"model": "none"}
        rng = {"min_range": self.sensor_min_range, "max_range": self.sensor_max_range}
        if m == "pinhole":
            d = {"model": "pinhole", "width": self.sensor_width, "height": self.sensor_height, **rng}
            if self.sensor_fx > 0:
                d.update(fx=self.sensor_fx, fy=self.sensor_fy if self.sensor_fy > 0 else self.sensor_fx,
                         cx=self.sensor_cx, cy=self.sensor_cy)
            else:
                d.update(hfov_deg=self.sensor_hfov_deg, vfov_deg=self.sensor_vfov_deg)
            return d
        hfov = self.sensor_hfov_deg if self.sensor_hfov_deg > 0 else 360.0
        d = {"model": "spherical", "rows": self.sensor_height, "v_min_deg": self.sensor_v_min_deg,
             "v_max_deg": self.sensor_v_max_deg, "h_fov_deg": hfov, **rng}
        if self.sensor_width > 0:
            d["cols"] = self.sensor_width
        else:
            d["h_res_deg"] = self.sensor_h_res_deg
        return d

    def shortlist_size(self, num_candidates: int) -> int:
        """⌈δ·|H|⌉ candidates survive the CC pre-selection (at least one)."""
        if num_candidates <= 0:
            return 0
        return max(1, min(num_candidates, int(math.ceil(self.delta * num_candidates - 1e-9))))

    def replace(self, **changes: Any) -> "Config":
        new = dataclasses.replace(self, **changes)
        new.validate()
        return new

    def validate(self) -> "Config":
        """Raise ConfigError naming the first bad parameter."""
        def need(ok: bool, name: str, why: str) -> None:
            if not ok:
                raise ConfigError(f"{name}: {why}")

        need(self.preset in PRESETS, "config", f"must be one of {', '.join(PRESETS)}")
        # Every number must be finite (found by fuzzing the node's parameters: inf passed every range
        # check written as a lower bound).
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            values = v if f.name in ("viewpoint", "sensor_pose") else (v,)
            need(all(math.isfinite(x) for x in values if isinstance(x, (int, float))), _ROS_NAME.get(f.name, f.name),
                 "must be a finite number")
        need(math.isfinite(self.voxel_size) and self.voxel_size > 0, "voxel_size", "must be > 0")
        need(self.evaluator in EVALUATORS, "evaluator", f"must be one of {', '.join(EVALUATORS)}")
        need(self.device in DEVICES, "device", f"must be one of {', '.join(DEVICES)}")
        need(self.shortlist_prescore in PRESCORES, "shortlist_prescore", f"must be one of {', '.join(PRESCORES)}")
        need(self.features in FEATURES, "features", f"must be one of {', '.join(FEATURES)}")
        need(isinstance(self.descriptor_weights, str), "descriptor_weights", "must be a file path (empty = shipped)")
        if self.features != "fpfh" and self.descriptor_weights:
            need(Path(self.descriptor_weights).is_file(), "descriptor_weights",
                 f"file not found: {self.descriptor_weights}")
        need(self.count_gemm in COUNT_GEMM_PATHS, "count_gemm", f"must be one of {', '.join(COUNT_GEMM_PATHS)}")
        need(isinstance(self.calibration, str), "calibration", "must be auto, none or a trust-head file")
        need(0.0 < self.delta <= 1.0, "delta", "must be in (0, 1]")
        need(isinstance(self.shortlist_raw_top, int) and 0 <= self.shortlist_raw_top <= 10_000, "shortlist_raw_top",
             "must be an integer in [0, 10000] (0 = off)")
        need(0.0 <= self.lambda_ <= 1.0, "lambda", "must be in [0, 1]")
        need(1 <= self.k <= 128, "k", "must be in [1, 128]")
        need(self.t > 0, "t", "must be > 0")
        need(self.max_correspondences >= 3, "max_correspondences", "must be >= 3")
        need(0.0 < self.seed_ratio <= 1.0, "seed_ratio", "must be in (0, 1]")
        need(self.k1 >= 3 and self.k2 >= 3 and self.k2 <= self.k1, "k1/k2", "need 3 <= k2 <= k1")
        need(self.n_pow >= 1, "n_pow", "must be >= 1")
        need(0 <= self.icp_iters <= 1000, "icp_iters", "must be in [0, 1000] (0 = no final ICP)")
        need(self.max_keypoints >= 0, "max_keypoints", "must be >= 0 (0 = all)")
        for name in ("normal_radius_factor", "fpfh_radius_factor", "d_thr_factor", "screen_margin_factor",
                     "nms_radius_factor", "inlier_factor", "refine_factor", "icp_factor", "t_factor"):
            need(getattr(self, name) > 0, name, "must be > 0")
        need(len(tuple(self.viewpoint)) == 3, "viewpoint", "must have three numbers")
        need(self.sensor_model in SENSOR_MODELS, "sensor_model", f"must be one of {', '.join(SENSOR_MODELS)}")
        need(len(tuple(self.sensor_pose)) == 6, "sensor_pose", "must have six numbers (x y z roll pitch yaw)")
        need(self.visibility_margin_factor > 0, "visibility_margin_factor", "must be > 0")
        need(0 <= self.visibility_window <= 5, "visibility_window", "must be in [0, 5]")
        need(self.visibility_points >= 0, "visibility_points", "must be >= 0 (0 = all)")
        need(self.fsv_weight >= 0, "fsv_weight", "must be >= 0")
        need(0.0 <= self.max_violation <= 1.0, "max_violation", "must be in [0, 1] (0 = off)")
        need(1 <= self.free_space_rerank <= 64, "free_space_rerank", "must be in [1, 64] (1 = off)")
        need(0 <= self.deep_pe_workers <= 64, "deep_pe_workers", "must be in [0, 64] (0 = auto, 1 = serial)")
        need(-1 <= self.blas_threads <= 256, "blas_threads", "must be in [-1, 256] (0 = auto, -1 = as it is)")
        self._validate_sources()
        if self.sensor_model in ("pinhole", "spherical"):
            from .visibility import SensorError, sensor_from_dict

            try:
                sensor_from_dict(self.sensor_override())
            except SensorError as e:
                raise ConfigError(f"sensor_model: {e}") from None
        return self

    def _validate_sources(self) -> None:
        from . import sources  # light (numpy); a source's own library is imported only to check it

        if not isinstance(self.candidate_sources, str):
            raise ConfigError("candidate_sources: must be comma-separated source names, e.g. sc2pcr,kiss_matcher")
        try:
            names = sources.parse(self.candidate_sources)
            sources.check(names, self)
        except (ValueError, sources.SourceUnavailable) as e:
            raise ConfigError(f"candidate_sources: {e}") from None

    @property
    def sources(self) -> tuple:
        """The candidate sources' names, SC2-PCR first (``candidate_sources`` split at its commas)."""
        from . import sources

        return sources.parse(self.candidate_sources)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["viewpoint"] = list(self.viewpoint)
        d["sensor_pose"] = list(self.sensor_pose)
        return d


# The fields that pick the evaluator object itself (its weights and trust head): a change to any of them
# needs a new evaluator, every other field applies to the existing one.
EVALUATOR_FIELDS = ("evaluator", "weights", "device", "preset", "calibration")


def evaluator_identity(cfg: "Config") -> tuple:
    return tuple(getattr(cfg, f) for f in EVALUATOR_FIELDS)


# Config field → the parameter name users see, where they differ.
_ROS_NAME = {"lambda_": "lambda", "t_m": "t", "preset": "config"}


def preset(name: str = "indoor", **overrides: Any) -> Config:
    """Presets: ``indoor`` (3DMatch-like RGB-D fragments, 5 cm), ``outdoor`` (LiDAR, 30 cm) and ``object``
    (hand-held / turntable range scans of one object, 2 mm: the indoor rules at the object's voxel).
    """
    # max_violation: the first of 0.5/1/2/5/10 % at or above twice the largest violation of a successful
    # validation registration (docs/findings.md); it only acts when the sensor model is known.
    if name == "indoor":
        cfg = Config(preset="indoor", voxel_size=0.05, max_violation=0.05)
    elif name == "outdoor":
        # KITTI-style: 1.2 m IRLS threshold (= 4 voxels), wider NMS, bigger consensus sets, 20 power
        # iterations (SC2-PCR's final KITTI configuration); keypoints are capped before matching.
        # candidate_sources stays sc2pcr: kiss_matcher and ransac add no correct candidate; sc2pcr_r3 adds
        # none either, and its shortlisted poses (revisit val RR 85 -> 88 %) left a wrong answer unflagged
        # there, for +0.6 s a pair (benchmarks/sources, docs/findings.md).
        # features learned: on generated revisits (5-30 m) a correct candidate in 70 vs 62 % of the pairs,
        # the dev LiDAR inlier ratio 4.4 vs 1.9 %, for ~1.3x the time (benchmarks/features).
        # max_correspondences 5000: on the held-out generated revisit val set a correct candidate in 85 vs
        # 70 % of the pairs and RR 85 vs 72 % (with the head fitted at 5000, revisits included), every
        # wrong answer flagged, for ~1.6x the time (SC2-PCR's N x N stages; docs/findings.md).
        # shortlist_raw_top 5: the CC shortlist dropped the correct pose of 1-4 generated revisit pairs
        # that the network ranked first or second of all 1000; with the network's top 5 added, held-out
        # revisit val RR 86.7 -> 90.0 % and val2 81.7 -> 85.0 %, every wrong answer flagged and no correct
        # one, for 60-75 ms more scoring a pair (1000 poses instead of 400; docs/design.md).
        cfg = Config(preset="outdoor", voxel_size=0.30, refine_factor=4.0, nms_radius_factor=2.0,
                     k1=40, k2=30, n_pow=20, max_keypoints=8000, d_thr_factor=2.0, max_violation=0.10,
                     features="learned", max_correspondences=5000, shortlist_raw_top=5)
    elif name == "object":
        # Every threshold is a multiple of the voxel, so an object scan is the indoor pipeline at 2 mm.
        # (free_space_screen + parallel_scanner_fallback: measured on the real dev set, not taken; see
        # benchmarks/real_dev/README.md, 2026-12-21 (day))
        cfg = Config(preset="object", voxel_size=0.002, max_violation=0.05)
    else:
        raise ConfigError(f"config: unknown preset {name!r} (use {', '.join(PRESETS)})")
    for key, value in overrides.items():
        if value is None:
            continue
        key = "lambda_" if key == "lambda" else key
        if not hasattr(cfg, key):
            raise ConfigError(f"{key}: not a parameter")
        setattr(cfg, key, value)
    return cfg.validate()


def with_voxel(cfg: Config, voxel_size: Optional[float]) -> Config:
    return cfg if voxel_size is None else cfg.replace(voxel_size=float(voxel_size))
