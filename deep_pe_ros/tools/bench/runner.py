"""Run every evaluator and peer on the same pairs and write the report.

Per pair, features, correspondences and SC2-PCR candidates are computed once; every evaluator then
chooses from the very same candidates, so differences between rows are differences between
evaluators. Each finished pair is appended to ``OUT/records.jsonl``; a rerun with the same options
skips the pairs already there, so an interrupted benchmark resumes where it stopped.
"""

from __future__ import annotations

import fnmatch
import hashlib
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from ... import icp
from ...config import EVALUATORS, FEATURES, PRESETS, preset
from ...evaluators import EvaluatorUnavailable, get_evaluator
from ...metrics import inlier_ratio, is_success, pose_errors
from ...pipeline import prepare, select, shortlist_of
from ...sc2pcr import refine
from ...structures import Cloud
from .. import parallel
from .peers import PEERS, load_peers, timed_run

DEFAULT_LAMBDAS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
DEFAULT_DELTAS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
REVISIT_KEYS = ("distance", "heading_deg", "direction")   # manifest fields of LiDAR revisit pairs, copied to records


@dataclass
class BenchOptions:
    data: List[str]
    out: str
    evaluators: List[str] = field(default_factory=lambda: list(EVALUATORS))
    peers: List[str] = field(default_factory=lambda: list(PEERS))
    delta: float = 0.4
    lambdas: List[float] = field(default_factory=lambda: list(DEFAULT_LAMBDAS))
    deltas: List[float] = field(default_factory=lambda: list(DEFAULT_DELTAS))
    limit: Optional[int] = None
    pairs: Optional[str] = None      # fnmatch pattern on the pair file's stem (e.g. 'dragon_*')
    extra_weights: Dict[str, str] = field(default_factory=dict)   # row name → Deep-PE weights file
    max_correspondences: Optional[int] = None
    features: Optional[str] = None   # matching descriptor for every preset (None: each preset's own)
    shortlist_raw_top: Optional[int] = None   # Config.shortlist_raw_top for every preset (None: each preset's own)
    use_sensor: bool = True          # False: ignore the pair files' sensors (no free-space reasoning)
    progress: bool = True

    def signature(self) -> str:
        d = asdict(self)
        for k in ("out", "limit", "pairs", "progress", "data"):
            d.pop(k)
        if d["features"] is None:       # the default; left out so records of earlier runs still resume
            d.pop("features")
        if d["shortlist_raw_top"] is None:      # likewise
            d.pop("shortlist_raw_top")
        if d["use_sensor"]:          # the default; left out so records of earlier runs still resume
            d.pop("use_sensor")
        d["models"] = self.models_digest()
        return hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:12]

    def models_digest(self) -> str:
        """Digest of the shipped weights and trust heads and of every file an extra row names: records
        made with other models (retrained weights, a refitted head) are not resumed as if they were these.
        """
        from ...descriptor import DEFAULT_WEIGHTS as DESCRIPTOR
        from ...model.weights import WEIGHTS_DIR

        # the learned descriptor counts for a run that matches with it: a forced non-FPFH descriptor, or
        # the presets' own choice when one of them matches with it (outdoor)
        if self.features is None:
            uses_descriptor = any(preset(name).features != "fpfh" for name in PRESETS)
        else:
            uses_descriptor = self.features != "fpfh"
        files = [f for f in sorted(WEIGHTS_DIR.glob("*.pt")) if uses_descriptor or f.name != DESCRIPTOR.name]
        files += sorted(WEIGHTS_DIR.glob("*.trust.json"))
        for spec in self.extra_weights.values():
            for part in spec.split("@"):                      # FILE@HEAD, each one file or PRESET:FILE,...
                table = _preset_table(part)
                files += [Path(v) for v in (table.values() if table is not None else [part]) if Path(v).is_file()]
        h = hashlib.sha1()
        for f in files:
            h.update(f.name.encode())
            h.update(hashlib.sha1(f.read_bytes()).digest())
        return h.hexdigest()


