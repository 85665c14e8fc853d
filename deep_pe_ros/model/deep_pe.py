"""The Deep-PE network: pose-aware attention (PAA) + pose confidence prediction (PCP).

For a candidate pose H (source → target), every coarse source point is moved by H and looks at its k
nearest *fine* target points; neighbours farther than t have their features zeroed, so they still take a
share of the softmax (logit 0) but add nothing (value 0). The same is done for the coarse target points
against the fine source points under H⁻¹. The residual "attended − own" feature of all 2·Nc coarse points
is max-pooled to one vector G and an MLP turns it into a confidence.

Speed comes from what does not depend on the pose, computed once per pair and reused for every candidate
(:meth:`DeepPENet.geometry` and :meth:`DeepPENet.encode`): the embedded features, the fine-level neighbour
grids, the K/V projections and — at inference — the whole table of query·key logits, so a pose costs one
radius-limited kNN, a gather of logits and a weighted sum of values (``embedding_bag``) over the
neighbours that are within t only. Work is done in chunks of poses so memory stays bounded, and every
pose is scored independently of the others in the chunk (eval mode), so batched = one by one.

Additions to the paper-faithful minimum, both switchable (``Arch.geo``, stored in the weights file):
* a per-head logit bias from two pose-dependent, frame-invariant numbers per neighbour — its distance
  after the pose (in units of t) and the cosine between the moved query normal and the neighbour normal;
* a per-point term added to the residual, linear in [share of the k neighbours within t, their mean
  distance/t, their mean normal cosine]; it is zero for points with no neighbour within t.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass, fields
from typing import Optional

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .extractor import KINDS, FPFHExtractor, TwoLevel

MIXERS = ("paa", "nn_residual")
LOGIT_CLAMP = 30.0
VIS_DIM = 8                 # 4 numbers per direction (visibility_features)


@dataclass
class Arch:
    """Architecture hyper-parameters; stored in (and restored from) the weights file."""

    d: int = 256
    heads: int = 4
    k: int = 16
    coarse_points: int = 256
    fine_points: int = 2048
    feature_kind: str = "fpfh_ms"
    coarse_voxel_factor: float = 2.0
    coarse_fpfh_factor: float = 10.0
    fine_spacing_factor: float = 1.5
    mixer: str = "paa"          # "paa" or "nn_residual" (ablation: nearest neighbour's feature − own)
    geo: bool = True            # distance / normal terms (module docstring)
    hidden: tuple = (64, 16)    # PCP MLP widths after d
    dropout: float = 0.5
    visibility: bool = False    # free-space channel beside the pooled residual (see visibility_features)
    vis_margin_factor: float = 2.0   # "clearly in front" = more than this many voxels
    vis_window: int = 2              # range-image min window of the free-space test

    def __post_init__(self):
        self.hidden = tuple(int(h) for h in self.hidden)
        if self.d % self.heads:
            raise ValueError(f"d={self.d} is not divisible by heads={self.heads}")
        if self.mixer not in MIXERS:
            raise ValueError(f"mixer must be one of {', '.join(MIXERS)}, not {self.mixer!r}")
        if self.feature_kind not in KINDS:
            raise ValueError(f"feature_kind must be one of {', '.join(KINDS)}, not {self.feature_kind!r}")
        if self.k < 1:
            raise ValueError("k must be >= 1")

    def to_dict(self) -> dict:
        out = asdict(self)
        out["hidden"] = list(self.hidden)
        return out

    @classmethod
    def from_dict(cls, d: dict) -> "Arch":
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown architecture fields {sorted(unknown)}")
        return cls(**d)

    def extractor(self) -> FPFHExtractor:
        return FPFHExtractor(self.coarse_points, self.fine_points, self.feature_kind,
                             self.coarse_voxel_factor, self.coarse_fpfh_factor, self.fine_spacing_factor)


class RadiusKNN:
    """The ≤ k nearest of a fixed point set within radius r of each query, on a hashed grid.

    Built once per pair: cells of side r/2; each cell keeps the list of points that can lie within r of
    a query inside it (CSR layout, no padding). A query costs one ``searchsorted`` plus a few dozen
    distances, runs on any torch device, and costs almost nothing where no point is within r (most
    queries of a wrong pose). Measured 2–3× faster than a scipy KD-tree (with distance bound) here.
    """

    SUB = 2                 # cells per radius
    DENSE_MAX = 1 << 23     # largest grid (cells) that gets a dense lookup table (32 MB of int32)

    def __init__(self, points: Tensor, radius: float, k: int):
        self.r = float(radius)
        self.k = int(k)
        dev = points.device
        pts = points.float()
        self.m = len(pts)
        g = self.g = self.r / self.SUB
        if self.m == 0:
            self.keys = torch.zeros(0, dtype=torch.long, device=dev)
            return
        self.origin = pts.min(0).values - self.r - g
        cell = torch.floor((pts - self.origin) / g).long()              # ≥ SUB + 1 on every axis
        self.dims = cell.max(0).values + self.SUB + 2
        if float(self.dims.double().prod()) > 2.0 ** 62:
            raise ValueError("point extent too large for the neighbour grid at this radius")
        span = torch.arange(-self.SUB, self.SUB + 1, device=dev)
        off = torch.stack(torch.meshgrid(span, span, span, indexing="ij"), -1).reshape(1, -1, 3)
        cand = cell[:, None, :] + off                                    # cells that may hold a query
        lo = self.origin + cand.float() * g
        gap = (lo - pts[:, None]).clamp(min=0) + (pts[:, None] - lo - g).clamp(min=0)
        keep = (gap * gap).sum(-1) <= self.r * self.r                    # cell box within r of the point
        pid = torch.arange(self.m, device=dev)[:, None].expand(-1, off.shape[1])[keep]
        key = self._key(cand[keep])
        key, order = torch.sort(key, stable=True)                        # points stay ascending per cell
        self.pid = pid[order]
        self.keys, self.counts = torch.unique_consecutive(key, return_counts=True)
        self.start = torch.cumsum(self.counts, 0) - self.counts
        self.xyz = pts[self.pid].contiguous()
        # A dense cell → list table when the grid is small (indoor: ~10⁶ cells); else binary search.
        self.lut = None
        ncell = int(self.dims.prod())
        if ncell <= self.DENSE_MAX:
            self.lut = torch.full((ncell,), -1, dtype=torch.int32, device=dev)
            self.lut[self.keys] = torch.arange(len(self.keys), dtype=torch.int32, device=dev)

    def _key(self, c: Tensor) -> Tensor:
        return (c[..., 0] * self.dims[1] + c[..., 1]) * self.dims[2] + c[..., 2]

    def query(self, x: Tensor):
        """Neighbour pairs (query row, point index, squared distance), grouped by ascending row.

        Only pairs within r are returned, at most k per row (the k nearest); order inside a row is
        unspecified.
        """
        dev = x.device
        empty = (torch.zeros(0, dtype=torch.long, device=dev),) * 2 + (torch.zeros(0, device=dev),)
        if self.m == 0 or len(x) == 0:
            return empty
        c = torch.floor((x - self.origin) / self.g).long()
        inside = ((c >= 0) & (c < self.dims)).all(-1)
        if self.lut is not None:
            slot = _take(self.lut, torch.where(inside, self._key(c), torch.zeros_like(c[:, 0])))
            hq = torch.nonzero(inside & (slot >= 0)).squeeze(1)
            ph = _take(slot, hq).long()
        else:
            key = torch.where(inside, self._key(c), torch.full_like(c[:, 0], -1))
            pos = torch.searchsorted(self.keys, key).clamp(max=len(self.keys) - 1)
            hq = torch.nonzero(inside & (_take(self.keys, pos) == key)).squeeze(1)
            ph = _take(pos, hq)
        if len(hq) == 0:
            return empty
        cnt = _take(self.counts, ph)
        qid = torch.repeat_interleave(hq, cnt)
        ent = torch.repeat_interleave(_take(self.start, ph) - (torch.cumsum(cnt, 0) - cnt), cnt)
        ent = ent + torch.arange(len(ent), device=dev)
        diff = _take(x, qid) - _take(self.xyz, ent)
        d2 = (diff * diff).sum(-1)
        v = torch.nonzero(d2 <= self.r * self.r).squeeze(1)
        rows, cols, d2 = _take(qid, v), _take(self.pid, _take(ent, v)), _take(d2, v)
        n = torch.bincount(rows, minlength=len(x))
        if bool((n > self.k).any()):       # rare: keep the k nearest of crowded rows
            crowd = torch.nonzero(_take(n > self.k, rows)).squeeze(1)
            rc = _take(rows, crowd)
            order = torch.argsort(rc.double() * 4.0 + _take(d2, crowd).double() / (self.r * self.r))
            per = torch.bincount(rc, minlength=len(x))
            rowpos = torch.cumsum(per, 0) - per                          # first slot of each row
            rank = torch.arange(len(crowd), device=dev) - _take(rowpos, _take(rc, order))
            keepm = torch.ones(len(rows), dtype=torch.bool, device=dev)
            keepm[crowd] = False
            keepm[_take(crowd, _take(order, torch.nonzero(rank < self.k).squeeze(1)))] = True
            keep = torch.nonzero(keepm).squeeze(1)
            rows, cols, d2 = _take(rows, keep), _take(cols, keep), _take(d2, keep)
        return rows, cols, d2


class KDTreeKNN:
    """Same answers as :class:`RadiusKNN` from a scipy KD-tree: cheaper to build, slower to query.

    Training builds the neighbour structure every step for only ~10⁴ queries, where building the grid
    would dominate; inference builds once per pair and queries ~10⁵ times, where the grid wins.
    """

    def __init__(self, points: Tensor, radius: float, k: int):
        from scipy.spatial import cKDTree

        self.r, self.k, self.m = float(radius), int(k), len(points)
        self.tree = cKDTree(points.detach().cpu().numpy().astype(np.float64)) if self.m else None

    def query(self, x: Tensor):
        dev = x.device
        if self.m == 0 or len(x) == 0:
            return (torch.zeros(0, dtype=torch.long, device=dev),) * 2 + (torch.zeros(0, device=dev),)
        kk = min(self.k, self.m)
        dist, idx = self.tree.query(x.detach().cpu().numpy().astype(np.float64), k=kk,
                                    distance_upper_bound=self.r * (1 + 1e-6))
        dist, idx = dist.reshape(len(x), kk), idx.reshape(len(x), kk)
        rr, cc = np.nonzero(idx < self.m)
        keep = dist[rr, cc] ** 2 <= self.r * self.r
        rr, cc = rr[keep], cc[keep]
        return (torch.as_tensor(rr, dtype=torch.long, device=dev),
                torch.as_tensor(idx[rr, cc], dtype=torch.long, device=dev),
                torch.as_tensor(dist[rr, cc] ** 2, dtype=x.dtype, device=dev))


KNN = {"grid": RadiusKNN, "kdtree": KDTreeKNN}


@dataclass
class Side:
    """One direction of the pair: coarse points of cloud A querying fine points of cloud B."""

    cxyz: Tensor          # (Nc, 3) coarse points of A
    cnorm: Tensor         # (Nc, 3)
    cdesc: Tensor         # (Nc, Dc)
    fnorm: Tensor         # (Mf, 3) fine normals of B
    fdesc: Tensor         # (Mf, Df)
    knn: object           # RadiusKNN or KDTreeKNN over B's fine points


@dataclass
class PairGeometry:
    """Pose- and parameter-independent tensors of one pair (cache it; see DeepPENet.geometry)."""

    s2t: Side
    t2s: Side
    t: float
    vis: Optional[object] = None      # visibility.PairVisibility (range images) or None
    margin: float = 0.0               # free-space margin (m)


@dataclass
class SideCode:
    """Parameter-dependent, pose-independent encodings of one side (DeepPENet.encode)."""

    Q: Tensor                   # (Nc, H, dh) queries of A's coarse points
    K: Tensor                   # (Mf, H, dh) keys of B's fine points
    values: Tensor              # (H, Mf + Nc + 3, dh): B's values, then A's own features, then geo rows
    neg_sorted: Optional[Tensor]  # (Nc, d) −F sorted descending per channel (inference only)
    neg_order: Optional[Tensor]   # (Nc, d) the point of each sorted entry
    neg: Tensor                 # (Nc, d) −F
    table: Optional[Tensor]     # (Nc·Mf, H) precomputed logits (inference only)


def _take(a: Tensor, idx: Tensor) -> Tensor:
    """``a[idx]`` along dim 0; index_select is several times faster than advanced indexing on CPU."""
    return a.index_select(0, idx)


def _index_amax(out: Tensor, index: Tensor, src: Tensor) -> Tensor:
    """``out`` with row index[i] raised to max(out, src[i]) channel-wise (differentiable)."""
    with warnings.catch_warnings():     # "index_reduce() is in beta": it is exactly what we need
        warnings.simplefilter("ignore", UserWarning)
        return out.index_reduce(0, index, src, "amax", include_self=True)


def _segment_sum(values: Tensor, rows: Tensor, n: int) -> Tensor:
    out = values.new_zeros((n,) + values.shape[1:])
    return out.index_add(0, rows, values)


class DeepPENet(nn.Module):
    """PAA + PCP over two-level features (see the module docstring)."""

    def __init__(self, arch: Arch):
        super().__init__()
        self.arch = arch
        d, h = arch.d, arch.heads
        ext = arch.extractor()
        self.embed_coarse = nn.Linear(ext.coarse_dim, d)
        self.embed_fine = nn.Linear(ext.fine_dim, d)
        self.wq = nn.Linear(d, d, bias=False)
        self.wk = nn.Linear(d, d, bias=False)
        self.wv = nn.Linear(d, d, bias=False)
        if arch.geo:
            self.geo_logit = nn.Linear(2, h)
            self.geo_point = nn.Linear(3, d, bias=False)
        layers = []
        width = d + (VIS_DIM if arch.visibility else 0)
        for hid in arch.hidden:
            layers += [nn.Linear(width, hid), nn.BatchNorm1d(hid), nn.LeakyReLU(0.1), nn.Dropout(arch.dropout)]
            width = hid
        layers.append(nn.Linear(width, 1))
        self.head = nn.Sequential(*layers)

    # ---- once per pair ---------------------------------------------------------------------------
    @staticmethod
    def geometry(src: TwoLevel, tgt: TwoLevel, t: float, k: int, device="cpu", knn: str = "grid",
                 vis=None, margin: float = 0.0, knn_tgt=None) -> PairGeometry:
        """Tensors and neighbour structures of a pair; independent of the poses and the parameters.

        ``vis`` (a ``visibility.PairVisibility``) and ``margin`` feed the visibility channel.
        ``knn_tgt``: a neighbour structure over ``tgt``'s fine points built earlier (:meth:`fine_knn`) for
        the same ``t``, ``k`` and device, so an unchanged target's grid is built once.
        """
        def T(a):
            return torch.as_tensor(np.asarray(a, dtype=np.float32), device=device)

        def side(a: TwoLevel, b: TwoLevel, b_knn=None) -> Side:
            return Side(cxyz=T(a.coarse_xyz), cnorm=T(a.coarse_normals), cdesc=T(a.coarse_desc),
                        fnorm=T(b.fine_normals), fdesc=T(b.fine_desc),
                        knn=b_knn if b_knn is not None else DeepPENet.fine_knn(b, t, k, device, knn))

        return PairGeometry(s2t=side(src, tgt, knn_tgt), t2s=side(tgt, src), t=float(t), vis=vis,
                            margin=float(margin))

    @staticmethod
    def fine_knn(b: TwoLevel, t: float, k: int, device="cpu", knn: str = "grid"):
        """The neighbour structure over a cloud's fine points that the other cloud's coarse points query."""
        return KNN[knn](torch.as_tensor(np.asarray(b.fine_xyz, dtype=np.float32), device=device), t, k)

    def encode_coarse(self, cdesc: Tensor) -> tuple:
        """The parts of a side's code that depend only on cloud A's coarse points: (Fc, Q, −Fc sorted
        descending per channel and its order; the last two only when gradients are off).
        """
        a = self.arch
        Fc = self.embed_coarse(cdesc)
        Q = self.wq(Fc).view(-1, a.heads, a.d // a.heads)
        neg_sorted = neg_order = None
        if not torch.is_grad_enabled():     # many poses: pre-sort for _isolated_max's shortcut
            neg_sorted, neg_order = torch.sort(-Fc, dim=0, descending=True)
        return Fc, Q, neg_sorted, neg_order

    def encode_fine(self, fdesc: Tensor) -> tuple:
        """The parts that depend only on cloud B's fine points: keys and values (K, V)."""
        a = self.arch
        # The fine embedding is linear, so W^K·(W_f x + b_f) is applied as one folded (d × Df) map: the
        # same function, ~8x fewer multiply-adds on the 2048 fine points (the bulk of a training step).
        We, be = self.embed_fine.weight, self.embed_fine.bias
        K = F.linear(fdesc, self.wk.weight @ We, self.wk.weight @ be).view(-1, a.heads, a.d // a.heads)
        V = F.linear(fdesc, self.wv.weight @ We, self.wv.weight @ be) if a.mixer == "paa" else \
            F.linear(fdesc, We, be)
        return K, V

    def _encode_side(self, s: Side, coarse: Optional[tuple] = None, fine: Optional[tuple] = None) -> SideCode:
        """``coarse`` / ``fine``: :meth:`encode_coarse` of s.cdesc and :meth:`encode_fine` of s.fdesc when
        already made (an unchanged target's); the code is the same either way, bit for bit.
        """
        a = self.arch
        dh = a.d // a.heads
        Fc, Q, neg_sorted, neg_order = coarse if coarse is not None else self.encode_coarse(s.cdesc)
        K, V = fine if fine is not None else self.encode_fine(s.fdesc)
        geo = self.geo_point.weight.t() if a.geo else Fc.new_zeros(3, a.d)
        # One value table per head and side: B's values, A's own features, the geo map's three rows.
        values = torch.cat([V, Fc, geo]).view(-1, a.heads, dh).transpose(0, 1).contiguous()
        table = None
        if not torch.is_grad_enabled() and a.mixer == "paa":
            table = torch.einsum("ihc,jhc->ijh", Q, K).reshape(-1, a.heads) / math.sqrt(dh)
            if a.geo:
                table += self.geo_logit.bias
        return SideCode(Q=Q, K=K, values=values, neg_sorted=neg_sorted, neg_order=neg_order, neg=-Fc,
                        table=table)

    def target_parts(self, geom: PairGeometry) -> tuple:
        """The target-only parts of a pair's code: :meth:`encode_fine` of its fine points (the source side
        queries them) and :meth:`encode_coarse` of its coarse points (the target side's queries).
        """
        return self.encode_fine(geom.s2t.fdesc), self.encode_coarse(geom.t2s.cdesc)

    def encode(self, geom: PairGeometry, target_parts: Optional[tuple] = None):
        """Embeddings and projections of a pair (with the logit table when gradients are off).

        ``target_parts``: :meth:`target_parts` kept from an earlier pair with the same target.
        """
        fine_t, coarse_t = target_parts if target_parts is not None else self.target_parts(geom)
        return self._encode_side(geom.s2t, fine=fine_t), self._encode_side(geom.t2s, coarse=coarse_t)

    # ---- per pose ----------------------------------------------------------------------------------
    def _side(self, s: Side, code: SideCode, X: Tensor, N: Tensor, t: float) -> Tensor:
        """Max-pooled residual (B, d) of one side for moved coarse points X and normals N (B, Nc, 3)."""
        a = self.arch
        H, dh = a.heads, a.d // a.heads
        B, Nc = X.shape[:2]
        Mf = len(s.fnorm)
        n = B * Nc
        dev = X.device
        rows, cols, d2 = s.knn.query(X.reshape(-1, 3))
        cnt = torch.bincount(rows, minlength=n)
        # Only points with a neighbour within t get a bag; an isolated point's residual is just −F_i
        # (pose-independent), handled by _isolated_max.
        isolated = (cnt == 0).view(B, Nc)
        G = self._isolated_max(code, isolated)
        ne = torch.nonzero(cnt > 0).squeeze(1)                   # rows with neighbours, ascending
        nr = len(ne)
        if nr == 0:
            return G
        cnt_ne = _take(cnt, ne)
        cr = torch.repeat_interleave(torch.arange(nr, device=dev), cnt_ne)   # compact row of each entry
        i_ne = ne % Nc                                            # coarse point of each compact row
        if a.geo:
            u = torch.sqrt(d2.clamp(min=0)) / t
            cos = (_take(N.reshape(-1, 3), rows) * _take(s.fnorm, cols)).sum(-1)
        if a.mixer == "paa":
            i = _take(i_ne, cr)
            if code.table is not None:
                logit = _take(code.table, i * Mf + cols)          # geo bias already folded in
            else:
                logit = (_take(code.Q, i) * _take(code.K, cols)).sum(-1) / math.sqrt(dh)
                if a.geo:
                    logit = logit + self.geo_logit.bias
            if a.geo:
                gw = self.geo_logit.weight                            # (H, 2): per-head weights of u, cos
                logit = torch.addcmul(torch.addcmul(logit, u[:, None], gw[:, 0]), cos[:, None], gw[:, 1])
            # Softmax over the k slots: the ones beyond t (or missing) hold zero features, i.e. logit 0
            # and value 0, so they appear only in the denominator (k − count times exp(0)). Logits are
            # clamped to ±LOGIT_CLAMP so exp needs no running max and the denominator stays > 0.
            e = torch.exp(logit.clamp(-LOGIT_CLAMP, LOGIT_CLAMP))
            den = _segment_sum(e, cr, nr) + (a.k - cnt_ne)[:, None].to(e.dtype)
            w = e / _take(den, cr)
            nb_cr, nb_cols, nbc = cr, cols, cnt_ne
        else:   # nn_residual: only the nearest fine neighbour within t, weight 1
            with torch.no_grad():
                dmin = d2.new_full((nr,), float("inf")).scatter_reduce(0, cr, d2, "amin")
                cand = torch.nonzero(d2 <= _take(dmin, cr)).squeeze(1)
                first = torch.full((nr,), len(rows), device=dev, dtype=torch.long)
                pick = first.scatter_reduce(0, _take(cr, cand), cand, "amin")
            nb_cr, nb_cols = torch.arange(nr, device=dev), _take(cols, pick)
            nbc = torch.ones_like(cnt_ne)
            w = X.new_ones(nr, H)
        # Bag r (one per head, same entries, head-specific weights and value table) holds: the weighted
        # neighbour values, the row's own feature with weight −1 and (geo) the three rows of the geo map
        # weighted by the row's statistics — so embedding_bag writes "attended − own + geo" directly.
        extra = 4 if a.geo else 1
        L = nbc + extra
        offsets = torch.cumsum(L, 0) - L                          # (nr,) first entry of each bag
        p = torch.arange(len(nb_cr), device=dev) - _take(torch.cumsum(nbc, 0) - nbc, nb_cr)
        pos_self = offsets + nbc
        pos_list = [_take(offsets, nb_cr) + p, pos_self]
        idx_list = [nb_cols, Mf + i_ne]
        w_list = [w, X.new_full((nr, H), -1.0)]
        if a.geo:
            cf = cnt_ne.to(X.dtype)
            stats = torch.stack([cf / a.k, _segment_sum(u, cr, nr) / cf, _segment_sum(cos, cr, nr) / cf], -1)
            g = torch.arange(3, device=dev)
            pos_list.append((pos_self[:, None] + 1 + g).reshape(-1))
            idx_list.append((Mf + Nc + g).repeat(nr))
            w_list.append(stats.reshape(-1, 1).expand(-1, H))
        pos = torch.cat(pos_list)
        inv = torch.empty_like(pos).index_put_((pos,), torch.arange(len(pos), device=dev))  # slot → source
        idx = _take(torch.cat(idx_list), inv)
        psw = _take(torch.cat(w_list), inv).t().contiguous()                                    # (H, total)
        res = torch.cat([F.embedding_bag(idx, code.values[h], offsets, mode="sum", per_sample_weights=psw[h])
                         for h in range(H)], 1)
        return _index_amax(G, ne // Nc, res)

    @staticmethod
    def _isolated_max(code: SideCode, isolated: Tensor, rounds=(8, 32, 128)) -> Tensor:
        """Per pose, the channel-wise max of −F over its isolated points (−inf where none), (B, d).

        Training (few poses): a dense masked max. Inference: poses with few isolated points (high
        overlap) reduce over just those points; for the others, −F is sorted per channel once per pair,
        so the max is the first isolated entry in that order — the first ``rounds[0]`` entries settle
        almost every channel, and only unsettled ones are searched deeper.
        """
        ninf = code.neg.new_tensor(float("-inf"))
        if code.neg_sorted is None:
            return torch.where(isolated[:, :, None], code.neg[None], ninf).amax(1)
        nc, d = code.neg_sorted.shape
        B = isolated.shape[0]
        few = isolated.sum(1) * 4 < nc                                             # < 25 % isolated
        T = min(rounds[0], nc)
        hit = _take(isolated.t(), code.neg_order[:T].reshape(-1)).view(T, d, B)     # (T, d, B)
        out = torch.where(hit, code.neg_sorted[:T, :, None], ninf).amax(0).t()      # sorted: max = first
        if bool(few.any()):
            bi = torch.nonzero(isolated & few[:, None])                              # (m, 2): pose, point
            direct = _index_amax(out.new_full((B, d), float("-inf")), bi[:, 0], _take(code.neg, bi[:, 1]))
            out = torch.where(few[:, None], direct, out)
        todo = torch.nonzero((~hit.any(0).t()) & (isolated.any(1) & ~few)[:, None])  # (u, 2): pose, channel
        lo = T
        for hi in list(rounds[1:]) + [nc]:
            if len(todo) == 0 or lo >= nc:
                break
            hi = min(hi, nc)
            b, c = todo[:, 0], todo[:, 1]
            flat = (torch.arange(lo, hi, device=c.device)[:, None] * d + c).reshape(-1)   # (j·u,) entries
            pts = _take(code.neg_order.reshape(-1), flat).view(hi - lo, -1)
            h = _take(isolated.reshape(-1), (b * nc + pts).reshape(-1)).view(hi - lo, -1)
            val = torch.where(h, _take(code.neg_sorted.reshape(-1), flat).view(hi - lo, -1), ninf).amax(0)
            out = out.index_put((b, c), val)
            todo = _take(todo, torch.nonzero(~h.any(0)).squeeze(1))
            lo = hi
        return out

    def forward(self, geom: PairGeometry, code, R: Tensor, t: Tensor) -> Tensor:
        """Logits (B,) of poses R (B, 3, 3), t (B, 3) mapping source → target."""
        c_s2t, c_t2s = code
        s, r = geom.s2t, geom.t2s
        Rt = R.transpose(1, 2)
        Xs = torch.matmul(s.cxyz, Rt) + t[:, None, :]             # source coarse → target frame
        Ns = torch.matmul(s.cnorm, Rt)
        Xt = torch.matmul(r.cxyz - t[:, None, :], R)              # target coarse → source frame (H⁻¹)
        Nt = torch.matmul(r.cnorm, R)
        pooled = []
        if len(s.cxyz):
            pooled.append(self._side(s, c_s2t, Xs, Ns, geom.t))
        if len(r.cxyz):
            pooled.append(self._side(r, c_t2s, Xt, Nt, geom.t))
        if not pooled:
            return R.new_zeros(len(R))
        G = pooled[0] if len(pooled) == 1 else torch.maximum(pooled[0], pooled[1])
        if self.arch.visibility:
            G = torch.cat([G, self.visibility_features(geom, R, t)], 1)
        return self.head(G).squeeze(-1)

    @staticmethod
    def visibility_features(geom: PairGeometry, R: Tensor, t: Tensor) -> Tensor:
        """Per pose, the mean over coarse points of each side's per-point free-space channel (B, 8).

        Per point under the pose: is it clearly in front of the other sensor's observed range (a
        violation), within the margin (agreement), observable at all, and its signed gap in margins
        (clipped to ±4). Mean-pooled, not max-pooled: a share is the evidence, one noisy point is not.
        The violation share enters as log1p(100·v)/log(101), so 0.1 % and 5 % are far apart. All zero
        without range images (no sensor model), which training also shows the network.
        """
        B = len(R)
        out = R.new_zeros(B, VIS_DIM)
        if geom.vis is None or B == 0:
            return out
        Rn = R.detach().cpu().double().numpy()
        tn = t.detach().cpu().double().numpy()
        m = max(geom.margin, 1e-9)
        cols = []
        for pts, inverse in ((geom.s2t.cxyz, False), (geom.t2s.cxyz, True)):
            gap, known = geom.vis.point_gaps(pts, Rn, tn, inverse=inverse)
            n = max(gap.shape[1], 1)
            kf = known.float()
            viol = ((gap > m).float() * kf).sum(1) / n
            agree = ((gap.abs() <= m).float() * kf).sum(1) / n
            mean_gap = ((gap / m).clamp(-4.0, 4.0) * kf).sum(1) / (4.0 * n)
            cols += [torch.log1p(100.0 * viol) / math.log(101.0), agree, kf.sum(1) / n, mean_gap]
        return torch.stack(cols, 1).to(device=R.device, dtype=R.dtype)

    @torch.no_grad()
    def predict(self, geom: PairGeometry, R, t, chunk: int = 128, code=None) -> np.ndarray:
        """Sigmoid confidences (S,) of many poses, in eval mode and in chunks of ``chunk`` poses."""
        was = self.training
        self.eval()
        try:
            dev = geom.s2t.cxyz.device
            R = torch.as_tensor(np.asarray(R, np.float32), device=dev).reshape(-1, 3, 3)
            t = torch.as_tensor(np.asarray(t, np.float32), device=dev).reshape(-1, 3)
            if code is None or code[0].neg_sorted is None:    # none, or made with gradients on: the
                code = self.encode(geom)                        # fast inference tables are missing
            out = [torch.sigmoid(self(geom, code, R[i:i + chunk], t[i:i + chunk]))
                   for i in range(0, len(R), max(1, int(chunk)))]
            return torch.cat(out).cpu().numpy() if out else np.zeros(0, np.float32)
        finally:
            self.train(was)


def clip_gradients(model: nn.Module, max_norm: float) -> float:
    """Gradient-norm clipping (here so that train.py need not touch torch.nn)."""
    return float(nn.utils.clip_grad_norm_(model.parameters(), max_norm))
