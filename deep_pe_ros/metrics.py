"""Benchmark metrics: pose errors, registration success, inlier ratio, failure-scene recognition."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from .geometry import rre_deg, rte_m


@dataclass(frozen=True)
class SuccessThresholds:
    rre_deg: float
    rte_m: float


# 3DMatch / 3DLoMatch and KITTI protocols (strict inequalities).
THRESHOLDS = {"indoor": SuccessThresholds(15.0, 0.30), "outdoor": SuccessThresholds(5.0, 0.60)}
# Objects: the 3DMatch rule scaled to the object's voxel (0.3 m = 6 voxels of 5 cm), i.e. 15° and 6 voxels.
OBJECT_RRE_DEG = 15.0
OBJECT_RTE_VOXELS = 6.0
OBJECT_VOXEL = 0.002


def thresholds_for(kind: str, voxel: Optional[float] = None) -> SuccessThresholds:
    """Success rule of a data kind; ``object`` needs the pair's voxel (default 2 mm)."""
    if kind == "object":
        v = OBJECT_VOXEL if voxel is None or not np.isfinite(voxel) or voxel <= 0 else float(voxel)
        return SuccessThresholds(OBJECT_RRE_DEG, OBJECT_RTE_VOXELS * v)
    if kind not in THRESHOLDS:
        raise ValueError(f"kind: unknown {kind!r} (use {', '.join([*THRESHOLDS, 'object'])})")
    return THRESHOLDS[kind]


def pose_errors(T_est: np.ndarray, T_gt: np.ndarray):
    """(RRE in degrees, RTE in metres), batched over leading dimensions of T_est."""
    T_est = np.asarray(T_est, dtype=np.float64)
    T_gt = np.asarray(T_gt, dtype=np.float64)
    return rre_deg(T_est[..., :3, :3], T_gt[:3, :3]), rte_m(T_est[..., :3, 3], T_gt[:3, 3])


def is_success(T_est: np.ndarray, T_gt: np.ndarray, kind: str = "indoor",
               thresholds: Optional[SuccessThresholds] = None, voxel: Optional[float] = None) -> np.ndarray:
    th = thresholds or thresholds_for(kind, voxel)
    rre, rte = pose_errors(T_est, T_gt)
    return (rre < th.rre_deg) & (rte < th.rte_m)


def inlier_ratio(P: np.ndarray, Q: np.ndarray, T_gt: np.ndarray, tau: float) -> float:
    """Share of correspondences that the ground truth maps within ``tau`` of their match."""
    if len(P) == 0:
        return 0.0
    T = np.asarray(T_gt, dtype=np.float64)
    r = np.linalg.norm(np.asarray(P, np.float64) @ T[:3, :3].T + T[:3, 3] - np.asarray(Q, np.float64), axis=1)
    return float(np.mean(r < tau))


def fsrr(confidence: np.ndarray, failed_scene: np.ndarray, lam: float) -> float:
    """Failure-scene recognition rate: share of failure scenes whose confidence is below λ.

    A failure scene is a pair whose candidate set holds no correct pose: no evaluator can succeed, so
    the right answer is "failed".
    """
    conf = np.asarray(confidence, dtype=np.float64)
    fs = np.asarray(failed_scene, dtype=bool)
    if not fs.any():
        return float("nan")
    return float(np.mean(conf[fs] < lam))


def false_alarm_rate(confidence: np.ndarray, success: np.ndarray, lam: float) -> float:
    """Share of successful registrations wrongly flagged as failed at λ."""
    conf = np.asarray(confidence, dtype=np.float64)
    ok = np.asarray(success, dtype=bool)
    if not ok.any():
        return float("nan")
    return float(np.mean(conf[ok] < lam))


@dataclass(frozen=True)
class Calibration:
    """Reliability of a confidence: per equal-width bin its count, mean confidence and success rate."""

    ece: float                 # Σ_b (n_b / n) · |acc_b − conf_b|; NaN without any finite confidence
    edges: np.ndarray          # (bins + 1,) 0, 1/bins, …, 1
    count: np.ndarray          # (bins,) int
    confidence: np.ndarray     # (bins,) mean confidence per bin (NaN where empty)
    accuracy: np.ndarray       # (bins,) observed success rate per bin (NaN where empty)


def _bin_index(conf: np.ndarray, bins: int) -> np.ndarray:
    """Equal-width bin of each confidence in [0, 1]: [b/bins, (b+1)/bins), the last bin including 1."""
    return np.minimum(np.floor(conf * bins).astype(np.int64), bins - 1)


def _bernoulli_draws(conf: np.ndarray, draws: int, seed: int) -> np.ndarray:
    """(draws, n) outcomes drawn as if each confidence were the true success probability (seeded), the
    same draws for every "if calibrated" figure of one set of confidences.
    """
    return np.random.default_rng(seed).random((draws, conf.size)) < conf


