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


def thresholds_for(kind: str) -> SuccessThresholds:
    if kind not in THRESHOLDS:
        raise ValueError(f"kind: unknown {kind!r} (use {', '.join(THRESHOLDS)})")
    return THRESHOLDS[kind]


def pose_errors(T_est: np.ndarray, T_gt: np.ndarray):
    """(RRE in degrees, RTE in metres), batched over leading dimensions of T_est."""
    T_est = np.asarray(T_est, dtype=np.float64)
    T_gt = np.asarray(T_gt, dtype=np.float64)
    return rre_deg(T_est[..., :3, :3], T_gt[:3, :3]), rte_m(T_est[..., :3, 3], T_gt[:3, 3])


def is_success(T_est: np.ndarray, T_gt: np.ndarray, kind: str = "indoor",
               thresholds: Optional[SuccessThresholds] = None) -> np.ndarray:
    th = thresholds or thresholds_for(kind)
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
