"""What every pose evaluator shares: the per-pair context and the interface.

Kept apart from ``evaluators`` (the statistic evaluators and the registry) so that the Deep-PE evaluator
in ``model/`` builds on it without an import circle.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from .config import Config
from .sc2pcr import residuals_sq
from .structures import Candidates, Cloud, Correspondences, Features, Scores


class EvaluatorUnavailable(ValueError):
    """The evaluator cannot judge this pair (e.g. no sensor model for a visibility test)."""


@dataclass
class PairContext:
    """Everything about one pair that does not depend on the candidate pose, computed once."""

    source: Features
    target: Features
    corr: Correspondences
    config: Config
    source_cloud: Optional[Cloud] = None
    target_cloud: Optional[Cloud] = None
    cache: dict = field(default_factory=dict)

    def swapped(self) -> "PairContext":
        """The same pair with source and target exchanged (poses then map as H⁻¹); the FS-TCD neighbour
        lists, which belong to the source side, are not carried over.
        """
        c = self.corr
        return PairContext(source=self.target, target=self.source, config=self.config,
                           corr=Correspondences(src_idx=c.tgt_idx, tgt_idx=c.src_idx, P=c.Q, Q=c.P, fdist=c.fdist),
                           source_cloud=self.target_cloud, target_cloud=self.source_cloud)

    def residuals(self, candidates: Candidates) -> np.ndarray:
        """S×N residual norms of the correspondences under each candidate."""
        return np.sqrt(residuals_sq(candidates.R, candidates.t, self.corr.P, self.corr.Q))


class Evaluator:
    """Scores candidates; higher is better. ``has_confidence``: the score is a probability in [0, 1]."""

    name = "base"
    has_confidence = False

    def __init__(self, config: Config):
        self.config = config

    def score(self, candidates: Candidates, ctx: PairContext, raw: Optional[np.ndarray] = None) -> Scores:
        """``raw``: these candidates' ``raw_scores``, already computed (only evaluators that have them)."""
        raise NotImplementedError  # pragma: no cover - interface

    def raw_scores(self, candidates: Candidates, ctx: PairContext,
                   timings: Optional[dict] = None) -> Optional[np.ndarray]:
        """A learned evaluator's own score of every candidate before any head (None: it has none); the
        pipeline's ``shortlist_raw_top`` adds the best of them to the shortlist.
        """
        return None

    has_free_space_stage = False     # chosen_confidence uses the violation (the pipeline may re-rank by it)
    screens_by_free_space = False    # the pipeline may drop candidates in free space before scoring

    def chosen_confidence(self, confidence: float, violation: Optional[float]) -> float:
        """The chosen, refined pose's confidence once its free-space violation is known (None: no sensor)."""
        return confidence


def correspondence_count(res: np.ndarray, tau: float) -> np.ndarray:
    return (res < tau).sum(axis=1).astype(np.float64)