def expected_calibration_error(confidence: np.ndarray, correct: np.ndarray, bins: int = 10) -> Calibration:
    """Expected calibration error over ``bins`` equal-width confidence bins on [0, 1].

    Bin b holds confidences in [b/bins, (b+1)/bins) (the last one includes 1); non-finite confidences
    are left out. ECE = Σ_b (n_b / n) · |acc_b − conf_b| with n the number of confidences kept.
    """
    conf = np.asarray(confidence, dtype=np.float64).ravel()
    ok = np.asarray(correct, dtype=bool).ravel()
    if conf.shape != ok.shape:
        raise ValueError(f"confidence and correct differ in length ({conf.size} vs {ok.size})")
    if bins < 1:
        raise ValueError("bins must be at least 1")
    keep = np.isfinite(conf)
    conf, ok = np.clip(conf[keep], 0.0, 1.0), ok[keep]
    idx = _bin_index(conf, bins)
    count = np.bincount(idx, minlength=bins).astype(np.int64)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_conf = np.bincount(idx, weights=conf, minlength=bins) / count
        acc = np.bincount(idx, weights=ok.astype(np.float64), minlength=bins) / count
    n = int(count.sum())
    ece = float(np.sum(count[count > 0] / n * np.abs(acc - mean_conf)[count > 0])) if n else float("nan")
    return Calibration(ece=ece, edges=np.linspace(0.0, 1.0, bins + 1), count=count, confidence=mean_conf,
                       accuracy=acc)


@dataclass(frozen=True)
class EceIfCalibrated:
    """How large ECE gets on these confidences when they *are* the success probabilities."""

    median: float              # median ECE over the draws
    p90: float                 # 90th percentile
    p_value: float             # share of draws whose ECE is at least the observed one


def ece_if_calibrated(confidence: np.ndarray, observed_ece: float, bins: int = 10, draws: int = 4000,
                      seed: int = 0) -> EceIfCalibrated:
    """ECE's spread under perfect calibration (consistency resampling, Bröcker & Smith 2007).

    On a few dozen pairs ECE is far from zero even for a perfectly calibrated confidence: each bin's
    success rate is a handful of coin flips. Outcomes are drawn as Bernoulli(confidence) ``draws`` times
    with the same bins as :func:`expected_calibration_error`; a small ``p_value`` says the observed ECE is
    more than sampling noise. Seeded, so a report is reproducible.
    """
    conf = np.asarray(confidence, dtype=np.float64).ravel()
    conf = np.clip(conf[np.isfinite(conf)], 0.0, 1.0)
    if conf.size == 0 or not np.isfinite(observed_ece):
        return EceIfCalibrated(float("nan"), float("nan"), float("nan"))
    idx = _bin_index(conf, bins)
    onehot = np.zeros((conf.size, bins))
    onehot[np.arange(conf.size), idx] = 1.0
    y = _bernoulli_draws(conf, draws, seed)
    # Σ_b (n_b / n) |acc_b − conf_b| = Σ_b |Σ_{i ∈ b} (y_i − c_i)| / n
    ece = np.abs((y - conf) @ onehot).sum(axis=1) / conf.size
    return EceIfCalibrated(median=float(np.median(ece)), p90=float(np.quantile(ece, 0.9)),
                           p_value=float(np.mean(ece >= observed_ece - 1e-12)))


@dataclass(frozen=True)
class FalseAlarmsIfCalibrated:
    """The share of correct answers a flag rule would catch if the confidences were the true odds."""

    expected: float            # Σ_flagged c / Σ c: expected correct answers flagged over expected correct
    median: float              # median of that share over the draws
    p90: float                 # 90th percentile
    p_value: float             # share of draws whose false-alarm share is at least the observed one


def false_alarms_if_calibrated(confidence: np.ndarray, flagged: np.ndarray, observed: float, draws: int = 4000,
                               seed: int = 0) -> FalseAlarmsIfCalibrated:
    """False alarms that calibration itself implies: why a calibrated confidence still flags correct poses.

    A pose given confidence 0.3 is correct three times in ten when the confidence is calibrated, so
    "confidence < λ" flags some correct answers however good the calibration is; only a confidence that
    separates better (more answers near 0 or 1) flags fewer. Outcomes are drawn as Bernoulli(confidence),
    seeded, and the false-alarm share (flagged correct / correct) is taken per draw; a small ``p_value``
    says the observed share is more than calibration predicts.
    """
    conf = np.asarray(confidence, dtype=np.float64).ravel()
    flag = np.asarray(flagged, dtype=bool).ravel()
    keep = np.isfinite(conf)
    conf, flag = np.clip(conf[keep], 0.0, 1.0), flag[keep]
    if conf.size == 0 or conf.sum() <= 0 or not np.isfinite(observed):
        return FalseAlarmsIfCalibrated(float("nan"), float("nan"), float("nan"), float("nan"))
    y = _bernoulli_draws(conf, draws, seed)
    n_ok = y.sum(axis=1)
    share = np.where(n_ok > 0, (y & flag).sum(axis=1) / np.maximum(n_ok, 1), 0.0)
    return FalseAlarmsIfCalibrated(expected=float(conf[flag].sum() / conf.sum()), median=float(np.median(share)),
                                   p90=float(np.quantile(share, 0.9)),
                                   p_value=float(np.mean(share >= observed - 1e-12)))
