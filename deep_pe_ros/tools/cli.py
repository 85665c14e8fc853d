"""``deep-pe``: register files, generate scan worlds, benchmark, train, replay bags.

Every failure the user can cause (a missing file, a bad matrix, an unknown option value) ends with a
one-line reason on stderr and exit status 2, never a traceback; ``register`` exits 3 when it registered
but flagged the result as failed (docs/cli.md). Its pipeline flags are generated from the node's parameter
table (``deep_pe_ros.ros.params.PARAMS``), so the CLI and the node take the same parameters.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional

import numpy as np

from ..clouds import SUFFIXES
from ..config import Config, ConfigError, preset
from ..ros import params as P  # the node's parameter table: imports no rclpy (test_cli checks)
from ..structures import verdict

EXIT_OK = 0
EXIT_FAILED = 3          # registered, but the result is flagged as failed (the report is still printed)
EXIT_USAGE = 2           # bad input or usage: one line on stderr
EXIT_INTERRUPTED = 130   # Ctrl-C

# A cloud needs at least this many finite points to be registered at all. The pipeline itself refuses a
# cloud with fewer than 3 keypoints or under two voxels of extent (clouds.check_extent), and SC2-PCR
# needs 3 correspondences for a pose and k2 >= 3 neighbours to judge one; below ~10 points no pose can
# be told from noise, and such a "cloud" is almost always a wrong file (a 4x4 matrix has 4 rows).
MIN_POINTS = 10

# ``register`` flags that are not pipeline parameters (the rest come from the node's parameter table).
_OWN_FLAGS = ("list", "gt", "output", "aligned", "json", "profile_startup", "warmup", "verbose")
_METAVARS = {"weights": "FILE", "calibration": "auto|none|FILE", "sensor_pose": "X,Y,Z,ROLL,PITCH,YAW"}
# Table rows shown in the "sensor model and free space" group of ``register --help`` (the rest: pipeline).
_FREE_SPACE_PREFIXES = ("sensor_", "visibility_", "fsv_", "max_violation", "free_space_", "screen_", "parallel_")

# Subcommands that live in their own modules: (module, help). Each module has add_cli(sub) / run_cli(args).
_PLUGINS = {
    "data": ("deep_pe_ros.tools.data.generate", "generate synthetic scan-pair data sets"),
    "bench": ("deep_pe_ros.tools.bench.runner", "benchmark every evaluator and peer on pair files"),
    "train": ("deep_pe_ros.tools.train", "train the Deep-PE evaluator"),
    "replay": ("deep_pe_ros.tools.replay", "replay a rosbag2 bag through the registration"),
    "make-bag": ("deep_pe_ros.tools.replay", "write a demo rosbag2 bag from the synthetic worlds"),
    "loop-closure": ("deep_pe_ros.tools.loop_closure.experiment",
                     "SLAM loop-closure experiment on rosbag2 loop sequences"),
}


class CliError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


def load_matrix(path: str) -> np.ndarray:
    """A 4×4 matrix from text (``numpy.loadtxt`` format) or ``.npy``."""
    p = Path(path)
    if not p.exists():
        raise CliError(f"{p}: no such file")
    from ..clouds import read_text  # numpy only: cheap, unlike the pipeline

    try:
        M = np.load(p, allow_pickle=False) if p.suffix.lower() == ".npy" else read_text(p)
    except Exception as exc:
        raise CliError(f"{p}: cannot read a 4x4 matrix ({type(exc).__name__}: {exc})") from None
    M = np.asarray(M, dtype=np.float64)
    if M.size == 0:
        raise CliError(f"{p}: empty, expected a 4x4 matrix")
    if M.shape != (4, 4):
        raise CliError(f"{p}: expected a 4x4 matrix, got shape {M.shape}")
    if not np.isfinite(M).all():
        raise CliError(f"{p}: matrix has non-finite entries")
    R = M[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0 or not np.allclose(
            M[3], [0, 0, 0, 1], atol=1e-6):
        raise CliError(f"{p}: not a rigid transform (rotation block not orthonormal or last row not 0 0 0 1)")
    return M


def flag_name(param) -> str:
    """The ``register`` flag of a node parameter: ``icp_iters`` -> ``--icp-iters``."""
    return "--" + param.name.replace("_", "-")


def _float_list(text: str) -> tuple:
    """A list-typed parameter on the command line: numbers separated by commas (or blanks)."""
    parts = [t for t in text.replace(",", " ").split()]
    try:
        values = tuple(float(t) for t in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError("expected comma-separated numbers, got nothing")
    return values


def _param_help(param, base: Config) -> str:
    extra = []
    if param.range is not None and param.kind in (int, float):
        extra.append(f"[{param.range[0]:g}, {param.range[1]:g}]")
    default = param.default_from(base)
    if param.kind is list:
        default = ",".join(f"{v:g}" for v in default)
    extra.append("default indoor; the other flags override it" if param.name == "config"
                 else f"indoor preset: {default!r}")
    return (param.description + " (" + "; ".join(str(e) for e in extra) + ")").replace("%", "%%")


def _add_param_flags(p) -> None:
    """One flag per Config-backed row of the node's parameter table (``deep_pe_ros.ros.params.PARAMS``):
    the name from the ROS name, the type from ``Param.kind``, the choices from ``Param.choices``, the
    help from ``Param.description``. Every default is None: a flag left out keeps the preset's value.
    """
    pipeline = p.add_argument_group("pipeline parameters (the node's ROS parameters; a flag left out keeps "
                                    "the --config preset's value)")
    free_space = p.add_argument_group("sensor model and free-space reasoning (the node's ROS parameters)")
    base = preset("indoor")
    for param in P.CONFIG_PARAMS:
        group = free_space if param.name.startswith(_FREE_SPACE_PREFIXES) else pipeline
        kw = dict(dest=param.name, default=None, help=_param_help(param, base))
        if param.kind is bool:
            kw["action"] = argparse.BooleanOptionalAction
        elif param.kind is list:
            kw.update(type=_float_list, metavar=_METAVARS.get(param.name, "X,Y,..."))
        else:
            kw["type"] = param.kind
            if param.choices:
                kw["choices"] = param.choices
            else:
                kw["metavar"] = _METAVARS.get(param.name, {int: "N", float: "X", str: "S"}[param.kind])
        group.add_argument(flag_name(param), **kw)


REGISTER_EPILOG = f"""\
exit status:
  {EXIT_OK}    registered (with several pairs: every pair)
  {EXIT_FAILED}    registered, but flagged as failed (confidence below --lambda, a free-space gate, too few
       correspondences): the report is still printed; with several pairs, any pair failed
  {EXIT_USAGE}    bad input or usage (missing or unreadable file, a 4x4 matrix or fewer than {MIN_POINTS} points
       given as a cloud, an out-of-range value, --output/--aligned with several pairs): one line on
       stderr, never a traceback
  {EXIT_INTERRUPTED}  interrupted (Ctrl-C)

