"""The registration pipeline: clouds → FPFH (→ learned descriptor) → matches → candidates (SC2-PCR + other
sources) → evaluator → Result.

``prepare`` does everything that does not depend on the evaluator, so the benchmark can let every
evaluator choose from the very same candidates; ``select`` is the evaluator's turn plus the final
refinement. ``register`` is the two together, and ``verify`` scores an external hypothesis (e.g. a
SLAM loop closure) among the registration's own candidates.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, field
from typing import Dict, Optional, Union

import numpy as np

from . import covariance, icp, kernels, matching, sc2pcr, sources
from . import features as feat
from .clouds import clean
from .config import Config, evaluator_identity, preset
from .evaluators import Evaluator, PairContext, correspondence_count, get_evaluator
from .structures import Candidates, Cloud, Features, Result, below_lambda

CloudLike = Union[Cloud, np.ndarray]
WARMUP_POINTS = 300           # per cloud of the warm-up pair: ~200 correspondences, ~40 candidates


def _as_cloud(c: CloudLike, what: str) -> Cloud:
    if isinstance(c, Cloud):
        pts, keep = clean(c.points, what, return_mask=True)
        pixels = c.pixels            # the grid rows of the points that survive cleaning
        pixels = np.asarray(pixels)[keep] if pixels is not None and len(pixels) == len(keep) else None
        return Cloud(points=pts, frame=c.frame, viewpoint=c.viewpoint, sensor=c.sensor, pixels=pixels)
    return Cloud(points=clean(c, what))


@dataclass
class Prepared:
    """A pair ready for any evaluator: context, every candidate and its correspondence count.

    The candidates are in shortlist order (``sources.generate``): SC2-PCR's (and any other source ranked
    with them by CC), then the ``num_hypotheses`` that the shortlist always keeps, i.e. the poses of the
    kept sources (``kiss_matcher``, ``ransac``) and the external hypotheses, which come last.
    """

    ctx: PairContext
    candidates: Candidates
    cc: np.ndarray
    timings_ms: Dict[str, float] = field(default_factory=dict)
    msac: Optional[np.ndarray] = None      # MSAC score of every candidate, once asked for (msac_of)
    num_hypotheses: int = 0
    source_errors: Dict[str, str] = field(default_factory=dict)   # a candidate source that raised on this pair


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1000.0


def prepare(source: CloudLike, target: CloudLike, config: Config, hypotheses: Optional[np.ndarray] = None,
            need_knn: bool = False, target_features: Optional[Features] = None) -> Prepared:
    """Features, correspondences and candidates for one pair; ``hypotheses`` (H×4×4) join the candidates.

    ``target_features``: the target's keypoints from an earlier pair with the same target (see
    :class:`Pipeline`), which skips its FPFH and keeps its Deep-PE features and range image.
    """
    with kernels.blas_threads(config.blas_threads):
        return _prepare(source, target, config, hypotheses, need_knn, target_features)


def _prepare(source: CloudLike, target: CloudLike, config: Config, hypotheses: Optional[np.ndarray],
             need_knn: bool, target_features: Optional[Features]) -> Prepared:
    src = _as_cloud(source, "source")
    tgt = _as_cloud(target, "target")
    timings = {}
    t0 = time.perf_counter()
    fs = feat.from_config(src.points, config, src.viewpoint, "source")
    ft = target_features if target_features is not None else feat.from_config(tgt.points, config, tgt.viewpoint,
                                                                              "target")
    timings["features"] = _ms(t0)
    if config.features != "fpfh":
        t0 = time.perf_counter()
        feat.describe_learned(ft, config)
        # the source rows uniform matching reads (mutual matching reads every row)
        rows = None if config.mutual else matching.source_rows(len(fs), config.max_correspondences, config.seed)
        feat.describe_learned(fs, config, rows)
        timings["descriptor"] = _ms(t0)
    t0 = time.perf_counter()
    k_rel = config.fs_tcd_k_rel if (need_knn or config.evaluator == "fs_tcd") else 0
    corr = matching.match(fs, ft, config.max_correspondences, config.mutual, k_rel, config.seed,
                          device=config.device, descriptor="fpfh" if config.features != "learned" else "learned")
    if config.features == "fpfh+learned":
        corr = matching.union(corr, matching.match(fs, ft, config.max_correspondences, config.mutual, k_rel,
                                                   config.seed, device=config.device, descriptor="learned"))
    timings["matching"] = _ms(t0)
    gen = sources.generate(sources.PairInput(src, tgt, fs, ft, corr, config))   # SC2-PCR first (key "sc2pcr")
    timings.update(gen.timings_ms)
    cands, n_kept = gen.candidates, gen.num_kept
    if hypotheses is not None and len(hypotheses):
        hyp = Candidates.from_transforms(np.asarray(hypotheses, dtype=np.float64), source=sources.HYPOTHESIS)
        n_kept += len(hyp)
        cands = cands.concat(hyp)
    ctx = PairContext(source=fs, target=ft, corr=corr, config=config, source_cloud=src, target_cloud=tgt)
    cc = correspondence_count(ctx.residuals(cands), config.inlier_threshold) if len(cands) else np.zeros(0)
    return Prepared(ctx=ctx, candidates=cands, cc=cc, timings_ms=timings, num_hypotheses=n_kept,
                    source_errors=gen.errors)


def msac_score(res: np.ndarray, tau: float) -> np.ndarray:
    """Σ max(0, 1 − (r/τ)²) over the correspondences: a count that prefers tighter inliers."""
    return np.clip(1.0 - (res / tau) ** 2, 0.0, None).sum(axis=1)


def msac_of(prep: Prepared) -> np.ndarray:
    """The candidates' MSAC scores, computed on first use (only the ``msac`` pre-score and the cue
    collection need them, so the default CC shortlist does not pay for a second S×N pass).
    """
    if prep.msac is None:
        cands, cfg = prep.candidates, prep.ctx.config
        prep.msac = msac_score(prep.ctx.residuals(cands), cfg.inlier_threshold) if len(cands) else np.zeros(0)
    return prep.msac


NMS_DEG = 5.0          # pose NMS: two candidates within 5° and 3 voxels are the same pose for the shortlist
NMS_VOXELS = 3.0


def nms_order(cc: np.ndarray, R: np.ndarray, t: np.ndarray, deg: float, trans: float) -> np.ndarray:
    """CC order, with every candidate within ``deg`` and ``trans`` of a better-counted kept one moved after
    all the distinct poses (in CC order among themselves).
    """
    order = np.argsort(-cc, kind="stable")
    Ro, to = R[order], t[order]
    cos = np.clip((np.einsum("iab,jab->ij", Ro, Ro) - 1.0) / 2.0, -1.0, 1.0)
    close = (cos > np.cos(np.radians(deg))) & (np.linalg.norm(to[:, None] - to[None], axis=-1) < trans)
    later = np.arange(len(order))[None, :] > np.arange(len(order))[:, None]
    close &= later
    dup = np.zeros(len(order), bool)
    for i in range(len(order)):
        if not dup[i]:
            dup |= close[i]
    return np.concatenate([order[~dup], order[dup]])


def shortlist(cc: np.ndarray, config: Config, num_hypotheses: int = 0, msac: Optional[np.ndarray] = None,
              candidates: Optional[Candidates] = None) -> np.ndarray:
    """δ pre-selection: the top ⌈δ·|H|⌉ candidates by the ``shortlist_prescore`` (CC; MSAC needs ``msac``,
    pose NMS the ``candidates``), plus the last ``num_hypotheses`` (the kept sources' poses and every
    external hypothesis: ``Prepared.num_hypotheses``), which are always kept.
    """
    n = len(cc) - num_hypotheses
    if n <= 0:
        return np.arange(len(cc))
    m = config.shortlist_size(n)
    rule = config.shortlist_prescore
    if rule == "msac":
        if msac is None:
            raise ValueError("shortlist_prescore msac: the candidates' MSAC scores are needed")
        keep = np.argsort(-np.asarray(msac)[:n], kind="stable")[:m]
    elif rule == "nms":
        if candidates is None:
            raise ValueError("shortlist_prescore nms: the candidates are needed")
        keep = nms_order(cc[:n], candidates.R[:n], candidates.t[:n], NMS_DEG, NMS_VOXELS * config.voxel_size)[:m]
    else:
        keep = np.argsort(-cc[:n], kind="stable")[:m]
    return np.concatenate([keep, np.arange(n, len(cc))]).astype(np.int64)


def with_raw_top(sl: np.ndarray, raw: Optional[np.ndarray], m: int) -> np.ndarray:
    """``sl`` followed by the ``m`` candidates of highest ``raw`` network score that it lacks (ties: lower
    index first). A correct pose with a low count but the network's best score is then still judged.
    """
    if m <= 0 or raw is None or len(raw) == 0:
        return sl
    top = np.argsort(-np.asarray(raw, np.float64), kind="stable")[:m]
    extra = top[~np.isin(top, sl)]
    return np.concatenate([sl, extra]).astype(np.int64)


def shortlist_of(prep: Prepared, config: Optional[Config] = None, num_hypotheses: Optional[int] = None,
                 raw: Optional[np.ndarray] = None) -> np.ndarray:
    """``shortlist`` of a prepared pair (its own config unless one is given); with ``raw`` (the raw network
    score of every candidate) and ``shortlist_raw_top`` > 0, its best ``shortlist_raw_top`` join it.
    """
    cfg = config or prep.ctx.config
    n = prep.num_hypotheses if num_hypotheses is None else num_hypotheses
    msac = msac_of(prep) if cfg.shortlist_prescore == "msac" else None
    return with_raw_top(shortlist(prep.cc, cfg, n, msac, prep.candidates), raw, cfg.shortlist_raw_top)


def select(prep: Prepared, evaluator: Evaluator, config: Optional[Config] = None) -> Result:
    """Let ``evaluator`` choose among the shortlisted candidates, refine the winner, judge failure."""
    cfg = config or prep.ctx.config
    with kernels.blas_threads(cfg.blas_threads):
        return _select(prep, evaluator, cfg)


def _select(prep: Prepared, evaluator: Evaluator, cfg: Config) -> Result:
    ctx = prep.ctx
    timings = dict(prep.timings_ms)
    N = len(ctx.corr)
    fail_result = Result(transform=np.eye(4), confidence=0.0 if evaluator.has_confidence else None,
                         failed=True, evaluator=evaluator.name, candidates=prep.candidates, cc=prep.cc,
                         shortlist=np.zeros(0, np.int64), scores=np.zeros(0), confidences=None, best=-1,
                         num_correspondences=N, timings_ms=timings)
    if len(prep.candidates) == 0:
        fail_result.reason = f"too few correspondences ({N})"
        fail_result.gate = True
        timings.setdefault("evaluation", 0.0)
        timings.setdefault("refine", 0.0)
        return fail_result
    t0 = time.perf_counter()
    raw_all, raw_ms = None, {}
    if cfg.shortlist_raw_top > 0:                # the network scores every candidate; its best join
        raw_all = evaluator.raw_scores(prep.candidates, ctx, raw_ms)
    pre_ms = _ms(t0)
    t0 = time.perf_counter()
    pv = _pair_visibility(ctx, cfg)
    sl, screened, pv = _screen(shortlist_of(prep, cfg, raw=raw_all), prep, pv, evaluator, cfg)
    timings["visibility"] = _ms(t0)              # range images (memoised per pair and target)
    t0 = time.perf_counter()
    sub = prep.candidates.subset(sl)
    scores = evaluator.score(sub, ctx) if raw_all is None else evaluator.score(sub, ctx, raw=raw_all[sl])
    for stage, ms in {**raw_ms, **scores.timings_ms}.items():
        timings[f"evaluation.{stage}"] = float(ms)    # e.g. Deep-PE's extract / encode / score / trust
    order = np.lexsort((np.arange(len(sl)), -scores.score))     # ties → higher-CC (earlier) candidate
    timings["evaluation"] = _ms(t0) + pre_ms

    def refined(j: int) -> np.ndarray:
        T0 = scores.refined[j] if scores.refined is not None else prep.candidates.T[int(sl[j])]
        return sc2pcr.refine(T0, ctx.corr.P, ctx.corr.Q, cfg.refine_threshold, cfg.refine_iters)

    t0 = time.perf_counter()
    m = cfg.free_space_rerank if (pv is not None and evaluator.has_free_space_stage) else 1
    top = [int(j) for j in order[:m]]
    poses = np.stack([refined(j) for j in top])
    timings["refine"] = _ms(t0)
    t0 = time.perf_counter()
    viols = None if pv is None else np.asarray(
        pv.statistics(poses[:, :3, :3], poses[:, :3, 3], cfg.visibility_margin).violation, np.float64)
    timings["visibility"] += _ms(t0)
    vs = [None] * len(top) if viols is None else [float(v) for v in viols]
    after = None                                 # each tested pose's confidence once its violation is known
    if scores.confidence is not None:
        after = [evaluator.chosen_confidence(float(scores.confidence[j]), v) for j, v in zip(top, vs)]
    k = int(np.argmax(after)) if after is not None and len(top) > 1 else 0   # first maximum: ties keep the order
    pick, T, violation = top[k], poses[k], vs[k]
    t0 = time.perf_counter()
    T_icp = icp.refine_pair(T, ctx, cfg)
    timings["refine"] += _ms(t0)
    t0 = time.perf_counter()
    cov = covariance.pair_covariance(T_icp, ctx, cfg)
    timings["covariance"] = _ms(t0)
    if pv is not None and not np.array_equal(T_icp, T):
        # The free-space test judges the pose that is published: ICP can pull a nearly right pose out of
        # free space (or push a wrong one into it). The stage was fitted on violations measured so.
        t0 = time.perf_counter()
        violation = float(pv.statistics(T_icp[None, :3, :3], T_icp[None, :3, 3], cfg.visibility_margin).violation[0])
        timings["visibility"] += _ms(t0)
        if after is not None:
            after[k] = evaluator.chosen_confidence(float(scores.confidence[pick]), violation)
    T = T_icp
    best = int(sl[pick])
    r = np.linalg.norm(ctx.corr.P.astype(np.float64) @ T[:3, :3].T + T[:3, 3] - ctx.corr.Q, axis=1)
    inliers = int((r < cfg.inlier_threshold).sum())
    conf = None
    reason = ""
    raw = float(scores.raw_confidence[pick]) if scores.raw_confidence is not None else None
    support = int(scores.support[pick]) if scores.support is not None else None
    # The gates (tests other than confidence < λ) are judged whatever the confidence says, so that a
    # caller varying λ (the benchmark's failure tables) knows which poses would fail at any λ.
    gates = []
    if scores.confidence is None and inliers < cfg.min_inliers:
        gates.append(f"only {inliers} inliers (min_inliers {cfg.min_inliers})")
    if violation is not None and cfg.max_violation > 0 and violation > cfg.max_violation:
        gates.append(f"free-space violation {100 * violation:.1f} % above max_violation "
                     f"{100 * cfg.max_violation:.1f} %")
    if after is not None:
        conf = after[k]
        if conf < cfg.lambda_:
            reason = below_lambda(conf, cfg.lambda_)
    reason = reason or (gates[0] if gates else "")
    failed = bool(reason)
    return Result(transform=T, confidence=conf, failed=failed, evaluator=evaluator.name,
                  candidates=prep.candidates, cc=prep.cc, shortlist=sl, scores=scores.score,
                  confidences=scores.confidence, best=best, num_correspondences=N, timings_ms=timings,
                  reason=reason, inlier_fraction=inliers / max(N, 1), visibility=violation,
                  raw_confidence=raw, support=support, gate=bool(gates), screened=screened, covariance=cov)


def _screen(sl: np.ndarray, prep: Prepared, pv, evaluator: Evaluator, cfg: Config):
    """The shortlist less the candidates in free space (``Config.free_space_screen``), how many were
    dropped, and the visibility used (the parallel-scanner fallback where the clouds carry no sensor).

    The max_violation gate would fail those poses anyway; dropping them first lets the evaluator choose
    among the poses the sensor allows. If every candidate violates, none is dropped (the gate fails the
    answer).
    """
    if not (cfg.free_space_screen and cfg.max_violation > 0 and evaluator.screens_by_free_space):
        return sl, 0, pv
    if pv is None and cfg.parallel_scanner_fallback:
        from . import visibility

        pv = visibility.parallel_scanner(prep.ctx, cfg)
    if pv is None or len(sl) < 2:
        return sl, 0, pv
    sub = prep.candidates.subset(sl)
    keep = np.asarray(pv.statistics(sub.R, sub.t, cfg.screen_margin).violation) <= cfg.max_violation
    if not keep.any() or keep.all():
        return sl, 0, pv
    return sl[keep], int((~keep).sum()), pv


def _pair_visibility(ctx: PairContext, cfg: Config):
    """The pair's range images when a sensor model is known, else None (``visibility.from_config``)."""
    from . import visibility  # torch at import: not before a pair needs it (cheap CLI start-up)

    return visibility.from_config(ctx, cfg)


