"""Feature-space nearest neighbours → putative correspondences (one per source keypoint)."""

from __future__ import annotations

import numpy as np

from .structures import Correspondences, Features

CPU_CHUNK = 256       # rows per GEMM block on a CPU (a power of two: a multiple of the GEMM's row tile)
GPU_CHUNK = 4096


def _knn(A: np.ndarray, B: np.ndarray, k: int, chunk: int = 0, device: str = "cpu"):
    """K smallest feature distances sqrt(2 − 2⟨a, b⟩) from each row of A to B (unit rows), blocked GEMM
    on ``device`` (``auto`` = CUDA when torch sees one).

    ``chunk`` rows of A per block (0: by device). On a CPU, blocks of a few hundred rows keep the block's
    similarities in cache for the max / top-k; one block of the real 3DMatch pair's 2500 rows wrote and
    re-read 49 MB and made its matching about 10 ms slower. A row's floats depend on where it falls in the GEMM's
    row tiles; with blocks a multiple of the tile the tiles line up, so the result is the one-block one
    (``test_exact_speedups``; a CPU whose sgemm tiles rows by 3 or 6 would differ in the last bit).
    """
    import torch

    from .devices import resolve_device

    dev = resolve_device(device)
    chunk = int(chunk) or (CPU_CHUNK if dev.type == "cpu" else GPU_CHUNK)
    k = min(k, len(B))
    idx = np.empty((len(A), k), dtype=np.int64)
    dist = np.empty((len(A), k), dtype=np.float32)
    At = torch.as_tensor(np.asarray(A, dtype=np.float32), device=dev)
    Bt = torch.as_tensor(np.asarray(B, dtype=np.float32), device=dev).T.contiguous()
    with torch.no_grad():
        for s in range(0, len(A), chunk):
            sim = At[s:s + chunk] @ Bt
            if k == 1:
                best, nn = sim.max(dim=1, keepdim=True)
            else:
                best, nn = torch.topk(sim, k, dim=1, sorted=True)
            idx[s:s + chunk] = nn.cpu().numpy()
            dist[s:s + chunk] = torch.sqrt(torch.clamp(2.0 - 2.0 * best, min=0.0) + 1e-6).cpu().numpy()
    return idx, dist


def source_rows(n_src: int, max_correspondences: int, seed: int) -> np.ndarray:
    """The source keypoints that uniform matching keeps: all, or a seeded subset above the cap."""
    if n_src <= max_correspondences:
        return np.arange(n_src, dtype=np.int64)
    return np.sort(np.random.default_rng(seed).choice(n_src, max_correspondences, replace=False))


def _rows(f: Features, descriptor: str) -> np.ndarray:
    """The descriptor rows of ``f`` that matching compares: its FPFH, or its learned descriptor."""
    if descriptor == "fpfh":
        return f.fpfh
    if descriptor == "learned":
        if f.desc is None:
            raise ValueError("matching: the learned descriptor was not computed for these features")
        return f.desc
    raise ValueError(f"matching: unknown descriptor {descriptor!r}")


def union(a: Correspondences, b: Correspondences) -> Correspondences:
    """The matches of ``a`` and those of ``b`` that ``a`` does not already hold (two descriptors' opinions
    of the same source rows: where one descriptor is wrong the other is often right).
    """
    seen = set(zip(a.src_idx.tolist(), a.tgt_idx.tolist()))
    new = np.array([(s, t) not in seen for s, t in zip(b.src_idx.tolist(), b.tgt_idx.tolist())], bool)

    def cat(x, y):
        return None if x is None or y is None else np.concatenate([x, y[new]])

    return Correspondences(src_idx=cat(a.src_idx, b.src_idx), tgt_idx=cat(a.tgt_idx, b.tgt_idx), P=cat(a.P, b.P),
                           Q=cat(a.Q, b.Q), fdist=cat(a.fdist, b.fdist), knn_idx=cat(a.knn_idx, b.knn_idx),
                           knn_dist=cat(a.knn_dist, b.knn_dist))


SELECTIONS = ("uniform", "ratio", "twoway", "spread", "twoway_spread")
SPREAD_CELL_VOXELS = 10.0


def _rank_in_cell(cells: np.ndarray, key: np.ndarray) -> np.ndarray:
    """Rank of each row by ``key`` among the rows of its cell (0 = best of its cell)."""
    order = np.lexsort((key, cells))
    c = cells[order]
    first = np.r_[0, np.nonzero(c[1:] != c[:-1])[0] + 1]
    starts = np.repeat(first, np.diff(np.r_[first, len(c)]))
    rank = np.empty(len(c), np.int64)
    rank[order] = np.arange(len(c)) - starts
    return rank