--output FILE   the 4x4 transform SRC -> TGT as numpy.loadtxt text (the format --gt reads), or .npy
                when FILE ends in .npy
--aligned FILE  the source cloud moved by that transform, format by suffix:
                {' '.join(SUFFIXES)}
Both are written whatever the verdict (the exit status tells), and apply to one pair only.
List-typed parameters take comma-separated numbers: --sensor-pose=0,0,1.2,0,0,1.57 (write '=' when the
first number is negative). Reference: docs/cli.md.
"""


def _add_register(sub) -> None:
    p = sub.add_parser("register", help="register SRC onto TGT (one pair or many) and print the transform",
                       formatter_class=argparse.RawDescriptionHelpFormatter, epilog=REGISTER_EPILOG,
                       description="Register point cloud SRC onto TGT (.ply .pcd .npy .npz .bin .txt).\n"
                       "Several pairs (SRC1 TGT1 SRC2 TGT2 ... or --list FILE) are registered in one process,\n"
                       "so start-up is paid once. Every pipeline parameter of the ROS node is a flag.")
    p.add_argument("clouds", nargs="*", metavar="SRC TGT", help="one or more pairs: SRC1 TGT1 [SRC2 TGT2 ...]")
    p.add_argument("--list", dest="pair_list", metavar="FILE",
                   help="pairs to register, one a line: SRC TGT [GT] (blank lines and # comments skipped; "
                   "relative paths are relative to the list file's folder)")
    p.add_argument("--gt", help="ground truth 4x4 (text or .npy) mapping SRC into TGT's frame (one pair only; "
                   "with --list, a third column)")
    p.add_argument("--output", metavar="FILE", help="write the 4x4 transform (text, or .npy by suffix; one pair)")
    p.add_argument("--aligned", metavar="FILE", help="write the source cloud moved by the transform "
                   f"({' '.join(SUFFIXES)} by suffix; one pair)")
    p.add_argument("--json", action="store_true", help="print one JSON object (one a line for several pairs)")
    p.add_argument("-v", "--verbose", action="store_true",
                   help="print the configuration and the compute paths chosen for this machine (e.g. SC2-PCR's "
                   "count GEMM) to stderr")
    p.add_argument("--profile-startup", action="store_true",
                   help="print where the time went (interpreter, imports, weights, each pair) to stderr")
    p.add_argument("--warmup", action="store_true",
                   help="first register the node's small synthetic warm-up pair, so that timings_ms are "
                   "steady-state stage times (benchmarks); a one-shot call gains nothing from it")
    _add_param_flags(p)
    p.set_defaults(func=_run_register)


def register_config(args) -> Config:
    """The Config a ``register`` call asks for, built like the node builds its own (``params.config_from``):
    the ``--config`` preset, overridden by every parameter flag that was given. A value outside its row's
    range is refused as the node's parameter descriptors refuse it.
    """
    given = {p.name: getattr(args, p.name) for p in P.CONFIG_PARAMS if getattr(args, p.name, None) is not None}
    for p in P.CONFIG_PARAMS:
        v = given.get(p.name)
        if v is not None and p.range is not None and p.kind in (int, float) and not p.range[0] <= v <= p.range[1]:
            raise CliError(f"{flag_name(p)}: must be in [{p.range[0]:g}, {p.range[1]:g}] (got {v:g})")
    return P.config_from(given)


@dataclass
class PairJob:
    """One pair to register: cloud specs (``FILE`` or ``FILE.npz:KEY``) and an optional ground truth."""

    src: str
    tgt: str
    gt: Optional[str] = None


def _read_pair_list(path: str) -> List[PairJob]:
    """``SRC TGT [GT]`` per line (shell-style quoting); paths relative to the list file's folder."""
    lp = Path(path)
    if not lp.is_file():
        raise CliError(f"{lp}: no such list file" if not lp.exists() else f"{lp}: not a regular file")
    try:
        text = lp.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise CliError(f"{lp}: cannot read the list file ({type(exc).__name__}: {exc})") from None
    jobs = []
    for no, line in enumerate(text.splitlines(), 1):
        try:
            fields = shlex.split(line, comments=True)
        except ValueError as exc:
            raise CliError(f"{lp}:{no}: {exc}") from None
        if not fields:
            continue
        if len(fields) not in (2, 3):
            raise CliError(f"{lp}:{no}: expected SRC TGT [GT], got {len(fields)} field(s)")
        fields = [f if Path(f).is_absolute() else str(lp.parent / f) for f in fields]
        jobs.append(PairJob(*fields))
    if not jobs:
        raise CliError(f"{lp}: no pairs in the list file")
    return jobs


