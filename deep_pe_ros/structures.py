"""Typed data passed between the pipeline stages (clouds → features → matching → SC2-PCR → evaluators)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Optional

import numpy as np


@dataclass
class Cloud:
    """Points in their sensor frame. ``viewpoint`` is the sensor origin in that frame (for normals).

    ``sensor`` describes the range sensor (``visibility.sensor_from_dict``); ``pixels`` (n, 2) gives the
    row/column of each point of an organized cloud (height > 1), whose grid is then its range image.
    """

    points: np.ndarray
    frame: str = ""
    viewpoint: Optional[np.ndarray] = None
    sensor: Optional[dict] = None
    pixels: Optional[np.ndarray] = None

    def __len__(self) -> int:
        return int(self.points.shape[0])


@dataclass
class Features:
    """Down-sampled keypoints of one cloud with oriented normals and unit-norm FPFH descriptors."""

    xyz: np.ndarray       # (M, 3) float32
    normals: np.ndarray   # (M, 3) float32
    fpfh: np.ndarray      # (M, 33) float32, rows of unit length
    voxel_size: float = 0.0
    # The matching descriptor when it is not the FPFH (``features: learned``): (M, D) unit rows; rows the
    # pipeline does not match (outside the source's seeded subset) are zero.
    desc: Optional[np.ndarray] = field(default=None, repr=False, compare=False)
    # Pose-independent work derived from these keypoints (Deep-PE's two-level features, range images),
    # so a target reused across pairs (keyframe, latched map) is described once.
    memo: dict = field(default_factory=dict, repr=False, compare=False)

    def __len__(self) -> int:
        return int(self.xyz.shape[0])


@dataclass
class Correspondences:
    """Putative matches: row i pairs source keypoint ``src_idx[i]`` with target ``tgt_idx[i]``."""

    src_idx: np.ndarray   # (N,) int64 into the source Features
    tgt_idx: np.ndarray   # (N,) int64 into the target Features
    P: np.ndarray         # (N, 3) float32 source points
    Q: np.ndarray         # (N, 3) float32 target points
    fdist: np.ndarray     # (N,) float32 feature distance
    knn_idx: Optional[np.ndarray] = None   # (N, K_rel) feature-space neighbours of each row's source (FS-TCD)
    knn_dist: Optional[np.ndarray] = None  # (N, K_rel)

    def __len__(self) -> int:
        return int(self.P.shape[0])


@dataclass
class Candidates:
    """Candidate poses (source → target), one per SC2-PCR seed, batched as arrays.

    ``source`` names the generator of each one (``deep_pe_ros.sources``: ``sc2pcr``, ``kiss_matcher``,
    ``ransac``, ...; ``hypothesis`` for external hypotheses); left out, every candidate is SC2-PCR's.
    """

    R: np.ndarray          # (S, 3, 3) float64
    t: np.ndarray          # (S, 3) float64
    seeds: np.ndarray      # (S,) int64 seed row in the correspondences; -1 for external hypotheses
    source: Optional[np.ndarray] = None   # (S,) str: the source that made each candidate

    def __post_init__(self) -> None:
        if self.source is None:
            self.source = np.full(len(self), "sc2pcr")
        else:
            self.source = np.asarray(self.source, dtype=str)

    def __len__(self) -> int:
        return int(self.R.shape[0])

    def labelled(self, source: str) -> "Candidates":
        """The same poses, every one labelled as made by ``source``."""
        return Candidates(R=self.R, t=self.t, seeds=self.seeds, source=np.full(len(self), source))

    @property
    def T(self) -> np.ndarray:
        out = np.tile(np.eye(4), (len(self), 1, 1))
        out[:, :3, :3] = self.R
        out[:, :3, 3] = self.t
        return out

    @classmethod
    def from_transforms(cls, T: np.ndarray, seeds: Optional[np.ndarray] = None,
                        source: str = "hypothesis") -> "Candidates":
        T = np.asarray(T, dtype=np.float64).reshape(-1, 4, 4)
        s = np.full(len(T), -1, dtype=np.int64) if seeds is None else np.asarray(seeds, np.int64)
        return cls(R=T[:, :3, :3].copy(), t=T[:, :3, 3].copy(), seeds=s, source=np.full(len(T), source))

    @classmethod
    def empty(cls) -> "Candidates":
        return cls(R=np.zeros((0, 3, 3)), t=np.zeros((0, 3)), seeds=np.zeros(0, np.int64))

    def subset(self, idx: np.ndarray) -> "Candidates":
        idx = np.asarray(idx, dtype=np.int64)
        return Candidates(R=self.R[idx], t=self.t[idx], seeds=self.seeds[idx], source=self.source[idx])

    def concat(self, other: "Candidates") -> "Candidates":
        return Candidates(R=np.concatenate([self.R, other.R]), t=np.concatenate([self.t, other.t]),
                          seeds=np.concatenate([self.seeds, other.seeds]),
                          source=np.concatenate([self.source, other.source]))


@dataclass
class Scores:
    """What an evaluator says of each candidate: higher ``score`` is better; optional confidence in [0, 1]."""

    score: np.ndarray
    confidence: Optional[np.ndarray] = None
    refined: Optional[np.ndarray] = None          # (S, 4, 4) poses the evaluator already refined (FS-TCD)
    timings_ms: Dict[str, float] = field(default_factory=dict)   # the evaluator's own stages
    raw_confidence: Optional[np.ndarray] = None   # Deep-PE's network output before the trust head
    support: Optional[np.ndarray] = None          # candidates within the consensus radius (trust head)


@dataclass
class Result:
    """The outcome of one registration."""

    transform: np.ndarray                 # (4, 4) source → target, refined winner
    confidence: Optional[float]           # None for evaluators without a calibrated confidence
    failed: bool
    evaluator: str
    candidates: Candidates                # every SC2-PCR candidate (plus external hypotheses)
    cc: np.ndarray                        # (S,) correspondence count of each candidate
    shortlist: np.ndarray                 # indices into candidates that the evaluator scored
    scores: np.ndarray                    # (len(shortlist),) evaluator scores
    confidences: Optional[np.ndarray]     # (len(shortlist),) or None
    best: int                             # index into candidates of the chosen one (-1 if none)
    num_correspondences: int
    timings_ms: Dict[str, float] = field(default_factory=dict)
    reason: str = ""                      # why failed, when it did
    gate: bool = False                    # a test other than confidence < λ failed the pose (at any λ)
    inlier_fraction: float = 0.0          # share of correspondences within τ under ``transform``
    visibility: Optional[float] = None    # free-space violation share of ``transform`` (with a sensor model)
    raw_confidence: Optional[float] = None   # Deep-PE's network output for the chosen pose (before calibration)
    support: Optional[int] = None         # shortlisted candidates that agree with the chosen one
    screened: int = 0                     # shortlisted candidates dropped for their free-space violation
    target_reused: bool = False           # the target's features came from an earlier pair (Pipeline)
    # (6, 6) covariance of ``transform`` from the final ICP (covariance.py: ROS PoseWithCovariance order
    # x y z rot-x rot-y rot-z, target-frame axes); local precision only, says nothing of a wrong basin
    covariance: Optional[np.ndarray] = None

    def candidate_score(self, index: int) -> Optional[float]:
        """Score of candidate ``index`` if it was on the shortlist."""
        hit = np.nonzero(self.shortlist == index)[0]
        return float(self.scores[hit[0]]) if len(hit) else None

    def candidate_confidence(self, index: int) -> Optional[float]:
        hit = np.nonzero(self.shortlist == index)[0]
        if not len(hit) or self.confidences is None:
            return None
        return float(self.confidences[hit[0]])


def below_lambda(conf: float, lam: float) -> str:
    """The failure reason of a confidence under λ: one wording for the pipeline and every front end."""
    return f"confidence {conf:.3f} below lambda {lam:.3f}"


def published_confidence(res: Result) -> float:
    """The confidence the node publishes, in [0, 1]: the evaluator's calibrated one when it has one
    (Deep-PE); otherwise a proxy, the inlier fraction of the chosen, refined pose (the winner's
    correspondence count over all correspondences when that is missing); 0 when no pose was chosen.
    """
    conf = getattr(res, "confidence", None)
    if conf is not None and np.isfinite(conf):
        return float(np.clip(conf, 0.0, 1.0))
    best, n = int(getattr(res, "best", -1)), int(getattr(res, "num_correspondences", 0) or 0)
    if best < 0 or n <= 0:
        return 0.0
    frac = getattr(res, "inlier_fraction", None)
    if frac is None:
        cc = getattr(res, "cc", None)
        frac = float(cc[best]) / n if cc is not None and best < len(cc) else 0.0
    return float(np.clip(frac, 0.0, 1.0)) if np.isfinite(frac) else 0.0


def verdict(res: Result, lam: float) -> tuple:
    """(confidence, failed, reason) as the node, replay and the CLI report a result at λ = ``lam``.

    The pipeline's own ``failed`` holds its gates and, for an evaluator with a confidence, λ; for one
    without (CC, MAE, ...) λ applies to the :func:`published_confidence` proxy here, so every front end
    flags the same pairs with the same parameters.
    """
    conf = published_confidence(res)
    failed = bool(res.failed) or conf < lam
    reason = res.reason or (below_lambda(conf, lam) if failed else "")
    return conf, failed, reason
