"""The trust head: which candidate to choose, and how far to trust it, from Deep-PE plus consensus cues.

Deep-PE's sigmoid ranks candidates but is not a probability off its training domain (measured
on real scans: wrong poses got 0.63–0.99). Two small logistic models sit on top of it, both fitted
on *generated* data only (``training/fit.py``) and shipped beside the weights they were fitted
for (``deep_pe_<preset>.trust.json``):

* **ranking score** — score_i = w·[Deep-PE logit, log support, inlier fraction, log CC / max CC],
  fitted listwise on generated training pairs (softmax over each pair's shortlist, the correct
  candidates as targets). *Support* is the number of shortlisted candidates within ``support_deg`` and
  ``support_voxels`` of candidate i: correct poses are reached by many SC2-PCR seeds, wrong ones by few
  (on real scans support alone separated them with AUC 0.90–1.00).
* **calibration** — confidence_i = σ(v·[score_i, ambiguity_i, log support_i, inlier fraction_i,
  Deep-PE logit_i, best far confidence_i] + c), fitted (signs fixed by ``CALIBRATION_SIGNS``) as the
  probability that the chosen candidate is correct, over generated validation pairs including failure
  scenes and pairs with no overlap. *Ambiguity* is how far score_i stands above the best candidate that
  is *far* from i (not within the support radius); a confident far alternative means the scene is
  ambiguous, i.e. the choice likely wrong.

* **free-space stage** (optional, when a sensor model is known) — the chosen, refined pose's
  confidence = σ(a·logit(p) + b·violation % + c), a ≥ 0, b ≤ 0: the share of its points that the
  target sensor would have seen in front of its surface is evidence no candidate
  cue carries. Fitted on generated validation pairs with sensors (``training/fit_visibility.py``).

The pipeline chooses the candidate with the highest calibrated confidence (on generated object val
scans that beat the network's own ranking by 17–18 points, on generated rooms it tied or gained 1–2),
``confidence`` stays in [0, 1] and ``failed = confidence < λ`` plus the pipeline's gates.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Optional, Sequence, Tuple

import numpy as np

SELECT_FEATURES = ("logit", "log_support", "inlier_fraction", "log_cc_rel")
VISIBILITY_FEATURES = ("logit", "violation_pct")
VISIBILITY_SIGNS = (1, -1)  # a higher head confidence never counts against the pose, free-space violation never for it
VIOLATION_CLIP_PCT = 20.0   # beyond 20 % of the tested points in free space a pose is as wrong as it gets
CALIBRATION_FEATURES = ("score", "ambiguity", "log_support", "inlier_fraction", "logit", "far_conf")
FORMAT = "deep_pe_ros.trust/1"
AMBIGUITY_CLIP = 10.0       # no far alternative at all = as unambiguous as it gets
LOGIT_CLIP = 12.0


class TrustError(RuntimeError):
    """A trust-head file that cannot be used; the message names the file."""


@dataclass
class CandidateCues:
    """Per-candidate evidence (all arrays of length S) and the S×S "near" relation."""

    logit: np.ndarray
    support: np.ndarray
    inlier_fraction: np.ndarray
    log_cc_rel: np.ndarray
    conf: np.ndarray
    near: np.ndarray

    def select_matrix(self) -> np.ndarray:
        return np.stack([self.logit, np.log(self.support), self.inlier_fraction, self.log_cc_rel], axis=1)


def logit(p: np.ndarray) -> np.ndarray:
    p = np.clip(np.asarray(p, np.float64), 1e-7, 1 - 1e-7)
    return np.clip(np.log(p) - np.log1p(-p), -LOGIT_CLIP, LOGIT_CLIP)


def sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * np.asarray(x, np.float64)))


def near_matrix(R: np.ndarray, t: np.ndarray, max_deg: float, max_dist: float) -> np.ndarray:
    """S×S: candidates i and j within ``max_deg`` rotation and ``max_dist`` translation of each other."""
    R = np.asarray(R, np.float64).reshape(-1, 3, 3)
    t = np.asarray(t, np.float64).reshape(-1, 3)
    cos = np.clip((np.einsum("aij,bij->ab", R, R) - 1.0) / 2.0, -1.0, 1.0)
    d2 = ((t[:, None, :] - t[None, :, :]) ** 2).sum(-1)
    return (cos > np.cos(np.deg2rad(max_deg))) & (d2 < max_dist * max_dist)


def candidate_cues(R: np.ndarray, t: np.ndarray, cc: np.ndarray, conf: np.ndarray, num_corr: int,
                   voxel: float, support_deg: float = 10.0, support_voxels: float = 6.0) -> CandidateCues:
    """Cues of S candidates (the shortlist): nothing here depends on anything but the candidates."""
    cc = np.asarray(cc, np.float64).reshape(-1)
    near = near_matrix(R, t, support_deg, support_voxels * voxel)
    return CandidateCues(logit=logit(conf), support=near.sum(1).astype(np.float64),
                         inlier_fraction=cc / max(int(num_corr), 1),
                         log_cc_rel=np.log(np.maximum(cc, 1.0) / max(float(cc.max(initial=1.0)), 1.0)),
                         conf=np.asarray(conf, np.float64).reshape(-1), near=near)


def calibration_matrix(cues: CandidateCues, score: np.ndarray) -> np.ndarray:
    """S×6 calibration inputs; ambiguity_i = score_i − best score of a candidate far from i."""
    score = np.asarray(score, np.float64)
    far = ~cues.near
    has_far = far.any(1)
    far_best = np.where(far, score[None, :], -np.inf).max(1)
    amb = np.where(has_far, np.clip(score - far_best, -AMBIGUITY_CLIP, AMBIGUITY_CLIP), AMBIGUITY_CLIP)
    far_conf = np.where(far, cues.conf[None, :], 0.0).max(1)
    return np.stack([score, amb, np.log(cues.support), cues.inlier_fraction, cues.logit, far_conf], axis=1)


@dataclass
class TrustHead:
    """Selection and calibration weights (see the module docstring); ``meta`` says what they were fitted on."""

    select_w: np.ndarray
    cal_w: np.ndarray
    cal_b: float
    support_deg: float = 10.0
    support_voxels: float = 6.0
    meta: Dict = field(default_factory=dict)
    vis_w: Optional[np.ndarray] = None    # free-space stage (None = not fitted: the confidence is kept)
    vis_b: float = 0.0

    def cues(self, R, t, cc, conf, num_corr: int, voxel: float) -> CandidateCues:
        return candidate_cues(R, t, cc, conf, num_corr, voxel, self.support_deg, self.support_voxels)

    def score(self, cues: CandidateCues) -> np.ndarray:
        return cues.select_matrix() @ self.select_w

    def apply(self, cues: CandidateCues) -> Tuple[np.ndarray, np.ndarray]:
        """(network-side ranking score, calibrated confidence) of every candidate; the pipeline chooses
        the candidate with the highest calibrated confidence.
        """
        s = self.score(cues)
        return s, sigmoid(calibration_matrix(cues, s) @ self.cal_w + self.cal_b)

    def with_visibility(self, confidence: float, violation: Optional[float]) -> float:
        """The chosen pose's confidence once its free-space violation is known (a sensor model exists):
        σ(v·[logit(confidence), violation %] + c), fitted on generated pairs with sensors. Without a fitted
        stage or a violation it is ``confidence`` unchanged.
        """
        if self.vis_w is None or violation is None or not np.isfinite(violation):
            return confidence
        return float(sigmoid(visibility_matrix([confidence], [violation]) @ self.vis_w + self.vis_b)[0])

    def to_dict(self) -> dict:
        d = {"format": FORMAT, "select_features": list(SELECT_FEATURES), "select_w": self.select_w.tolist(),
             "calibration_features": list(CALIBRATION_FEATURES), "cal_w": self.cal_w.tolist(),
             "cal_b": float(self.cal_b), "support_deg": self.support_deg,
             "support_voxels": self.support_voxels, "meta": self.meta}
        if self.vis_w is not None:
            d.update(visibility_features=list(VISIBILITY_FEATURES), vis_w=self.vis_w.tolist(), vis_b=float(self.vis_b))
        return d

    def save(self, path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=1) + "\n")
        return path

    @classmethod
    def load(cls, path) -> "TrustHead":
        path = Path(path)
        try:
            d = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise TrustError(f"trust head {path}: cannot be read ({type(e).__name__})") from None
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise TrustError(f"trust head {path}: not a trust-head file (format {FORMAT!r} expected)")
        try:
            sw = np.asarray(d["select_w"], np.float64)
            cw = np.asarray(d["cal_w"], np.float64)
            head = cls(select_w=sw, cal_w=cw, cal_b=float(d["cal_b"]), support_deg=float(d["support_deg"]),
                       support_voxels=float(d["support_voxels"]), meta=dict(d.get("meta") or {}))
        except (KeyError, TypeError, ValueError) as e:
            raise TrustError(f"trust head {path}: missing or bad field ({e})") from None
        if (sw.shape != (len(SELECT_FEATURES),) or cw.shape != (len(CALIBRATION_FEATURES),)
                or list(d.get("select_features", [])) != list(SELECT_FEATURES)
                or list(d.get("calibration_features", [])) != list(CALIBRATION_FEATURES)):
            raise TrustError(f"trust head {path}: features do not match this build")
        if not (np.isfinite(sw).all() and np.isfinite(cw).all() and np.isfinite(head.cal_b)):
            raise TrustError(f"trust head {path}: non-finite weights")
        if "vis_w" in d:
            try:
                vw, vb = np.asarray(d["vis_w"], np.float64), float(d["vis_b"])
            except (KeyError, TypeError, ValueError) as e:
                raise TrustError(f"trust head {path}: bad free-space stage ({e})") from None
            if vw.shape != (len(VISIBILITY_FEATURES),) or list(d.get("visibility_features", [])) != list(
                    VISIBILITY_FEATURES):
                raise TrustError(f"trust head {path}: free-space features do not match this build")
            if not (np.isfinite(vw).all() and np.isfinite(vb)):
                raise TrustError(f"trust head {path}: non-finite weights")
            head.vis_w, head.vis_b = vw, vb
        return head


def visibility_matrix(confidence, violation) -> np.ndarray:
    """n×2 inputs of the free-space stage: the head's logit and the violation in percent (clipped)."""
    v = np.clip(100.0 * np.asarray(violation, np.float64).reshape(-1), 0.0, VIOLATION_CLIP_PCT)
    return np.stack([logit(np.asarray(confidence, np.float64).reshape(-1)), v], axis=1)