def _is_transform(a: np.ndarray) -> bool:
    """A (4, 4) array whose last row is 0 0 0 1: a homogeneous transform, not four points."""
    if a.shape != (4, 4) or not np.issubdtype(a.dtype, np.number):
        return False
    with np.errstate(all="ignore"):
        return bool(np.allclose(np.asarray(a[3], np.float64), [0, 0, 0, 1], atol=1e-6))


def _header_count(f: Path, suffix: str) -> Optional[int]:
    """The point count a .ply (``element vertex N``) or .pcd (``POINTS N``) header states (None: unknown)."""
    try:
        with open(f, "rb") as fh:
            head = fh.read(65536)
    except OSError:
        return None
    for line in head.split(b"\n")[:200]:
        words = line.split()
        try:
            if suffix == ".ply" and words[:2] == [b"element", b"vertex"]:
                return int(words[2])
            if suffix == ".pcd" and words[:1] == [b"POINTS"]:
                return int(words[1])
        except (IndexError, ValueError):
            return None
        if words[:1] in ([b"end_header"], [b"DATA"]):
            break
    return None


def _raw_array(f: Path, key: Optional[str], suffix: str) -> Optional[np.ndarray]:
    """The array a numpy-readable cloud file holds, before cleaning (None: let ``clouds.load`` say why not)."""
    from ..clouds import read_text

    try:
        if suffix == ".npy":
            return np.load(f, mmap_mode="r", allow_pickle=False)
        if suffix == ".npz":
            with np.load(f, allow_pickle=False) as z:
                names = [n for n in z.keys() if n != "sensor"]
                # clouds.load's choice of array when no KEY is given
                name = key or next((n for n in ("points", "xyz", "src", "pcd") if n in names),
                                   names[0] if names else None)
                return z[name] if name in names else None
        if suffix == ".bin":
            raw = np.fromfile(f, dtype=np.float32)
            return raw.reshape(-1, 4) if raw.size and raw.size % 4 == 0 else None
        if suffix in (".txt", ".xyz"):
            return read_text(f)
    except Exception:  # noqa: BLE001 - an unreadable file: clouds.load reports it in one line
        return None
    return None


