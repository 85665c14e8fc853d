"""A learned local descriptor for matching: a small patch network over each keypoint's neighbourhood.

Every input is rotation-invariant and scaled by the voxel, so one model serves 2 mm objects, 5 cm rooms
and 30 cm streets. For keypoint i with oriented normal n_i and each of its ``k`` nearest keypoints j within
``radius_factor`` voxels (d = p_j − p_i, R = radius):

    |d| / R,  (d · n_i) / R,  n_i · n_j,  (d / |d|) · n_j,  FPFH_j (33)

A shared MLP lifts each neighbour, max- and mean-pooling summarise the patch, and a head maps the summary
and the keypoint's own FPFH to a unit ``dim``-vector. Dot products of vectors that rotate together do not
change under a rigid motion, so the descriptor is invariant by construction (``test_descriptor.py``).

It is trained on generated pairs only (``training/train_descriptor.py``). Only the rows that are matched
are described (the source's seeded subset, every target keypoint), on the ``device`` parameter's device.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from .clouds import CloudError

GEOMETRY_CHANNELS = 4
FPFH_CHANNELS = 33
DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "descriptor.pt"


def patch_geometry(xyz: np.ndarray, normals: np.ndarray, voxel: float, rows: Optional[np.ndarray], k: int,
                   radius_factor: float):
    """The geometric channels (m, k, 4) float32 of each row's patch, the neighbours' indices (m, k) and a
    mask (m, k) of the neighbours within the radius (a missing neighbour repeats the centre, masked).
    """
    from scipy.spatial import cKDTree

    xyz = np.asarray(xyz, np.float64)
    rows = np.arange(len(xyz)) if rows is None else np.asarray(rows, np.int64)
    R = float(radius_factor) * float(voxel)
    k = int(min(k, len(xyz)))
    dist, nn = cKDTree(xyz).query(xyz[rows], k=k, distance_upper_bound=R, workers=-1)
    dist = dist.reshape(len(rows), k)
    nn = nn.reshape(len(rows), k)
    mask = nn < len(xyz)
    nn = np.where(mask, nn, rows[:, None])
    # float32 from here (the offsets are taken before rounding, so far-away LiDAR points lose nothing)
    x32 = np.asarray(xyz, np.float32)
    d = (x32[nn] - x32[rows][:, None, :]) * np.float32(1.0 / R)
    n32 = np.asarray(normals, np.float32)
    n_i = n32[rows][:, None, :]
    n_j = n32[nn]
    rho = (np.where(mask, dist, 0.0) / R).astype(np.float32)
    along = np.einsum("mkc,mkc->mk", d, n_j)
    geo = np.stack([rho, np.einsum("mkc,mkc->mk", d, np.broadcast_to(n_i, d.shape)),
                    np.einsum("mkc,mkc->mk", n_j, np.broadcast_to(n_i, n_j.shape)),
                    np.where(rho > 1e-7, along / np.maximum(rho, 1e-7), 0.0)], axis=-1).astype(np.float32)
    geo[~mask] = 0.0
    return geo, nn, mask


def patch_inputs(xyz: np.ndarray, normals: np.ndarray, fpfh: np.ndarray, voxel: float, rows: Optional[np.ndarray],
                 k: int, radius_factor: float):
    """(m, k, 4 + 33) float32 neighbour channels and the (m, k) mask: the training form of a patch."""
    geo, nn, mask = patch_geometry(xyz, normals, voxel, rows, k, radius_factor)
    x = np.concatenate([geo, np.asarray(fpfh, np.float32)[nn]], axis=-1)
    x[~mask] = 0.0
    return x, mask


def _torch():
    import torch

    return torch


def build_network(dim: int = 32, width: int = 64):
    """The patch network (a ``torch.nn.Module``): forward(x (m,k,C), mask (m,k), centre FPFH (m,33))."""
    torch = _torch()
    nn = torch.nn

    class PatchNet(nn.Module):
        def __init__(self):
            super().__init__()
            c = GEOMETRY_CHANNELS + FPFH_CHANNELS
            self.local = nn.Sequential(nn.Linear(c, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU(),
                                       nn.Linear(width, 2 * width))
            self.head = nn.Sequential(nn.Linear(4 * width + FPFH_CHANNELS, 2 * width), nn.ReLU(),
                                      nn.Linear(2 * width, dim))

        def forward(self, x, mask, centre):
            return self.pool(self.local(x), mask, centre)

        def pool(self, h, mask, centre):
            m = mask.unsqueeze(-1)
            h_max = h.masked_fill(~m, float("-inf")).amax(1)
            h_mean = (h * m).sum(1) / m.sum(1).clamp(min=1)
            out = self.head(torch.cat([h_max, h_mean, centre], dim=-1))
            return torch.nn.functional.normalize(out, dim=-1)

        def forward_indexed(self, geo, nn_idx, mask, fpfh, centre_rows):
            """``forward`` of the patches without gathering 33 FPFH channels per neighbour: the first layer
            is linear, so the FPFH part of it is applied once per keypoint and then gathered (the same
            function; 3–4x less work on a CPU).
            """
            first = self.local[0]
            w_geo, w_fpfh = first.weight[:, :GEOMETRY_CHANNELS], first.weight[:, GEOMETRY_CHANNELS:]
            proj = fpfh @ w_fpfh.T
            h = geo @ w_geo.T + proj[nn_idx] + first.bias
            for layer in list(self.local)[1:]:
                h = layer(h)
            return self.pool(h, mask, fpfh[centre_rows])

    return PatchNet()


def weights_path(path: Optional[str] = None) -> Path:
    """The weights file a ``descriptor_weights`` value names (empty: the shipped ``descriptor.pt``)."""
    return Path(path) if path else DEFAULT_WEIGHTS


class LearnedDescriptor:
    """A trained patch network and the patch geometry it was trained with, ready to describe keypoints."""

    def __init__(self, path: Optional[str] = None, device: str = "cpu"):
        torch = _torch()

        path = weights_path(path)
        if not path.is_file():
            raise CloudError(f"descriptor weights not found: {path}")
        blob = torch.load(path, map_location="cpu", weights_only=True)
        meta = blob["meta"]
        net = build_network(int(meta["dim"]), int(meta["width"]))
        net.load_state_dict(blob["state"])
        self._setup(net, int(meta["k"]), float(meta["radius_factor"]), device)
        self.path = str(path)

    @classmethod
    def from_network(cls, net, k: int, radius_factor: float, device: str = "cpu") -> "LearnedDescriptor":
        """A network in training, described exactly as the shipped file will be (the training script's
        validation).
        """
        self = cls.__new__(cls)
        self._setup(net, k, radius_factor, device)
        self.path = ""
        return self

    def _setup(self, net, k: int, radius_factor: float, device: str) -> None:
        from .devices import resolve_device

        self.k, self.radius_factor = int(k), float(radius_factor)
        self.dim = int(net.head[-1].out_features)
        self.device = resolve_device(device)
        self.net = net.eval().to(self.device)

    def describe(self, xyz: np.ndarray, normals: np.ndarray, fpfh: np.ndarray, voxel: float,
                 rows: Optional[np.ndarray] = None, chunk: int = 0) -> np.ndarray:
        """(len(rows), dim) float32 unit descriptors of ``rows`` (all keypoints when None).

        ``chunk`` patches at a time (0: 512 on a CPU, where a block's activations then stay in cache and
        the whole is 2x faster than blocks of 4096, with the same floats; 8192 on a GPU).
        """
        chunk = int(chunk) or (512 if self.device.type == "cpu" else 8192)
        torch = _torch()
        geo, nn, mask = patch_geometry(xyz, normals, voxel, rows, self.k, self.radius_factor)
        rows = np.arange(len(xyz)) if rows is None else np.asarray(rows, np.int64)
        out = np.empty((len(geo), self.dim), np.float32)
        with torch.no_grad():
            f = torch.from_numpy(np.ascontiguousarray(fpfh, np.float32)).to(self.device)
            for s in range(0, len(geo), chunk):
                t = self.net.forward_indexed(torch.from_numpy(geo[s:s + chunk]).to(self.device),
                                             torch.from_numpy(nn[s:s + chunk]).to(self.device),
                                             torch.from_numpy(mask[s:s + chunk]).to(self.device), f,
                                             torch.from_numpy(rows[s:s + chunk]).to(self.device))
                out[s:s + chunk] = t.cpu().numpy()
        if not np.isfinite(out).all():
            raise CloudError("learned descriptor produced non-finite values")
        return out


_CACHE: dict = {}


def get(path: str = "", device: str = "cpu") -> LearnedDescriptor:
    """One loaded descriptor per (weights, device) per process: the node and the bench reuse it."""
    key = (str(weights_path(path)), str(device))
    if key not in _CACHE:
        _CACHE[key] = LearnedDescriptor(path or None, device)
    return _CACHE[key]