class _Evaluators:
    """Evaluators built once per (row, preset); a row whose evaluator cannot load says why."""

    def __init__(self, opts: BenchOptions):
        self.rows = list(opts.evaluators) + list(opts.extra_weights)
        self.weights = dict(opts.extra_weights)
        self.cache: Dict[tuple, object] = {}

    def get(self, row: str, cfg):
        key = (row, cfg.preset)
        if key not in self.cache:
            name = "deep_pe" if row in self.weights else row
            spec = self.weights.get(row, "")
            weights, _, calibration = spec.partition("@")       # FILE[@auto|none|HEAD.trust.json|PRESET:HEAD,...]
            weights = for_preset(weights, cfg.preset, "")          # FILE or PRESET:FILE,... ("" = shipped)
            calibration = for_preset(calibration, cfg.preset, "auto")
            c = cfg.replace(evaluator=name, weights=weights if row in self.weights else cfg.weights,
                            calibration=calibration or cfg.calibration)
            try:
                self.cache[key] = get_evaluator(name, c)
            except Exception as exc:
                self.cache[key] = f"unavailable ({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})"
        return self.cache[key]


def _preset_table(spec: str) -> Optional[Dict[str, str]]:
    """``indoor:A,outdoor:B`` → {preset: value}; None for a spec meant for every preset (one file, auto, none)."""
    if ":" not in spec:
        return None
    return dict(item.split(":", 1) for item in spec.split(",") if ":" in item)


def for_preset(spec: str, preset_name: str, default: str) -> str:
    """The value of ``spec`` for this preset (``default`` when a per-preset table has no entry for it)."""
    table = _preset_table(spec)
    return spec if table is None else table.get(preset_name, default)