def check_cloud_file(spec: str) -> None:
    """Refuse, before any heavy import, a file that cannot be a cloud: a 4x4 transform, or fewer than
    ``MIN_POINTS`` finite points (read from the array, or from a .ply/.pcd header). Files this cannot read
    are left to ``clouds.load``, whose error is one line too.
    """
    from ..clouds import split_spec

    f, key = split_spec(spec)
    suffix = f.suffix.lower()
    if suffix in (".ply", ".pcd"):
        n = _header_count(f, suffix)
        if n is not None and n < MIN_POINTS:
            raise CliError(f"{spec}: {n} point(s) in the {suffix} header; a cloud needs at least {MIN_POINTS}")
        return
    a = _raw_array(f, key, suffix)
    if a is None:
        return
    if _is_transform(a):
        raise CliError(f"{spec}: a 4x4 transform (last row 0 0 0 1), not a point cloud")
    if a.ndim != 2 or a.shape[1] < 3 or not np.issubdtype(a.dtype, np.number) \
            or np.issubdtype(a.dtype, np.complexfloating):
        return                               # clouds.load names the shape or type
    with np.errstate(over="ignore", invalid="ignore"):
        n = int(np.isfinite(np.asarray(a[:, :3], np.float32)).all(axis=1).sum())
    if n < MIN_POINTS:
        raise CliError(f"{spec}: {n} finite point(s); a cloud needs at least {MIN_POINTS}")


def _load_cloud(spec: str):
    """``clouds.load`` and the point floor on what it kept (NaN rows of a .ply, say)."""
    from ..clouds import load

    cloud = load(spec)
    if len(cloud.points) < MIN_POINTS:
        raise CliError(f"{spec}: {len(cloud.points)} finite point(s); a cloud needs at least {MIN_POINTS}")
    return cloud