class Pipeline:
    """A configured registration: holds the evaluator (and its weights) across pairs."""

    def __init__(self, config: Optional[Config] = None, evaluator: Optional[Evaluator] = None,
                 warmup: bool = True):
        t0 = time.perf_counter()
        self._config = (config or preset("indoor")).validate()
        self._evaluator = evaluator or get_evaluator(self._config.evaluator, self._config)
        self._target = None              # (key, Features) of the last target
        self.target_reuses = 0
        self.startup_s: Dict[str, float] = {"evaluator": time.perf_counter() - t0}   # start-up phases
        if warmup:
            t0 = time.perf_counter()
            self.warmup()
            self.startup_s["warm-up"] = time.perf_counter() - t0

    def warmup(self, points: int = WARMUP_POINTS) -> Optional[Result]:
        """Register a small synthetic pair once so the first-call costs of torch, Open3D and scipy
        (scipy's import, first kernels, thread pools) land at start-up, not on the first real pair.

        It only has to reach every stage once (features, matching, SC2-PCR, the evaluator and its trust
        head, refinement, visibility), not to be big: ``points`` per cloud give a few dozen candidates.
        Returns the warm-up's Result (None if it failed, which never stops a pipeline from starting).
        """
        v = self._config.voxel_size
        rng = np.random.default_rng(0)
        pts = rng.uniform(0.0, 10.0 * v, (points, 3))
        third = points // 3
        pts[:third, 2] = 0.0                       # a floor and a wall give normals something to do
        pts[third:2 * third, 0] = 0.0
        moved = pts @ np.array([[0.995, -0.0998, 0.0], [0.0998, 0.995, 0.0], [0.0, 0.0, 1.0]]).T + v
        try:
            return select(prepare(pts, moved, self._config), self._evaluator, self._config)
        except Exception:  # noqa: BLE001 - a warm-up must never stop a pipeline from starting
            return None

    @property
    def config(self) -> Config:
        return self._config

    @config.setter
    def config(self, new: Config) -> None:
        """Swap parameters for the next pair; rebuild the evaluator only when its identity changes."""
        new.validate()
        old = self._config
        if evaluator_identity(new) != evaluator_identity(old):
            self._evaluator = get_evaluator(new.evaluator, new)
        else:
            self._evaluator.config = new
        self._config = new

    def forget_target(self) -> None:
        """Describe the next pair's target afresh even if it is unchanged (one-shot timings)."""
        self._target = None

    @property
    def evaluator(self) -> Evaluator:
        return self._evaluator

    def _target_key(self, target: CloudLike) -> str:
        """Identity of a target and of everything its keypoints depend on (points, frame, sensor, config)."""
        c = target if isinstance(target, Cloud) else Cloud(points=np.asarray(target))
        cfg = self._config
        h = hashlib.blake2b(np.ascontiguousarray(c.points).view(np.uint8), digest_size=16)
        h.update(repr((c.points.shape, str(c.points.dtype), c.frame,
                       None if c.viewpoint is None else np.asarray(c.viewpoint).tolist(),
                       sorted(c.sensor.items()) if isinstance(c.sensor, dict) else c.sensor,
                       cfg.voxel_size, cfg.normal_radius, cfg.fpfh_radius, cfg.normal_max_nn, cfg.fpfh_max_nn,
                       cfg.orient_normals, tuple(cfg.viewpoint), cfg.max_keypoints, cfg.seed, cfg.features,
                       cfg.descriptor_weights, cfg.device)).encode())
        return h.hexdigest()

    def register(self, source: CloudLike, target: CloudLike, hypotheses: Optional[np.ndarray] = None) -> Result:
        """Register one pair. When ``target`` is the same as the last pair's (a keyframe, a latched map),
        its keypoints, FPFH, Deep-PE features, neighbour grid and range image are reused (``target_reuses``
        counts it).
        """
        t0 = time.perf_counter()
        key = self._target_key(target)
        cached = self._target[1] if self._target is not None and self._target[0] == key else None
        prep = prepare(source, target, self._config, hypotheses, target_features=cached)
        if cached is not None:
            self.target_reuses += 1
        else:
            self._target = (key, prep.ctx.target)
        res = select(prep, self._evaluator, self._config)
        res.timings_ms["total"] = _ms(t0)
        res.target_reused = cached is not None
        return res

    def verify(self, source: CloudLike, target: CloudLike, T_guess: np.ndarray):
        """Score an external hypothesis among the pair's own candidates.

        Returns (score of the hypothesis, its confidence or None, the registration Result whose best
        candidate is the comparison).
        """
        res = self.register(source, target, hypotheses=np.asarray(T_guess, dtype=np.float64)[None])
        idx = len(res.candidates) - 1
        return res.candidate_score(idx), res.candidate_confidence(idx), res


def register(source: CloudLike, target: CloudLike, config: Optional[Config] = None) -> Result:
    """One-shot registration (builds the evaluator each call, no warm-up; keep a Pipeline for streams)."""
    return Pipeline(config, warmup=False).register(source, target)


def verify(source: CloudLike, target: CloudLike, T_guess: np.ndarray, config: Optional[Config] = None):
    return Pipeline(config, warmup=False).verify(source, target, T_guess)