def _pair_record(pair: dict, set_name: str, opts: BenchOptions, evs: _Evaluators, peers: Dict[str, object]) -> dict:
    from ... import visibility  # imports torch: not at module import (``deep-pe bench --help`` stays cheap)

    kind = pair["kind"] or "indoor"
    T_gt = pair["T"]
    overrides = {"delta": opts.delta}
    if np.isfinite(pair.get("voxel", np.nan)):
        overrides["voxel_size"] = float(pair["voxel"])
    if opts.max_correspondences:
        overrides["max_correspondences"] = opts.max_correspondences
    if opts.features:
        overrides["features"] = opts.features
    if opts.shortlist_raw_top is not None:
        overrides["shortlist_raw_top"] = opts.shortlist_raw_top
    cfg = preset(kind, **overrides)
    voxel = float(pair.get("voxel", np.nan))

    def success(T):                            # object pairs: 15° and 6 voxels of this pair's voxel
        return is_success(T, T_gt, kind, voxel=voxel)

    rec = {"set": set_name, "pair": pair["name"], "kind": kind, "overlap": float(pair.get("overlap", np.nan)),
           "voxel": voxel if np.isfinite(voxel) else None, "lambda": float(cfg.lambda_),
           "methods": {}, "unavailable": {}}
    sensor = (pair.get("sensor") or None) if opts.use_sensor else None
    prep = prepare(Cloud(pair["src"], sensor=sensor), Cloud(pair["tgt"], sensor=sensor), cfg,
                   need_knn="fs_tcd" in evs.rows)
    t0 = time.perf_counter()
    visibility.from_config(prep.ctx, cfg)      # range images once per pair (fsv, visibility models, check)
    prep.timings_ms["range_images"] = (time.perf_counter() - t0) * 1e3
    cands = prep.candidates
    corr = prep.ctx.corr
    rec["num_correspondences"] = len(corr)
    rec["num_candidates"] = len(cands)
    rec["inlier_ratio"] = inlier_ratio(corr.P, corr.Q, T_gt, cfg.inlier_threshold)
    ok_cands = success(cands.T) if len(cands) else np.zeros(0, bool)
    rec["oracle"] = bool(ok_cands.any())
    rec["oracle_in_shortlist"] = bool(ok_cands[shortlist_of(prep, cfg, 0)].any()) if len(cands) else False
    rec["timings_ms"] = dict(prep.timings_ms)
    swept = {}                                 # δ sweep: candidate → success once refined (IRLS + final ICP)
    for row in evs.rows:
        ev = evs.get(row, cfg)
        if isinstance(ev, str):
            rec["unavailable"][row] = ev
            continue
        try:
            res = select(prep, ev, cfg)
        except EvaluatorUnavailable as exc:          # e.g. fsv on a pair without a sensor model
            rec["unavailable"][row] = f"unavailable ({exc})"
            continue
        rre, rte = pose_errors(res.transform, T_gt)
        reason = str(res.reason or "")
        gate = bool(getattr(res, "gate", False))   # free-space violation, too few inliers / correspondences
        m = {"success": bool(success(res.transform)), "rre_deg": float(rre), "rte_m": float(rte),
             "confidence": res.confidence, "failed": bool(res.failed), "reason": reason, "gate": gate,
             "evaluation_ms": res.timings_ms.get("evaluation", 0.0), "refine_ms": res.timings_ms.get("refine", 0.0),
             "violation": res.visibility, "network_confidence": getattr(res, "raw_confidence", None),
             "support": getattr(res, "support", None)}
        m["total_ms"] = sum(prep.timings_ms.values()) + m["evaluation_ms"] + m["refine_ms"]
        if res.best >= 0 and len(res.shortlist):
            m["chosen_correct"] = bool(ok_cands[res.best])
            if row == "deep_pe" and cfg.shortlist_raw_top > 0:     # the shortlist Deep-PE really judged
                rec["oracle_in_shortlist"] = bool(ok_cands[res.shortlist].any())
        # RR vs δ: per-candidate scores are independent of each other, so score everything once and
        # re-run only the choice for every δ (FS-TCD keeps its own top-50 shortlist and is skipped).
        if row != "fs_tcd" and len(cands):
            all_scores = ev.score(cands, prep.ctx).score
            by_delta = {}
            for d in opts.deltas:
                sl = shortlist_of(prep, cfg.replace(delta=d), 0)
                pick = int(sl[np.lexsort((np.arange(len(sl)), -all_scores[sl]))[0]])
                if pick not in swept:          # most δ, and most rows, pick the same few candidates
                    T = refine(cands.T[pick], corr.P, corr.Q, cfg.refine_threshold, cfg.refine_iters)
                    swept[pick] = bool(success(icp.refine_pair(T, prep.ctx, cfg)))
                by_delta[str(d)] = swept[pick]
            m["success_by_delta"] = by_delta
        rec["methods"][row] = m
    for name, peer in peers.items():
        if isinstance(peer, str):
            rec["unavailable"][name] = peer
            continue
        T, ms, err = timed_run(peer, pair["src"], pair["tgt"], prep.ctx.source, prep.ctx.target, cfg.voxel_size,
                               cfg.inlier_threshold)
        if err is None and np.isfinite(T).all():   # the same final ICP as the pipeline's, charged to the peer
            t0 = time.perf_counter()
            T = icp.refine_pair(T, prep.ctx, cfg)
            ms += (time.perf_counter() - t0) * 1e3
        rre, rte = pose_errors(T, T_gt)
        rec["methods"][name] = {"success": bool(success(T)) and err is None, "rre_deg": float(rre),
                                "rte_m": float(rte), "confidence": None, "failed": err is not None,
                                "total_ms": ms + prep.timings_ms["features"] if name != "kiss_matcher" else ms,
                                "peer_ms": ms, "error": err}
    return rec


def cpu_name() -> str:
    """The CPU's model name (``/proc/cpuinfo``), for the machine line of a report; torch-free."""
    import platform

    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def machine() -> str:
    """CPU, cores, torch and its threads, Python and OS: what every timing report quotes."""
    import os
    import platform

    import torch

    from ... import kernels

    return (f"{cpu_name()}, {os.cpu_count()} cores, torch CPU capability {kernels.cpu_capability()}, "
            f"torch {torch.__version__} ({torch.get_num_threads()} threads), "
            f"Python {platform.python_version()}, {platform.system()} {platform.machine()}")


@dataclass
class _BenchWorker:
    """What one worker builds once: the evaluators of every row and the peers."""

    opts: BenchOptions
    evs: _Evaluators
    peers: Dict[str, object]