def _check_out_path(flag: str, path: str, suffixes: Optional[tuple] = None) -> None:
    p = Path(path)
    if p.is_dir():
        raise CliError(f"{flag} {p}: is a directory")
    if not p.parent.is_dir():
        raise CliError(f"{flag} {p}: no such folder {p.parent}")
    if suffixes is not None and p.suffix.lower() not in suffixes:
        raise CliError(f"{flag} {p}: unknown point cloud format {p.suffix or '(none)'} (use {', '.join(suffixes)})")


def register_jobs(args) -> List[PairJob]:
    """The pairs a ``register`` call asks for, every file checked before any work starts."""
    from ..clouds import split_spec  # numpy only: cheap, unlike the pipeline

    clouds = list(args.clouds)
    if len(clouds) % 2:
        raise CliError(f"register: clouds come in SRC TGT pairs, got {len(clouds)} path(s)")
    jobs = [PairJob(clouds[i], clouds[i + 1]) for i in range(0, len(clouds), 2)]
    if args.pair_list:
        jobs += _read_pair_list(args.pair_list)
    if not jobs:
        raise CliError("register: give SRC TGT (or several pairs, or --list FILE)")
    if args.gt:
        if len(jobs) != 1:
            raise CliError(f"--gt: applies to one pair, got {len(jobs)} (give each pair's GT as the third "
                           "column of a --list file)")
        jobs[0].gt = args.gt
    for flag, path in (("--output", getattr(args, "output", None)), ("--aligned", getattr(args, "aligned", None))):
        if path and len(jobs) != 1:
            raise CliError(f"{flag}: applies to one pair, got {len(jobs)}")
    if getattr(args, "output", None):
        _check_out_path("--output", args.output)
    if getattr(args, "aligned", None):
        _check_out_path("--aligned", args.aligned, SUFFIXES)
    for job in jobs:
        for spec in (job.src, job.tgt):
            f = split_spec(spec)[0]
            if not f.exists():
                raise CliError(f"{f}: no such file")
        if job.gt and not Path(job.gt).exists():
            raise CliError(f"{job.gt}: no such file")
    seen = set()
    for job in jobs:
        for spec in (job.src, job.tgt):
            if spec not in seen:
                seen.add(spec)
                check_cloud_file(spec)
    return jobs


def _check_model_files(cfg: Config) -> None:
    """A missing weights or trust-head file is a one-line error before torch is even imported."""
    if cfg.evaluator != "deep_pe":
        return
    if cfg.weights and not Path(cfg.weights).is_file():
        raise CliError(f"Deep-PE weights {cfg.weights}: file not found")
    if cfg.calibration not in ("", "auto", "none") and not Path(cfg.calibration).is_file():
        raise CliError(f"trust head {cfg.calibration}: file not found")


def write_transform(path: str, T: np.ndarray) -> None:
    """The 4x4 transform as ``numpy.loadtxt`` text (exact float64), or ``.npy`` by suffix."""
    T = np.asarray(T, np.float64)
    if Path(path).suffix.lower() == ".npy":
        np.save(path, T)
    else:
        np.savetxt(path, T, fmt="%.17g")