def _keep_by_evidence(xyz: np.ndarray, ratio: np.ndarray, n: int, spread: bool, voxel: float) -> np.ndarray:
    """Indices of the ``n`` most distinctive matches (lowest Lowe ratio d1/d2); with ``spread`` the best
    of every 10-voxel cell of the source come first, so one textured corner cannot take every slot.
    """
    if spread and voxel > 0:
        key = np.floor((xyz - xyz.min(0)) / (SPREAD_CELL_VOXELS * voxel)).astype(np.int64)
        span = key.max(0) + 1
        cells = (key[:, 0] * span[1] + key[:, 1]) * span[2] + key[:, 2]
        order = np.lexsort((ratio, _rank_in_cell(cells, ratio)))
    else:
        order = np.argsort(ratio, kind="stable")
    return np.sort(order[:n])


def match(source: Features, target: Features, max_correspondences: int = 2500, mutual: bool = False,
          k_rel: int = 0, seed: int = 0, selection: str = "uniform", device: str = "cpu",
          descriptor: str = "fpfh") -> Correspondences:
    """Nearest target descriptor for every source keypoint (many-to-one allowed, as SC2-PCR does).

    With ``mutual`` only pairs that are each other's nearest neighbour survive. Above
    ``max_correspondences`` the ``selection`` decides which are kept: ``uniform`` = a seeded uniform
    subset (not the first rows, which would be spatially biased by the keypoint order); ``ratio`` = the
    lowest feature-distance ratio to the second-best match; ``twoway`` = target→source matches join the
    source→target ones before the ratio ranking; ``spread`` / ``twoway_spread`` rank within spatial
    cells first. ``k_rel`` > 0 also keeps each source keypoint's k_rel feature neighbours for FS-TCD.
    ``device``: where the descriptor GEMMs run (``cpu``, ``cuda``, ``auto``). ``descriptor``: ``fpfh`` or
    ``learned`` (``Features.desc``).
    """
    src_desc, tgt_desc = _rows(source, descriptor), _rows(target, descriptor)
    if selection not in SELECTIONS:
        raise ValueError(f"correspondence_selection: unknown {selection!r} (use {', '.join(SELECTIONS)})")
    n_src = len(source)
    if selection == "uniform" and not mutual:
        # The seeded uniform subset does not depend on the matches, so draw it first and match only
        # the rows that are kept (the same rows and matches as matching all, then sampling).
        rows = source_rows(n_src, max_correspondences, seed)
        idx, dist = _knn(src_desc[rows], tgt_desc, max(1, k_rel), device=device)
        return Correspondences(src_idx=rows, tgt_idx=idx[:, 0].copy(), P=source.xyz[rows], Q=target.xyz[idx[:, 0]],
                               fdist=dist[:, 0].copy(), knn_idx=idx if k_rel else None,
                               knn_dist=dist if k_rel else None)
    k = max(2 if selection != "uniform" else 1, k_rel)
    idx, dist = _knn(src_desc, tgt_desc, k, device=device)
    src = np.arange(n_src, dtype=np.int64)
    tgt = idx[:, 0].copy()
    fd = dist[:, 0].copy()
    ratio = dist[:, 0] / np.maximum(dist[:, 1], 1e-6) if idx.shape[1] > 1 else np.zeros(len(src), np.float32)
    two = selection.startswith("twoway")
    if mutual or two:
        back, bdist = _knn(tgt_desc, src_desc, 2 if two else 1, device=device)
    if mutual:
        keep = back[tgt, 0] == src
        src, tgt, fd, ratio = src[keep], tgt[keep], fd[keep], ratio[keep]
    elif two:
        # target→source matches that the source→target pass does not already hold
        t_all = np.arange(len(target), dtype=np.int64)
        s_back = back[:, 0]
        new = tgt[s_back] != t_all
        b_ratio = bdist[:, 0] / np.maximum(bdist[:, 1], 1e-6)
        src = np.r_[src, s_back[new]]
        tgt = np.r_[tgt, t_all[new]]
        fd = np.r_[fd, bdist[new, 0]]
        ratio = np.r_[ratio, b_ratio[new]]
    if len(src) > max_correspondences:
        if selection == "uniform":
            keep = np.sort(np.random.default_rng(seed).choice(len(src), max_correspondences, replace=False))
        else:
            keep = _keep_by_evidence(source.xyz[src], ratio, max_correspondences, selection.endswith("spread"),
                                     source.voxel_size)
        src, tgt, fd = src[keep], tgt[keep], fd[keep]
    return Correspondences(src_idx=src, tgt_idx=tgt, P=source.xyz[src], Q=target.xyz[tgt], fdist=fd,
                           knn_idx=idx[src] if k_rel else None, knn_dist=dist[src] if k_rel else None)
