"""The node's ROS parameters, declared from one table so names, ranges and Config fields cannot drift.

Each row names the ROS parameter, the ``Config`` field it feeds (None for node-only parameters), its
type, range or choices and a description. Defaults of Config-backed rows come from the preset chosen
by ``config``; ``Config.validate()`` stays the final authority (ranges here only let ROS tools show and
pre-check them).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict, Optional, Tuple

from deep_pe_ros.config import (
    COUNT_GEMM_PATHS,
    DEVICES,
    EVALUATORS,
    FEATURES,
    PRESCORES,
    PRESETS,
    SENSOR_MODELS,
    Config,
    preset,
)

PAIRINGS = ("synchronized", "latest_target")


@dataclass(frozen=True)
class Param:
    """One ROS parameter."""

    name: str
    kind: type                                  # float, int, str or bool
    description: str
    field: Optional[str] = None                 # Config field; None = node-only
    range: Optional[Tuple[float, float]] = None  # inclusive [lo, hi] for ROS descriptors
    choices: Tuple[str, ...] = ()
    default: Any = None                         # node-only rows; Config rows use the preset
    read_only: bool = False
    preset_derived: bool = False                # reset when ``config`` changes

    def default_from(self, cfg: Config) -> Any:
        if self.field is None:
            return self.default
        value = getattr(cfg, self.field)
        return [float(v) for v in value] if self.kind is list else self.kind(value)


PARAMS: Tuple[Param, ...] = (
    Param("config", str, "Preset the other pipeline parameters start from; setting it resets "
          "voxel_size, delta, k, t, lambda, max_correspondences, shortlist_prescore, shortlist_raw_top, features, "
          "candidate_sources and "
          "max_violation to the preset's values.",
          field="preset", choices=PRESETS),
    Param("voxel_size", float, "Down-sampling voxel (m); every metric threshold scales with it.",
          field="voxel_size", range=(1e-4, 10.0), preset_derived=True),
    Param("delta", float, "Fraction of SC2-PCR candidates (ranked by correspondence count) that the "
          "evaluator scores, in (0, 1].", field="delta", range=(0.0, 1.0), preset_derived=True),
    Param("shortlist_prescore", str, "What ranks the candidates for the delta shortlist: cc (correspondence "
          "count), msac (truncated quadratic sum of the residuals) or nms (CC order, near-duplicate poses within "
          "5 deg and 3 voxels of a better-counted one last).", field="shortlist_prescore", choices=PRESCORES,
          preset_derived=True),
    Param("shortlist_raw_top", int, "The m candidates the raw Deep-PE network rates highest also join the delta "
          "shortlist (0 = off); Deep-PE then scores every candidate first, which costs scoring time.",
          field="shortlist_raw_top", range=(0, 10_000), preset_derived=True),
    Param("k", int, "Deep-PE neighbours per point.", field="k", range=(1, 128), preset_derived=True),
    Param("t", float, "Deep-PE neighbour distance threshold (m); 0 = auto (t_factor x voxel_size).",
          field="t_m", range=(0.0, 100.0), preset_derived=True),
    Param("lambda", float, "Confidence threshold: a pose whose confidence is below it is a failure.",
          field="lambda_", range=(0.0, 1.0), preset_derived=True),
    Param("max_correspondences", int, "Cap on putative feature correspondences fed to SC2-PCR.",
          field="max_correspondences", range=(3, 1_000_000), preset_derived=True),
    Param("features", str, "Matching descriptor: fpfh (FPFH at fpfh_radius_factor voxels), learned (a patch "
          "network over the keypoints' FPFH and normals, trained on generated scans; runs on device) or "
          "fpfh+learned (both matches of every matched source keypoint, up to twice the correspondences).",
          field="features", choices=FEATURES, preset_derived=True),
    Param("descriptor_weights", str, "Learned descriptor weights file; empty = the shipped default.",
          field="descriptor_weights"),
    Param("candidate_sources", str, "Candidate generators, comma-separated, sc2pcr first: sc2pcr (SC2-PCR on the "
          "FPFH correspondences), kiss_matcher (KISS-Matcher on the raw clouds), ransac (Open3D RANSAC on the same "
          "correspondences, seeded), sc2pcr_r3 (SC2-PCR on FPFH at 3 voxels); the others' poses join the shortlist "
          "and the evaluator chooses among all.", field="candidate_sources", preset_derived=True),
    Param("icp_iters", int, "Final point-to-plane ICP of the chosen pose on the keypoint clouds: at most this "
          "many iterations (0 = off).", field="icp_iters", range=(0, 1000)),
    Param("icp_distance", float, "Final ICP correspondence distance (m); 0 = auto (icp_factor x voxel_size, "
          "one voxel).", field="icp_distance_m", range=(0.0, 100.0)),
    Param("evaluator", str, "Pose evaluator that picks the winning candidate.", field="evaluator",
          choices=EVALUATORS),
    Param("weights", str, "Deep-PE weights file; empty = the shipped default.", field="weights"),
    Param("calibration", str, "Deep-PE trust head: auto = the one fitted for the weights (consensus-aware "
          "choice, calibrated confidence), none = the raw network output, or a .trust.json file.",
          field="calibration"),
    Param("device", str, "Torch device for learned evaluators.", field="device", choices=DEVICES),
    Param("count_gemm", str, "SC2-PCR's exact 0/1 count product: auto = the fastest on this machine (a one-time "
          "probe: int8 where the CPU has VNNI/AMX and is faster, else float32; sparse rows below the measured "
          "density), or force int8 / float32 / sparse (identical counts).",
          field="count_gemm", choices=COUNT_GEMM_PATHS),
    Param("deep_pe_workers", int, "Deep-PE on the CPU: threads that score disjoint slices of the candidates "
          "at once, each on one torch thread (the same scores as serial); 0 = auto (min(2, torch's CPU threads)), "
          "1 = serial.", field="deep_pe_workers", range=(0, 64)),
    Param("blas_threads", int, "numpy's BLAS threads while a pair registers: 0 = auto (one: its idle threads "
          "spin between calls and take the cores from Open3D and torch; the results are the same), n = n threads, "
          "-1 = left as it is.", field="blas_threads", range=(-1, 256)),
    # Free-space (visibility) reasoning: the sensor sits at the cloud frame's origin (REP 103/105
    # sensor frames) unless sensor_pose says where it is mounted in that frame.
    Param("sensor_model", str, "Range sensor of the clouds for the free-space test (fsv evaluator, "
          "visibility Deep-PE models, max_violation): none, pinhole (depth camera), spherical (spinning "
          "LiDAR); auto = none for ROS clouds.", field="sensor_model", choices=SENSOR_MODELS),
    Param("sensor_width", int, "Pinhole image width (px); spherical azimuth bins (0 = 360/sensor_h_res_deg).",
          field="sensor_width", range=(0, 100_000)),
    Param("sensor_height", int, "Pinhole image height (px); spherical number of beams.", field="sensor_height",
          range=(0, 100_000)),
    Param("sensor_fx", float, "Pinhole focal length x (px); 0 = from sensor_hfov_deg.", field="sensor_fx",
          range=(0.0, 1e6)),
    Param("sensor_fy", float, "Pinhole focal length y (px); 0 = sensor_fx.", field="sensor_fy", range=(0.0, 1e6)),
    Param("sensor_cx", float, "Pinhole principal point x (px); < 0 = image centre.", field="sensor_cx",
          range=(-1.0, 1e6)),
    Param("sensor_cy", float, "Pinhole principal point y (px); < 0 = image centre.", field="sensor_cy",
          range=(-1.0, 1e6)),
    Param("sensor_hfov_deg", float, "Pinhole horizontal field of view (instead of fx); spherical horizontal "
          "field of view (0 = 360).", field="sensor_hfov_deg", range=(0.0, 360.0)),
    Param("sensor_vfov_deg", float, "Pinhole vertical field of view (instead of fy).", field="sensor_vfov_deg",
          range=(0.0, 180.0)),
    Param("sensor_v_min_deg", float, "Spherical: elevation of the lowest beam.", field="sensor_v_min_deg",
          range=(-90.0, 90.0)),
    Param("sensor_v_max_deg", float, "Spherical: elevation of the highest beam.", field="sensor_v_max_deg",
          range=(-90.0, 90.0)),
    Param("sensor_h_res_deg", float, "Spherical: azimuth step (used when sensor_width is 0).",
          field="sensor_h_res_deg", range=(0.0, 360.0)),
    Param("sensor_min_range", float, "Nearest valid return (m).", field="sensor_min_range", range=(0.0, 1e4)),
    Param("sensor_max_range", float, "Farthest valid return (m); 0 = unlimited.", field="sensor_max_range",
          range=(0.0, 1e5)),
    Param("sensor_pose", list, "Sensor pose in the cloud frame [x, y, z, roll, pitch, yaw] (m, rad); all "
          "zero = the cloud is in the sensor frame.", field="sensor_pose"),
    Param("visibility_margin_factor", float, "A point is 'clearly in front' of the observed surface beyond "
          "this many voxels.", field="visibility_margin_factor", range=(0.01, 100.0)),
    Param("visibility_symmetric", bool, "Also test the target against the source's range image under the "
          "inverse pose; turn off when the source is not in its sensor frame.", field="visibility_symmetric"),
    Param("fsv_weight", float, "fsv evaluator: score = ln(CC) - fsv_weight x violation share.",
          field="fsv_weight", range=(0.0, 10000.0)),
    Param("visibility_window", int, "The range image keeps the nearest return in a (2w+1)^2 pixel window "
          "(conservative at depth edges and between LiDAR rings).", field="visibility_window", range=(0, 5)),
    Param("max_violation", float, "Fail a pose whose free-space violation share exceeds this (0 = off; needs "
          "a sensor model).", field="max_violation", range=(0.0, 1.0), preset_derived=True),
    Param("free_space_rerank", int, "With a sensor model and a trust head that has a free-space stage: the "
          "m most confident candidates are refined and tested for free-space violation, and the most confident "
          "after that test wins (1 = only the most confident is tested).", field="free_space_rerank", range=(1, 64)),
    Param("free_space_screen", bool, "Deep-PE with a trust head and a sensor model: candidates whose free-space "
          "violation exceeds max_violation are not chosen while another candidate passes.",
          field="free_space_screen"),
    Param("screen_margin_factor", float, "free_space_screen: a point is 'clearly in front' beyond this many "
          "voxels (an unrefined candidate may be this far off and still correct).", field="screen_margin_factor",
          range=(0.01, 100.0)),
    Param("parallel_scanner_fallback", bool, "free_space_screen for clouds without a sensor model: assume a "
          "parallel-projection scanner looking along the cloud frame's z axis, in either sense.",
          field="parallel_scanner_fallback"),
    Param("pairing", str, "How clouds are paired: 'synchronized' pairs a source and a target whose stamps "
          "differ by at most sync_slop; 'latest_target' registers every source against the newest target.",
          choices=PAIRINGS, default="synchronized"),
    Param("sync_slop", float, "Largest stamp difference (s) of a synchronized pair.", range=(0.0, 60.0),
          default=0.05),
    Param("publish_aligned_cloud", bool, "Also publish ~/aligned_cloud (the source moved into the target "
          "frame).", default=False),
    Param("reliable_qos", bool, "Subscribe with reliable instead of best-effort (sensor-data) QoS; "
          "read at start only.", default=False, read_only=True),
)

BY_NAME: Dict[str, Param] = {p.name: p for p in PARAMS}
CONFIG_PARAMS = tuple(p for p in PARAMS if p.field is not None)


def descriptor(p: Param):
    """rcl_interfaces ParameterDescriptor for a row (range, choices and read-only flag included)."""
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType

    types = {float: ParameterType.PARAMETER_DOUBLE, int: ParameterType.PARAMETER_INTEGER,
             list: ParameterType.PARAMETER_DOUBLE_ARRAY,
             str: ParameterType.PARAMETER_STRING, bool: ParameterType.PARAMETER_BOOL}
    d = ParameterDescriptor(name=p.name, type=types[p.kind], description=p.description,
                            read_only=p.read_only)
    if p.choices:
        d.additional_constraints = "one of: " + ", ".join(p.choices)
    if p.range is not None and p.kind is float:
        d.floating_point_range = [FloatingPointRange(from_value=float(p.range[0]),
                                                     to_value=float(p.range[1]), step=0.0)]
    elif p.range is not None and p.kind is int:
        d.integer_range = [IntegerRange(from_value=int(p.range[0]), to_value=int(p.range[1]), step=1)]
    return d


def check_choice(name: str, value: Any) -> Optional[str]:
    """'name: reason' when a string parameter is not one of its choices (None when fine)."""
    p = BY_NAME.get(name)
    if p is not None and p.choices and value not in p.choices:
        return f"{name}: must be one of {', '.join(p.choices)} (got {value!r})"
    return None


def config_from(values: Dict[str, Any]) -> Config:
    """A validated Config from ROS parameter values (``config`` picks the preset; the rest override).

    Raises ConfigError "name: reason" like Config.validate().
    """
    name = values.get("config", "indoor")
    overrides = {p.field: (tuple(float(v) for v in values[p.name]) if p.kind is list else p.kind(values[p.name]))
                 for p in CONFIG_PARAMS if p.name != "config" and p.name in values}
    return preset(name, **overrides)


def preset_values(name: str) -> Dict[str, Any]:
    """ROS values of the preset-derived parameters for preset ``name``."""
    cfg = preset(name)
    return {p.name: p.default_from(cfg) for p in PARAMS if p.preset_derived}


def usage() -> str:
    """Parameter list for --help, generated from the table."""
    base = preset("indoor")
    lines = []
    for p in PARAMS:
        default = p.default_from(base)
        extra = f" [{'|'.join(p.choices)}]" if p.choices else (
            f" [{p.range[0]:g}, {p.range[1]:g}]" if p.range else "")
        lines.append(f"  {p.name} ({p.kind.__name__}, default {default!r}){extra}\n      {p.description}")
    return "\n".join(lines)
