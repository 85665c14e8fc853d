"""``deep-pe``: register files, generate scan worlds, benchmark, train, replay bags.

Every failure the user can cause (a missing file, a bad matrix, an unknown option value) ends with a
one-line reason on stderr and a non-zero exit status, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path
from typing import List, Optional

import numpy as np

from .config import EVALUATORS, PRESETS, Config, ConfigError, preset

EXIT_USAGE = 2

# Config fields of the sensor model, one CLI flag each (--sensor-model, --sensor-width, ...), typed like
# the field; a flag left out keeps the preset's value.
SENSOR_FLAGS = (
    ("sensor_model", "auto (the cloud file's own, e.g. pair files) | none | pinhole | spherical"),
    ("sensor_width", "pinhole pixels / spherical azimuth bins"),
    ("sensor_height", "pinhole pixels / spherical beams"),
    ("sensor_fx", "pinhole focal length x (px)"),
    ("sensor_fy", "pinhole focal length y (px)"),
    ("sensor_cx", "pinhole principal point x (px; default centre)"),
    ("sensor_cy", "pinhole principal point y (px; default centre)"),
    ("sensor_hfov_deg", "pinhole horizontal FoV instead of fx; spherical horizontal FoV (360)"),
    ("sensor_vfov_deg", "pinhole vertical FoV instead of fy"),
    ("sensor_v_min_deg", "spherical lowest beam elevation"),
    ("sensor_v_max_deg", "spherical highest beam elevation"),
    ("sensor_h_res_deg", "spherical azimuth step (when --sensor-width is not given)"),
    ("sensor_min_range", "nearest valid return (m)"),
    ("sensor_max_range", "farthest valid return (m; 0 = unlimited)"),
)

# Subcommands that live in their own modules: (module, help). Each module has add_cli(sub) / run_cli(args).
_PLUGINS = {
    "data": ("deep_pe_ros.data.generate", "generate synthetic scan-pair data sets"),
    "bench": ("deep_pe_ros.bench.runner", "benchmark every evaluator and peer on pair files"),
    "train": ("deep_pe_ros.train", "train the Deep-PE evaluator"),
    "replay": ("deep_pe_ros.replay", "replay a rosbag2 bag through the registration"),
    "make-bag": ("deep_pe_ros.replay", "write a demo rosbag2 bag from the synthetic worlds"),
    "loop-closure": ("deep_pe_ros.loop_closure.experiment", "SLAM loop-closure experiment on rosbag2 loop sequences"),
}


class CliError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


def load_matrix(path: str) -> np.ndarray:
    """A 4×4 matrix from text (``numpy.loadtxt`` format) or ``.npy``."""
    p = Path(path)
    if not p.exists():
        raise CliError(f"{p}: no such file")
    try:
        M = np.load(p, allow_pickle=False) if p.suffix.lower() == ".npy" else np.loadtxt(p, ndmin=2)
    except Exception as exc:
        raise CliError(f"{p}: cannot read a 4x4 matrix ({type(exc).__name__}: {exc})") from None
    M = np.asarray(M, dtype=np.float64)
    if M.shape != (4, 4):
        raise CliError(f"{p}: expected a 4x4 matrix, got shape {M.shape}")
    if not np.isfinite(M).all():
        raise CliError(f"{p}: matrix has non-finite entries")
    R = M[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0 or not np.allclose(
            M[3], [0, 0, 0, 1], atol=1e-6):
        raise CliError(f"{p}: not a rigid transform (rotation block not orthonormal or last row not 0 0 0 1)")
    return M


def _add_register(sub) -> None:
    p = sub.add_parser("register", help="register SRC onto TGT and print the transform",
                       description="Register point cloud SRC onto TGT (.ply .pcd .npy .npz .bin .txt).")
    p.add_argument("src")
    p.add_argument("tgt")
    p.add_argument("--config", choices=PRESETS, default="indoor", help="parameter preset (default indoor)")
    p.add_argument("--voxel-size", type=float, help="voxel size in metres; every threshold scales with it")
    p.add_argument("--evaluator", choices=EVALUATORS, help="pose evaluator (default: the preset's)")
    p.add_argument("--delta", type=float, help="share of candidates kept by CC pre-selection (0, 1]")
    p.add_argument("--lambda", dest="lam", type=float, help="failure threshold on the confidence [0, 1]")
    p.add_argument("--max-correspondences", type=int, help="cap on putative correspondences")
    p.add_argument("--weights", help="Deep-PE weights file (default: the shipped one)")
    p.add_argument("--calibration", help="Deep-PE trust head: auto (default: the one fitted for the weights), "
                   "none (raw network confidence) or a .trust.json file")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), help="torch device (default auto)")
    p.add_argument("--gt", help="ground truth 4x4 (text or .npy) mapping SRC into TGT's frame")
    g = p.add_argument_group("sensor model (free-space test of --evaluator fsv and visibility Deep-PE models)")
    defaults = Config()
    for name, text in SENSOR_FLAGS:
        g.add_argument("--" + name.replace("_", "-"), dest=name, type=type(getattr(defaults, name)), default=None,
                       help=text)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_run_register)


def _run_register(args) -> int:
    from .clouds import load
    from .metrics import is_success, pose_errors
    from .pipeline import Pipeline

    sensor = {name: getattr(args, name, None) for name, _ in SENSOR_FLAGS}
    cfg = preset(args.config, voxel_size=args.voxel_size, evaluator=args.evaluator, delta=args.delta,
                 lambda_=args.lam, max_correspondences=args.max_correspondences, weights=args.weights,
                 calibration=args.calibration, device=args.device, **sensor)
    gt = load_matrix(args.gt) if args.gt else None
    src = load(args.src)
    tgt = load(args.tgt)
    pipe = Pipeline(cfg)
    res = pipe.register(src, tgt)
    out = {
        "transform": res.transform.tolist(),
        "confidence": res.confidence,
        "failed": bool(res.failed),
        "evaluator": res.evaluator,
        "num_correspondences": int(res.num_correspondences),
        "num_candidates": int(len(res.candidates)),
        "timings_ms": {k: round(v, 2) for k, v in res.timings_ms.items()},
    }
    if res.reason:
        out["reason"] = res.reason
    if res.visibility is not None:
        out["violation"] = res.visibility
    if res.raw_confidence is not None:
        out["network_confidence"] = res.raw_confidence
    if res.support is not None:
        out["support"] = res.support
    if gt is not None:
        rre, rte = pose_errors(res.transform, gt)
        out.update(rre_deg=float(rre), rte_m=float(rte), success=bool(is_success(res.transform, gt, cfg.preset,
                                                                                voxel=cfg.voxel_size)))
    if args.json:
        print(json.dumps(out))
        return 0
    np.set_printoptions(precision=5, suppress=True)
    print(f"evaluator      {res.evaluator}   correspondences {res.num_correspondences}   "
          f"candidates {len(res.candidates)}")
    print("transform (source -> target):")
    print(res.transform)
    conf = "n/a (evaluator has none)" if res.confidence is None else f"{res.confidence:.3f}"
    print(f"confidence     {conf}")
    print(f"failed         {res.failed}{'  (' + res.reason + ')' if res.reason else ''}")
    if res.visibility is not None:
        print(f"free-space violation of the chosen pose {100 * res.visibility:.2f} %")
    if gt is not None:
        print(f"vs ground truth: RRE {out['rre_deg']:.3f} deg   RTE {out['rte_m'] * 100:.2f} cm   "
              f"success {out['success']}")
    print("timings (ms):   " + "   ".join(f"{k} {v:.0f}" for k, v in res.timings_ms.items()))
    return 0


def build_parser(plugins: bool = True) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="deep-pe", description="Point cloud registration with a learned "
                                     "pose evaluator (FPFH -> SC2-PCR -> Deep-PE).")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    _add_register(sub)
    if plugins:
        for name, (module, help_text) in _PLUGINS.items():
            try:
                mod = importlib.import_module(module)
            except ImportError:
                continue
            adder = getattr(mod, "add_cli_" + name.replace("-", "_"), None) or getattr(mod, "add_cli", None)
            if adder is not None and name not in sub.choices:
                adder(sub)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_USAGE
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("deep-pe: interrupted", file=sys.stderr)
        return 130
    except (CliError, ConfigError, ValueError, RuntimeError, OSError) as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"deep-pe: error: {msg}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
