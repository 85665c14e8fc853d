"""Feature-space nearest neighbours → putative correspondences (one per source keypoint)."""

from __future__ import annotations

import numpy as np

from .structures import Correspondences, Features


def _knn(A: np.ndarray, B: np.ndarray, k: int, chunk: int = 4096):
    """K smallest feature distances sqrt(2 − 2⟨a, b⟩) from each row of A to B (unit rows), blocked GEMM."""
    import torch

    k = min(k, len(B))
    idx = np.empty((len(A), k), dtype=np.int64)
    dist = np.empty((len(A), k), dtype=np.float32)
    At = torch.as_tensor(np.asarray(A, dtype=np.float32))
    Bt = torch.as_tensor(np.asarray(B, dtype=np.float32)).T.contiguous()
    with torch.no_grad():
        for s in range(0, len(A), chunk):
            sim = At[s:s + chunk] @ Bt
            if k == 1:
                best, nn = sim.max(dim=1, keepdim=True)
            else:
                best, nn = torch.topk(sim, k, dim=1, sorted=True)
            idx[s:s + chunk] = nn.numpy()
            dist[s:s + chunk] = torch.sqrt(torch.clamp(2.0 - 2.0 * best, min=0.0) + 1e-6).numpy()
    return idx, dist


def match(source: Features, target: Features, max_correspondences: int = 2500, mutual: bool = False,
          k_rel: int = 0, seed: int = 0) -> Correspondences:
    """Nearest target descriptor for every source keypoint (many-to-one allowed, as SC2-PCR does).

    With ``mutual`` only pairs that are each other's nearest neighbour survive. Above
    ``max_correspondences`` a seeded uniform subset is kept rather than the first rows, which would be
    spatially biased by the keypoint order. ``k_rel`` > 0 also keeps each source keypoint's k_rel feature
    neighbours for FS-TCD.
    """
    k = max(1, k_rel)
    idx, dist = _knn(source.fpfh, target.fpfh, k)
    src = np.arange(len(source), dtype=np.int64)
    tgt = idx[:, 0].copy()
    fd = dist[:, 0].copy()
    if mutual:
        back, _ = _knn(target.fpfh, source.fpfh, 1)
        keep = back[tgt, 0] == src
        src, tgt, fd = src[keep], tgt[keep], fd[keep]
    if len(src) > max_correspondences:
        keep = np.sort(np.random.default_rng(seed).choice(len(src), max_correspondences, replace=False))
        src, tgt, fd = src[keep], tgt[keep], fd[keep]
    return Correspondences(src_idx=src, tgt_idx=tgt, P=source.xyz[src], Q=target.xyz[tgt], fdist=fd,
                           knn_idx=idx if k_rel else None, knn_dist=dist if k_rel else None)