def head_path_for(weights: Path, preset: Optional[str] = None) -> Path:
    """The head fitted for a weights file lives beside it: ``deep_pe_indoor.pt`` → ``deep_pe_indoor.trust.json``;
    one fitted for the same weights on another kind of data names the preset: ``deep_pe_indoor.object.trust.json``.
    """
    weights = Path(weights)
    return weights.with_name(weights.stem + (f".{preset}" if preset else "") + ".trust.json")


def file_sha256(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def resolve_head(setting: str, weights: Path, preset: Optional[str] = None) -> Optional[TrustHead]:
    """``calibration`` parameter → head: ``auto`` = the file beside the weights for this preset (else the
    weights' own) if it exists and was fitted for exactly these weights; ``none`` = raw network
    confidence; anything else = a head file.
    """
    if setting == "none":
        return None
    if setting in ("", "auto"):
        for path in ([head_path_for(weights, preset)] if preset else []) + [head_path_for(weights)]:
            if not path.exists():
                continue
            head = TrustHead.load(path)
            want = head.meta.get("weights_sha256")
            if want and Path(weights).exists() and want != file_sha256(weights):
                continue                 # fitted for other weights: its calibration would be wrong
            return head
        return None
    return TrustHead.load(setting)


# --- fitting (used by training/fit.py; plain numpy/torch, no ROS) ------------------------------
# Direction in which each calibration cue can only raise the probability of a correct pose (+1) or
# lower it (-1): more agreement, a wider margin, more inliers, a higher network score are never evidence
# *against* the pose, a confident far-away alternative never evidence *for* it. Fitting under these
# signs keeps a head fitted on generated data from learning a quirk of it that flips on real scans.
CALIBRATION_SIGNS = (1, 1, 1, 1, 1, -1)


def fit_logistic(X: np.ndarray, y: np.ndarray, l2: float = 1e-2, iters: int = 100,
                 sample_weight: Optional[np.ndarray] = None,
                 signs: Optional[Sequence[int]] = None) -> Tuple[np.ndarray, float]:
    """L2-regularised logistic regression (the bias is not penalised): Newton's method, or bounded
    L-BFGS when ``signs`` fixes the sign of some weights (0 = free).
    """
    X = np.asarray(X, np.float64)
    y = np.asarray(y, np.float64)
    n, d = X.shape
    w8 = np.ones(n) if sample_weight is None else np.asarray(sample_weight, np.float64)
    w8 = w8 * (n / w8.sum())
    if signs is not None:
        return _fit_logistic_signed(X, y, w8, l2, signs)
    A = np.c_[X, np.ones(n)]
    theta = np.zeros(d + 1)
    reg = np.full(d + 1, l2)
    reg[-1] = 0.0
    for _ in range(iters):
        p = sigmoid(A @ theta)
        g = A.T @ (w8 * (p - y)) / n + reg * theta
        H = (A * (w8 * p * (1 - p))[:, None]).T @ A / n + np.diag(reg) + 1e-9 * np.eye(d + 1)
        step = np.linalg.solve(H, g)
        theta -= step
        if np.abs(step).max() < 1e-10:
            break
    return theta[:-1], float(theta[-1])


def _fit_logistic_signed(X, y, w8, l2, signs) -> Tuple[np.ndarray, float]:
    from scipy.optimize import minimize

    n, d = X.shape
    A = np.c_[X, np.ones(n)]
    reg = np.r_[np.full(d, l2), 0.0]

    def f(theta):
        z = A @ theta
        p = sigmoid(z)
        loss = np.sum(w8 * (np.logaddexp(0.0, z) - y * z)) / n + 0.5 * np.sum(reg * theta * theta)
        return loss, A.T @ (w8 * (p - y)) / n + reg * theta

    bounds = [(0.0, None) if s > 0 else (None, 0.0) if s < 0 else (None, None) for s in signs] + [(None, None)]
    r = minimize(f, np.zeros(d + 1), jac=True, method="L-BFGS-B", bounds=bounds, options={"maxiter": 1000})
    return r.x[:-1], float(r.x[-1])


def fit_listwise(groups: Sequence[Tuple[np.ndarray, np.ndarray]], l2: float = 1e-3, iters: int = 200,
                 init: Optional[np.ndarray] = None) -> np.ndarray:
    """Weights w maximising Σ_pairs log Σ_{i correct} softmax(X w)_i (pairs with a correct candidate)."""
    import torch

    groups = [(np.asarray(X, np.float64), np.asarray(ok, bool)) for X, ok in groups if np.asarray(ok).any()]
    if not groups:
        raise ValueError("fit_listwise: no pair has a correct candidate")
    d = groups[0][0].shape[1]
    Xs = [torch.as_tensor(X) for X, _ in groups]
    oks = [torch.as_tensor(ok) for _, ok in groups]
    w = torch.zeros(d, dtype=torch.float64) if init is None else torch.as_tensor(init, dtype=torch.float64).clone()
    w.requires_grad_(True)
    opt = torch.optim.LBFGS([w], lr=1.0, max_iter=iters, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = w.new_zeros(())
        for X, ok in zip(Xs, oks):
            s = X @ w
            loss = loss - (torch.logsumexp(s[ok], 0) - torch.logsumexp(s, 0))
        loss = loss / len(Xs) + l2 * (w * w).sum()
        loss.backward()
        return loss

    opt.step(closure)
    return w.detach().numpy().copy()
