"""Deep-PE as a pipeline evaluator: confidences of candidate poses from a trained network.

Per pair, everything that does not depend on the pose — two-level features, neighbour grids, the
embedded features, K/V projections and the query·key logit table — is computed once and kept in
``ctx.cache``; the candidates are then scored in chunks of ``chunk`` poses.
"""

from __future__ import annotations

import contextlib
import functools
import itertools
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch

from ..confidence import resolve_head
from ..devices import resolve_device
from ..evaluator_base import Evaluator, correspondence_count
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


def auto_workers() -> int:
    """CPU threads for Deep-PE when ``deep_pe_workers`` is 0: two where torch may use two cores.

    Torch's thread count, not the machine's cores, so that a process given one CPU (a Ray actor,
    ``OMP_NUM_THREADS=1``, ``torch.set_num_threads(1)``) stays on one.
    """
    return max(1, min(2, torch.get_num_threads()))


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
        self._no_pool()
        self.last_workers = 1           # threads the last score() used (diagnostics, tests)
        self.target_state_reuses = 0    # pairs whose target grid and encodings came from an earlier pair

    def _no_pool(self) -> None:
        self._pool: ThreadPoolExecutor | None = None
        self._pool_size = 0
        self._pool_pid = os.getpid()
        self._pool_lock = threading.Lock()

    def __getstate__(self):
        """Picklable (copies, process pools): the thread pool and its lock are rebuilt on first use."""
        state = self.__dict__.copy()
        for k in ("_pool", "_pool_size", "_pool_pid", "_pool_lock"):
            state.pop(k, None)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._no_pool()

    def workers(self, config=None) -> int:
        """Threads that share the CPU work of one pair (1 on CUDA: one stream does it all)."""
        if self.device.type != "cpu":
            return 1
        n = (config or self.config).deep_pe_workers
        return n if n > 0 else auto_workers()

    def _run(self, thunks: list, workers: int) -> list:
        """Results of ``thunks`` in order, each without gradients on ``self.threads`` intra-op threads;
        with workers > 1 the first runs here and the others on pool threads.

        Disjoint slices of independent work: every result is exactly the serial one. Python threads
        with one torch thread each, not more torch threads: Deep-PE's ops are small, and intra-op
        threads spend more on hand-offs than they save (see ``_threads``); these threads never wait
        on each other until the results are joined.
        """
        def call(f):
            with torch.no_grad(), _threads(self.threads, self.device):
                return f()

        if workers <= 1 or len(thunks) <= 1:
            return [call(f) for f in thunks]
        if self._pool_pid != os.getpid():     # a forked child: the parent's pool threads are not here
            self._no_pool()
        with self._pool_lock:
            if self._pool_size < workers - 1:
                if self._pool is not None:
                    self._pool.shutdown(wait=False)
                self._pool = ThreadPoolExecutor(max_workers=workers - 1, thread_name_prefix="deep_pe")
                self._pool_size = workers - 1
        futures = [self._pool.submit(call, f) for f in thunks[1:]]
        first = call(thunks[0])
        return [first] + [f.result() for f in futures]

    def _predict(self, geom, code, R: np.ndarray, t: np.ndarray, config) -> np.ndarray:
        """Raw confidences in chunks of ``chunk`` poses (the last one shorter), as the serial loop has
        always made them; contiguous runs of chunks go to the workers.

        A row's float result depends (by an ulp) on the batch it is computed in, so the chunks, not
        the threads, fix the batches: any number of workers gives the serial scores bit for bit.
        """
        n = len(R)
        step = max(1, self.chunk)
        cuts = np.r_[np.arange(0, n, step), n]
        m = len(cuts) - 1
        workers = max(1, min(self.workers(config), m))
        groups = np.linspace(0, m, workers + 1).round().astype(int)

        def slices(g0: int, g1: int) -> np.ndarray:
            return np.concatenate([self.model.predict(geom, R[a:b], t[a:b], b - a, code)
                                   for a, b in zip(cuts[g0:g1], cuts[g0 + 1:g1 + 1])])

        thunks = [functools.partial(slices, g0, g1) for g0, g1 in zip(groups[:-1], groups[1:])]
        conf = np.concatenate(self._run(thunks, workers)).astype(np.float64)
        self.last_workers = workers
        return conf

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
            memo, mkey = ctx.target.memo, self._target_key(ctx)
            hit = memo.get(mkey)
            if hit is not None and hit[0] is tgt:       # the very target object of an earlier pair
                knn_tgt, parts = hit[1], hit[2]
                self.target_state_reuses += 1
            else:
                knn_tgt = parts = None
            geom = self.model.geometry(src, tgt, ctx.config.t, ctx.config.k, self.device,  # k, t: tunable
                                       vis=vis, margin=margin, knn_tgt=knn_tgt)
            if parts is None:
                parts = self.model.target_parts(geom)
                memo[mkey] = (tgt, geom.s2t.knn, parts)
            code = self.model.encode(geom, target_parts=parts)
        ctx.cache[key] = (geom, code)
        if timings is not None:
            timings["extract"] = (t1 - t0) * 1e3
            timings["encode"] = (time.perf_counter() - t1) * 1e3
        return ctx.cache[key]

    def _target_key(self, ctx) -> tuple:
        """Memo key of the target's neighbour grid and encodings (kept in the target Features' ``memo``
        beside its two-level features, for a keyframe or latched map): this model, t, k and device, so a
        changed parameter never sees another's state; the entry also names the two-level target it was
        built from, and is used only for that very object.
        """
        cfg = ctx.config
        return ("deep_pe/target", self._token, float(cfg.t), int(cfg.k), str(self.device))

    def raw_scores(self, candidates: Candidates, ctx, timings: dict | None = None) -> np.ndarray:
        """The network's confidence of every candidate (no head); ``timings`` gets extract / encode / score."""
        timings = {} if timings is None else timings
        if len(candidates) == 0:
            return np.zeros(0)
        geom, code = self.prepare(ctx, timings)
        t0 = time.perf_counter()
        conf = self._predict(geom, code, np.asarray(candidates.R), np.asarray(candidates.t), ctx.config)
        timings["score"] = (time.perf_counter() - t0) * 1e3
        return np.nan_to_num(conf, nan=0.0) if not np.isfinite(conf).all() else conf   # never NaN to a selector

    def score(self, candidates: Candidates, ctx, raw: np.ndarray | None = None) -> Scores:
        if len(candidates) == 0:
            return Scores(score=np.zeros(0), confidence=np.zeros(0))
        timings: dict = {}
        if raw is None:
            conf = self.raw_scores(candidates, ctx, timings)
        else:
            if len(raw) != len(candidates):
                raise ValueError(f"raw: {len(raw)} scores for {len(candidates)} candidates")
            conf = np.asarray(raw, np.float64)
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
    def screens_by_free_space(self) -> bool:
        """The trust head sees the free-space cue (Config.free_space_screen); the raw network does not."""
        return self.head is not None

    @property
    def has_free_space_stage(self) -> bool:
        return self.head is not None and self.head.vis_w is not None

    def chosen_confidence(self, confidence: float, violation: float | None) -> float:
        return confidence if self.head is None else self.head.with_visibility(confidence, violation)


__all__ = ["DeepPEEvaluator", "WeightsError"]