def _run_register(args) -> int:
    from ..metrics import is_success, pose_errors
    from ..startup import Phases

    prof = Phases()
    cfg = register_config(args)
    jobs = register_jobs(args)
    _check_model_files(cfg)
    gts = {job.gt: load_matrix(job.gt) for job in jobs if job.gt}
    src, tgt = _load_cloud(jobs[0].src), _load_cloud(jobs[0].tgt)   # bad clouds fail before the heavy imports
    prof.mark("arguments + first files")
    import torch  # noqa: F401 - imported here, not at the top, so --help and bad input stay instant

    prof.mark("import torch")
    import open3d  # noqa: F401

    prof.mark("import open3d")
    from ..pipeline import Pipeline

    prof.mark("import library")
    pipe = Pipeline(cfg, warmup=False)      # one-shot: first-call costs land in the one real pair
    prof.mark("evaluator")
    if args.verbose:
        from .. import kernels
        from ..devices import resolve_device

        dev = resolve_device(cfg.device)
        print(f"deep-pe: config {cfg.preset}, voxel {cfg.voxel_size:g} m, evaluator {cfg.evaluator}, device {dev}; "
              f"paths: {kernels.describe(dev, cfg.count_gemm, cfg.blas_threads)}", file=sys.stderr)
    if args.warmup:
        pipe.warmup()
        prof.mark("warm-up")
    multi = len(jobs) > 1
    any_failed = False
    for i, job in enumerate(jobs):
        if i:
            src, tgt = _load_cloud(job.src), _load_cloud(job.tgt)
        res = pipe.register(src, tgt)
        _, failed, reason = verdict(res, cfg.lambda_)      # the node's verdict (λ on the proxy too)
        any_failed |= failed
        if not multi:
            prof.add("register", res.timings_ms["total"] / 1e3)
        if args.output:
            write_transform(args.output, res.transform)
        if args.aligned:
            from ..clouds import save

            T = np.asarray(res.transform, np.float64)
            save(args.aligned, np.asarray(src.points, np.float64) @ T[:3, :3].T + T[:3, 3])
        out = _result_dict(res, failed, reason)
        gt = gts.get(job.gt)
        if gt is not None:
            rre, rte = pose_errors(res.transform, gt)
            out.update(rre_deg=float(rre), rte_m=float(rte),
                       success=bool(is_success(res.transform, gt, cfg.preset, voxel=cfg.voxel_size)))
        if multi:
            out.update(source=job.src, target=job.tgt)
        if args.json:
            print(json.dumps(out), flush=multi)
        else:
            if multi:
                print(("\n" if i else "") + f"pair {i + 1}/{len(jobs)}: {job.src} -> {job.tgt}")
            _print_result(res, out, gt is not None)
        prof.mark(f"pair {i + 1} (files, register, output)" if multi else "output")
    if args.profile_startup:
        print(prof.table("deep-pe register, seconds since process start (exit not included)"), file=sys.stderr)
    return EXIT_FAILED if any_failed else EXIT_OK


def _result_dict(res, failed: bool, reason: str) -> dict:
    """The ``--json`` object of one pair (without ground-truth errors); ``failed`` / ``reason``: the node's
    verdict (``structures.verdict``).
    """
    out = {
        "transform": res.transform.tolist(),
        "confidence": res.confidence,
        "failed": failed,
        "evaluator": res.evaluator,
        "inlier_fraction": float(res.inlier_fraction),
        "num_correspondences": int(res.num_correspondences),
        "num_candidates": int(len(res.candidates)),
        "timings_ms": {k: round(v, 2) for k, v in res.timings_ms.items()},
    }
    if reason:
        out["reason"] = reason
    if res.visibility is not None:
        out["violation"] = res.visibility
    if res.raw_confidence is not None:
        out["network_confidence"] = res.raw_confidence
    if res.support is not None:
        out["support"] = res.support
    if getattr(res, "covariance", None) is not None:      # 6x6, ROS PoseWithCovariance order (docs/cli.md)
        out["covariance"] = np.asarray(res.covariance, dtype=np.float64).tolist()
    return out


def _print_result(res, out: dict, with_gt: bool) -> None:
    np.set_printoptions(precision=5, suppress=True)
    print(f"evaluator      {res.evaluator}   correspondences {res.num_correspondences}   "
          f"candidates {len(res.candidates)}")
    print("transform (source -> target):")
    print(res.transform)
    conf = (f"n/a (evaluator has none; inlier fraction {res.inlier_fraction:.3f} stands in for it)"
            if res.confidence is None else f"{res.confidence:.3f}")
    print(f"confidence     {conf}")
    reason = out.get("reason", "")
    print(f"failed         {out['failed']}{'  (' + reason + ')' if reason else ''}")
    if res.visibility is not None:
        print(f"free-space violation of the chosen pose {100 * res.visibility:.2f} %")
    if with_gt:
        print(f"vs ground truth: RRE {out['rre_deg']:.3f} deg   RTE {out['rte_m'] * 100:.2f} cm   "
              f"success {out['success']}")
    print("timings (ms):   " + "   ".join(f"{k} {v:.0f}" for k, v in res.timings_ms.items()))


