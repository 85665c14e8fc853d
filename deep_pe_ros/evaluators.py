"""Pose evaluators behind one interface: candidates + per-pair context → a score per candidate.

CC, MAE and MSE come from one S×N residual matrix; FS-TCD follows ``select_best_trans`` in SC2-PCR++'s
reference code. Deep-PE registers itself here lazily so importing this module never needs
the network.
"""

from __future__ import annotations

import time
from typing import Callable, Dict

import numpy as np

from .config import Config
from .evaluator_base import Evaluator, EvaluatorUnavailable, PairContext, correspondence_count  # noqa: F401 (PairContext, EvaluatorUnavailable: re-exported)
from .sc2pcr import refine
from .structures import Scores


class CC(Evaluator):
    """Inlier count (RANSAC's and SC2-PCR's criterion)."""

    name = "cc"

    def score(self, candidates, ctx):
        return Scores(correspondence_count(ctx.residuals(candidates), ctx.config.inlier_threshold))


class MAE(Evaluator):
    """Σ over inliers of the margin 1 − r/τ (Yang et al.): good fits count more, outliers all zero."""

    name = "mae"

    def score(self, candidates, ctx):
        tau = ctx.config.inlier_threshold
        margin = np.clip(1.0 - ctx.residuals(candidates) / tau, 0.0, None)
        return Scores(margin.sum(axis=1).astype(np.float64))


class MSE(Evaluator):
    """Σ over inliers of the squared margin ((τ − r)/τ)²: rewards very small residuals more than MAE."""

    name = "mse"

    def score(self, candidates, ctx):
        tau = ctx.config.inlier_threshold
        margin = np.clip(1.0 - ctx.residuals(candidates) / tau, 0.0, None)
        return Scores((margin * margin).sum(axis=1).astype(np.float64))


def _largest_star(X: np.ndarray, Y: np.ndarray, sigma: float, chunk: int = 4096) -> int:
    """max_a Σ_b 1[| ‖x_a − x_b‖ − ‖y_a − y_b‖ | < σ]: the largest length-consistent star."""
    import torch

    n = len(X)
    if n == 0:
        return 0
    Xt = torch.as_tensor(X, dtype=torch.float32)
    Yt = torch.as_tensor(Y, dtype=torch.float32)
    Xt = Xt - Xt.mean(0)
    Yt = Yt - Yt.mean(0)
    best = 0
    for s in range(0, n, chunk):
        d = (torch.cdist(Xt[s:s + chunk], Xt) - torch.cdist(Yt[s:s + chunk], Yt)).abs_()
        best = max(best, int((d < sigma).sum(dim=1).max()))
    return best


class FSTCD(Evaluator):
    """SC2-PCR++'s feature- and spatial-consistency constrained truncated distance.

    As in the reference, only the top ``fs_tcd_shortlist`` candidates by CC are scored, each after one
    IRLS step; the rest score −1 so the interface still returns one value per candidate. The refined
    poses come back in ``Scores.refined`` so the pipeline starts the final refinement from them.
    Deviation from the reference: the verification runs on the source keypoints
    of the capped correspondence set, not on every keypoint, which keeps it ~4× cheaper.
    """

    name = "fs_tcd"

    def score(self, candidates, ctx):
        import torch

        cfg = ctx.config
        tau = cfg.inlier_threshold
        corr = ctx.corr
        if corr.knn_idx is None:
            raise RuntimeError("fs_tcd needs the feature-neighbour table (match with k_rel > 0)")
        cc = correspondence_count(ctx.residuals(candidates), tau)
        order = np.argsort(-cc, kind="stable")[:cfg.fs_tcd_shortlist]
        refined = candidates.T.copy()
        for i in order:
            refined[i] = refine(refined[i], corr.P, corr.Q, cfg.refine_threshold, iters=1)
        X = torch.as_tensor(corr.P, dtype=torch.float32)                               # N×3
        Yk = torch.as_tensor(ctx.target.xyz[corr.knn_idx], dtype=torch.float32)  # N×K×3
        fd = torch.as_tensor(corr.knn_dist, dtype=torch.float32)       # N×K
        out = np.full(len(candidates), -1.0)
        chunk = 8
        with torch.no_grad():
            for s in range(0, len(order), chunk):
                idx = order[s:s + chunk]
                T = torch.as_tensor(refined[idx], dtype=torch.float32)
                Xw = X[None] @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]          # B×N×3
                e = torch.linalg.vector_norm(Xw[:, :, None, :] - Yk[None], dim=3)      # B×N×K
                verified = e.amin(dim=2) <= tau
                pick = torch.argmin(fd[None] + 2.0 * (e > 1.5 * tau), dim=2)          # B×N
                for b, i in enumerate(idx):
                    V = torch.nonzero(verified[b]).flatten()
                    Y = Yk[V, pick[b, V]]
                    out[i] = _largest_star(X[V], Y, cfg.fs_tcd_sigma)
        return Scores(out, refined=refined)


class FSV(Evaluator):
    """Free-space violation: correspondence count, minus the share of points the sensor would have seen.

    score = ln(max(CC, 1)) − ``fsv_weight`` · violation, i.e. CC · exp(−w·v): every 1 % of violation
    (at w = 100) costs a factor e of correspondence support. Violation is the share of (keypoint) source
    points that the pose puts more than ``visibility_margin`` in front of the target's observed range at
    their pixel (averaged with the target-into-source share when both sensors are known).
    CC carries the "how much agrees" evidence, the violation vetoes the poses that nest one
    scan *through* the other. Rule, margin (2 voxels), window (2) and weight were chosen on the
    training/validation splits (docs/findings.md). Without a sensor model it refuses
    (``EvaluatorUnavailable``) rather than guess.
    """

    name = "fsv"

    def __init__(self, config: Config):
        super().__init__(config)
        if config.sensor_model == "none":
            raise EvaluatorUnavailable("fsv: needs a sensor model (sensor_model is 'none')")

    def score(self, candidates, ctx):
        from . import visibility

        cfg = ctx.config
        t0 = time.perf_counter()
        pv = visibility.from_config(ctx, cfg)
        if pv is None:
            raise EvaluatorUnavailable("fsv: no sensor model for the target cloud (set sensor_model and its "
                                       "intrinsics, or give pair files a sensor)")
        t1 = time.perf_counter()
        cc = correspondence_count(ctx.residuals(candidates), cfg.inlier_threshold)
        st = pv.statistics(candidates.R, candidates.t, cfg.visibility_margin)
        score = np.log(np.maximum(cc, 1.0)) - cfg.fsv_weight * st.violation
        return Scores(score, timings_ms={"range_images": (t1 - t0) * 1e3,
                                         "score": (time.perf_counter() - t1) * 1e3})


_REGISTRY: Dict[str, Callable[[Config], Evaluator]] = {
    "cc": CC, "mae": MAE, "mse": MSE, "fs_tcd": FSTCD, "fsv": FSV,
}


def _deep_pe(config: Config) -> Evaluator:
    from .model.evaluator import DeepPEEvaluator

    return DeepPEEvaluator(config)


_REGISTRY["deep_pe"] = _deep_pe


def register_evaluator(name: str, factory: Callable[[Config], Evaluator]) -> None:
    _REGISTRY[name] = factory


def available() -> list:
    return sorted(_REGISTRY)


def get_evaluator(name: str, config: Config) -> Evaluator:
    if name not in _REGISTRY:
        raise ValueError(f"evaluator: unknown {name!r} (use {', '.join(available())})")
    return _REGISTRY[name](config)
