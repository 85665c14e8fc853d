"""Losses for Deep-PE: plain BCE and a weighted cross-entropy that favours informative poses.

The paper names a weighted cross-entropy with α = 5, β = 0.2 m, γ = 2 whose exact form we could not
verify. Ours (all quantities per pose; y the label, d = d(x) the RMSE of the ground-truth
correspondences under the pose, p = sigmoid(logit), r = d / β):

    w_d = 1                               if y = 1   (every correct pose is near the GT: full weight)
    w_d = exp(−γ · (r − 1)⁺ / α)          if y = 0   (1 at the decision boundary, e⁻¹ at r = 1 + α/γ)
    w   = clamp(w_d + (1 − w_d) · |y − p|^γ, 0, 1)      (detached)
    L   = mean_i  w_i · BCE(p_i, y_i)

So wrong poses just beyond the boundary (hardest to tell apart from the right ones) count fully, far-off
wrong poses count less *unless* the network is fooled by them (the focal-style term |y − p|^γ restores
their weight): SC2-PCR's confident wrong candidates, 100–180° from the truth, are exactly the hard
negatives the evaluator has to learn, so they must not be discounted.
β scales with the voxel (β = 4·voxel, 0.2 m at 5 cm); α and γ are unitless.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

ALPHA, BETA_VOXELS, GAMMA = 5.0, 4.0, 2.0
LOSSES = ("weighted", "bce")


def pose_weights(y: Tensor, d: Tensor, p: Tensor, beta: float, alpha: float = ALPHA,
                 gamma: float = GAMMA) -> Tensor:
    """Per-pose weights in [0, 1] (module docstring); no gradient flows through them."""
    y, d, p = y.float(), d.float(), p.detach().float()
    r = d / beta
    wd = torch.where(y > 0.5, torch.ones_like(r), torch.exp(-gamma * (r - 1.0).clamp(min=0) / alpha))
    return (wd + (1.0 - wd) * (y - p).abs() ** gamma).clamp(0.0, 1.0)


def weighted_bce(logits: Tensor, y: Tensor, d: Tensor, beta: float, alpha: float = ALPHA,
                 gamma: float = GAMMA) -> Tensor:
    """Mean of w·BCE over the batch (not divided by Σw, so the weights also set the step size)."""
    w = pose_weights(y, d, torch.sigmoid(logits), beta, alpha, gamma)
    return (w * F.binary_cross_entropy_with_logits(logits, y.float(), reduction="none")).mean()


def bce(logits: Tensor, y: Tensor) -> Tensor:
    return F.binary_cross_entropy_with_logits(logits, y.float())


def loss_fn(kind: str, logits: Tensor, y: Tensor, d: Tensor, beta: float) -> Tensor:
    if kind == "weighted":
        return weighted_bce(logits, y, d, beta)
    if kind == "bce":
        return bce(logits, y)
    raise ValueError(f"loss must be one of {', '.join(LOSSES)}, not {kind!r}")