class _Parser(argparse.ArgumentParser):
    """Usage errors in one line and exit status 2, like every other bad input (no usage dump)."""

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


FALLBACK_VERSION = "0.1.0"   # setup.py's version, for a source tree that is not installed


def version() -> str:
    """The installed package's version (its metadata), else ``deep_pe_ros.__version__``, else setup.py's."""
    from importlib import metadata

    try:
        return metadata.version("deep_pe_ros")
    except metadata.PackageNotFoundError:
        import deep_pe_ros

        return str(getattr(deep_pe_ros, "__version__", FALLBACK_VERSION))


class _VersionAction(argparse.Action):
    """``--version``: looks the version up only when asked (no metadata scan on every start)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"deep-pe {version()}")
        parser.exit(0)


def _add_plugin(sub, name: str, module: str, help_text: str) -> None:
    """Mount one plugin subcommand; one whose module cannot load stays listed and says why when run."""
    try:
        mod = importlib.import_module(module)
    except ImportError as exc:
        why = f"{name}: unavailable ({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})"

        def unavailable(args, why=why):
            raise CliError(why)

        sub.add_parser(name, help=help_text + " [unavailable]").set_defaults(func=unavailable)
        return
    adder = getattr(mod, "add_cli_" + name.replace("-", "_"), None) or getattr(mod, "add_cli", None)
    if adder is not None:
        adder(sub)


def build_parser(plugins: bool = True, command: Optional[str] = None) -> argparse.ArgumentParser:
    """The ``deep-pe`` parser. ``command``: build only that plugin subcommand for real; the others are
    listed (name and help) without importing their modules, so ``--help`` and a mistyped flag never pay
    for a module they do not use. None builds every plugin.
    """
    parser = _Parser(prog="deep-pe", description="Point cloud registration with a learned "
                     "pose evaluator (FPFH -> SC2-PCR -> Deep-PE).")
    parser.add_argument("--version", action=_VersionAction, help="print deep-pe VERSION and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    _add_register(sub)
    if plugins:
        for name, (module, help_text) in _PLUGINS.items():
            if name in sub.choices:
                continue
            if command is None or name == command:
                _add_plugin(sub, name, module, help_text)
            else:
                sub.add_parser(name, help=help_text)
    return parser


def _command(argv: List[str]) -> str:
    """The subcommand an argv names: its first token that is not an option ("" when there is none)."""
    return next((a for a in argv if not a.startswith("-")), "")


def main(argv: Optional[List[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(command=_command(argv))
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_USAGE
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("deep-pe: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except (CliError, ConfigError, ValueError, RuntimeError, OSError) as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"deep-pe: error: {msg}", file=sys.stderr)
        return EXIT_USAGE


def console() -> None:
    """The ``deep-pe`` executable (and ``python -m deep_pe_ros.tools.cli``): :func:`main`, then the exit.

    Once torch is loaded, the interpreter's own teardown (a last garbage collection over every object
    torch made) takes ~0.8 s on the 2-core box. ``register`` has printed everything and holds no file or
    child process, so after flushing its output the process ends at once (``os._exit``); other commands
    exit normally.
    """
    argv = sys.argv[1:]
    rc = main(argv)
    if _command(argv) == "register" and "torch" in sys.modules:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        except (BrokenPipeError, ValueError):
            pass
        os._exit(rc)
    sys.exit(rc)


if __name__ == "__main__":
    console()
