"""Deep-PE as a pipeline evaluator: confidences of candidate poses from a trained network.

Per pair, everything that does not depend on the pose — two-level features, neighbour grids, the
embedded features, K/V projections and the query·key logit table — is computed once and kept in
``ctx.cache``; the candidates are then scored in chunks of ``chunk`` poses.
"""

from __future__ import annotations

import contextlib
import itertools
import time
from pathlib import Path

import numpy as np
import torch

from ..confidence import resolve_head
from ..devices import resolve_device
from ..evaluators import Evaluator, correspondence_count
from ..structures import Candidates, Scores
from .weights import WeightsError, load_weights, weights_path_for

_TOKENS = itertools.count()


@contextlib.contextmanager
def _threads(n: int, device: torch.device):
    """Run Deep-PE's many small CPU ops on ``n`` intra-op threads.

    Its per-pose work is gathers and small matmuls where thread hand-offs cost more than they
    save: measured on the 2-core box, scoring 200 candidates took 83 ms on one thread and ~2 s on
    two while another process was busy. Restored afterwards so SC2-PCR's big GEMMs keep both cores.
    """
    if device.type != "cpu" or n <= 0:
        yield
        return
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


class DeepPEEvaluator(Evaluator):
    """Network confidences of the candidates, turned by the trust head (when one is fitted for these
    weights, ``calibration: auto``) into calibrated confidences, which are both the score the pipeline
    chooses by and the reported confidence; with ``calibration: none`` the raw sigmoid is both.
    """

    name = "deep_pe"
    has_confidence = True

    def __init__(self, config, weights: str | Path | None = None, device: str | None = None,
                 chunk: int = 128, threads: int = 1):
        super().__init__(config)
        self.threads = int(threads)
        self.path = Path(weights) if weights else weights_path_for(config)
        self.device = resolve_device(device or config.device)
        self.model, self.meta = load_weights(self.path, self.device)
        self.arch = self.model.arch
        self.extractor = self.arch.extractor()
        self.head = resolve_head(getattr(config, "calibration", "auto"), self.path, config.preset)
        self.chunk = int(chunk)
        self._token = next(_TOKENS)     # cache key of this model's per-pair encodings

    def prepare(self, ctx, timings: dict | None = None):
        """Pose-independent state of a pair for this model (memoised in ctx.cache).

        ``timings`` receives ``extract`` / ``encode`` (ms) when the work was done by this call.
        """
        key = f"deep_pe/state/{self._token}"
        hit = ctx.cache.get(key)
        if hit is not None:
            return hit
        t0 = time.perf_counter()
        with _threads(self.threads, self.device):
            src, tgt = self.extractor.extract(ctx)
        t1 = time.perf_counter()
        vis, margin = None, 0.0
        if self.arch.visibility:       # range images of the configured / the clouds' sensor, if any
            from .. import visibility

            vis = visibility.from_config(ctx, ctx.config, window=self.arch.vis_window)
            margin = self.arch.vis_margin_factor * ctx.config.voxel_size
        with torch.no_grad(), _threads(self.threads, self.device):
            geom = self.model.geometry(src, tgt, ctx.config.t, ctx.config.k, self.device,  # k, t: tunable
                                       vis=vis, margin=margin)
            code = self.model.encode(geom)
        ctx.cache[key] = (geom, code)
        if timings is not None:
            timings["extract"] = (t1 - t0) * 1e3
            timings["encode"] = (time.perf_counter() - t1) * 1e3
        return ctx.cache[key]

    def score(self, candidates: Candidates, ctx) -> Scores:
        if len(candidates) == 0:
            return Scores(score=np.zeros(0), confidence=np.zeros(0))
        timings: dict = {}
        geom, code = self.prepare(ctx, timings)
        t0 = time.perf_counter()
        with _threads(self.threads, self.device):
            conf = self.model.predict(geom, candidates.R, candidates.t, self.chunk, code).astype(np.float64)
        timings["score"] = (time.perf_counter() - t0) * 1e3
        if not np.isfinite(conf).all():     # never hand NaN to the selector
            conf = np.nan_to_num(conf, nan=0.0)
        if self.head is None:
            return Scores(score=conf, confidence=conf.copy(), timings_ms=timings, raw_confidence=conf.copy())
        t0 = time.perf_counter()
        cfg = ctx.config
        cc = correspondence_count(ctx.residuals(candidates), cfg.inlier_threshold)
        cues = self.head.cues(candidates.R, candidates.t, cc, conf, len(ctx.corr), cfg.voxel_size)
        _, calibrated = self.head.apply(cues)        # choose the candidate most likely to be correct
        timings["trust"] = (time.perf_counter() - t0) * 1e3
        return Scores(score=calibrated, confidence=calibrated.copy(), timings_ms=timings, raw_confidence=conf,
                      support=cues.support)

    @property
    def has_free_space_stage(self) -> bool:
        return self.head is not None and self.head.vis_w is not None

    def chosen_confidence(self, confidence: float, violation: float | None) -> float:
        return confidence if self.head is None else self.head.with_visibility(confidence, violation)


__all__ = ["DeepPEEvaluator", "WeightsError"]