def _make_worker(opts: BenchOptions) -> _BenchWorker:
    return _BenchWorker(opts, _Evaluators(opts), load_peers(opts.peers))


def _bench_task(w: _BenchWorker, job: tuple) -> dict:
    """One pair: decoded from the file's bytes (shipped by the driver, so workers need no shared disk)."""
    from ..data import load_pair

    set_name, path, data = job
    t0 = time.perf_counter()
    rec = _pair_record(load_pair(path, data=data), set_name, w.opts, w.evs, w.peers)
    rec["pair_wall_ms"] = (time.perf_counter() - t0) * 1e3      # the task's cost, for scaling estimates
    return rec


def run_bench(opts: BenchOptions, workers: Optional[int] = None, address: Optional[str] = None) -> str:
    """Run (or resume) the benchmark; write OUT/report.md, CSVs and plots; return the Markdown.

    ``workers`` / ``address``: pairs run on Ray actors (see ``parallel.Engine``); records are written here,
    as they arrive, so the folder resumes the same way whichever engine wrote it.
    """
    from tqdm import tqdm

    from ..parallel import Engine, TaskError
    from .report import write_report

    out = Path(opts.out)
    for unknown in set(opts.evaluators) - set(EVALUATORS):
        raise ValueError(f"evaluators: unknown {unknown!r} (use {', '.join(EVALUATORS)})")
    for unknown in set(opts.peers) - set(PEERS):
        raise ValueError(f"peers: unknown {unknown!r} (use {', '.join(PEERS)})")
    dirs = [Path(d) for d in opts.data]
    for d in dirs:
        if not d.is_dir():
            raise ValueError(f"--data: not a directory: {d}")
    out.mkdir(parents=True, exist_ok=True)
    sig = opts.signature()
    rec_path = out / "records.jsonl"
    done: Dict[tuple, dict] = {}
    if rec_path.exists():
        for line in rec_path.read_text().splitlines():
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                continue                       # a line cut short by an interrupt
            if r.get("signature") == sig and "error" not in r:   # a pair that raised is tried again
                done[(r["set"], r["pair"])] = r
    jobs = []
    pose_meta: Dict[tuple, dict] = {}          # LiDAR revisits: distance and heading, for the report's bins
    for d in dirs:
        manifest = d / "manifest.json"
        entries = json.loads(manifest.read_text())["pairs"] if manifest.exists() else []
        pose_meta.update({(d.name, Path(e["file"]).stem): {k: e[k] for k in REVISIT_KEYS}
                          for e in entries if all(k in e for k in REVISIT_KEYS)})
        names = ([p["file"] for p in entries] if manifest.exists()
                 else sorted(p.name for p in d.glob("*.npz")))
        if not names:
            raise ValueError(f"--data: no pair files in {d}")
        if opts.pairs:                         # a set without a match is left out
            names = [n for n in names if fnmatch.fnmatchcase(Path(n).stem, opts.pairs)]
        jobs += [(d.name, d / n) for n in names[:opts.limit]]
    if not jobs:
        raise ValueError(f"--pairs: no pair file matches {opts.pairs!r}")
    keys = [f"{s}/{p.stem}" for s, p in jobs]
    for key, r in done.items():
        r.update(pose_meta.get(key, {}))
    records: Dict[str, dict] = {k: done[(s, p.stem)] for k, (s, p) in zip(keys, jobs) if (s, p.stem) in done}
    resumed = {k: r.get("pair_wall_ms", 0.0) / 1e3 for k, r in records.items()}
    todo = ((k, (s, str(p), p.read_bytes())) for k, (s, p) in zip(keys, jobs) if k not in records)
    errors: List[dict] = []
    t_start = time.perf_counter()
    engine = Engine(_make_worker_of(opts), _bench_task, workers=workers, address=address)
    with engine, rec_path.open("a") as log, tqdm(total=len(jobs), initial=len(records), desc="bench", unit="pair",
                                                   disable=not opts.progress) as bar:
        for key, rec in engine.imap(todo):
            set_name, pair = key.split("/", 1)
            if isinstance(rec, TaskError):
                rec = {"set": set_name, "pair": pair, "error": rec.message}
                errors.append(rec)
            else:
                rec.update(pose_meta.get((set_name, pair), {}))
                records[key] = rec
            rec["signature"] = sig
            log.write(json.dumps(rec) + "\n")
            log.flush()
            bar.update(1)
    ordered = [records[k] for k in keys if k in records]
    if not ordered:
        raise RuntimeError(f"no pair could be benchmarked ({errors[0]['set']}/{errors[0]['pair']}: "
                           f"{errors[0]['error']})")
    md = write_report(ordered, opts, out, machine=machine(), wall_s=time.perf_counter() - t_start,
                      engine=engine.describe(), errors=errors, resumed=resumed)
    return md


def _make_worker_of(opts: BenchOptions):
    import functools

    return functools.partial(_make_worker, opts)


def _floats(text: str) -> List[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"expected comma-separated numbers, got {text!r}") from None


def add_cli(subparsers) -> None:
    p = subparsers.add_parser("bench", help="benchmark evaluators and peers on pair sets",
                              description="Benchmark every evaluator and peer on the same pairs; writes "
                                          "OUT/report.md, CSVs and plots, and prints the Markdown.")
    p.add_argument("--data", nargs="+", required=True, help="pair directories (one test set each)")
    p.add_argument("--evaluators", default=",".join(EVALUATORS), help="comma-separated evaluators")
    p.add_argument("--peers", default=",".join(PEERS), help="comma-separated peers ('' for none)")
    p.add_argument("--delta", type=float, default=0.4, help="CC pre-selection share δ (default 0.4)")
    p.add_argument("--lambdas", default=",".join(map(str, DEFAULT_LAMBDAS)), help="λ values for FSRR")
    p.add_argument("--deltas", default=",".join(map(str, DEFAULT_DELTAS)), help="δ values for RR vs δ")
    p.add_argument("--limit", type=int, help="at most the first N pairs per set, in manifest order (quick runs)")
    p.add_argument("--pairs", metavar="GLOB", help="only pairs whose file stem matches GLOB (e.g. 'dragon_*')")
    p.add_argument("--extra-weights", action="append", default=[], metavar="NAME=FILE[@CALIBRATION]",
                   help="an extra Deep-PE row with other weights (empty: each preset's shipped file; or one per "
                        "preset: object:W.pt) and optionally another trust head (auto, none, a .trust.json file, "
                        "or one per preset: indoor:A.json,outdoor:B.json), e.g. raw=W.pt@none; repeatable")
    p.add_argument("--max-correspondences", type=int, help="override the presets' correspondence cap")
    p.add_argument("--features", choices=FEATURES,
                   help="matching descriptor for every preset (default: each preset's own)")
    p.add_argument("--shortlist-raw-top", type=int, metavar="M",
                   help="the M candidates the raw Deep-PE network rates highest join every shortlist "
                        "(default: each preset's own shortlist_raw_top)")
    p.add_argument("--no-sensor", action="store_true",
                   help="ignore the sensor recorded in the pair files (fsv unavailable, no visibility channel)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--out", required=True, help="output directory")
    parallel.add_cli_args(p)
    p.set_defaults(func=run_cli)


def run_cli(args) -> int:
    parallel.check_args(args)
    extra = {}
    for item in args.extra_weights:
        if "=" not in item:
            raise ValueError(f"--extra-weights: expected NAME=FILE, got {item!r}")
        name, path = item.split("=", 1)
        extra[name] = path
    opts = BenchOptions(data=args.data, out=args.out,
                        evaluators=[e for e in args.evaluators.split(",") if e],
                        peers=[p for p in args.peers.split(",") if p], delta=args.delta,
                        lambdas=_floats(args.lambdas), deltas=_floats(args.deltas), limit=args.limit, pairs=args.pairs,
                        extra_weights=extra, max_correspondences=args.max_correspondences, features=args.features,
                        shortlist_raw_top=args.shortlist_raw_top, use_sensor=not args.no_sensor,
                        progress=not args.quiet)
    print(run_bench(opts, workers=args.workers, address=args.ray_address))
    return 0
