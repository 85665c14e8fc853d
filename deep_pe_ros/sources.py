"""Candidate sources: the generators whose poses Deep-PE (or any evaluator) chooses among.

A source is a name and a function of the pair (cleaned clouds, keypoint features, FPFH correspondences,
config) that returns :class:`~deep_pe_ros.structures.Candidates`; :func:`run` times it. ``Config.candidate_sources``
names the sources of a registration, SC2-PCR always first:

- ``sc2pcr``: SC2-PCR on the FPFH correspondences, one candidate per seed (the pipeline's own generator);
- ``kiss_matcher``: KISS-Matcher's solution from the raw clouds at the config voxel (its own features);
- ``ransac``: Open3D's RANSAC on the same FPFH correspondences, seeded with ``Config.seed``;
- ``sc2pcr_r3``: SC2-PCR on the correspondences of FPFH at 3 voxels instead of ``fpfh_radius_factor``.

Every candidate carries the name of its source (``Candidates.source``; external hypotheses are
``hypothesis``), so a benchmark can tell which generator made the correct ones. A source that gives a few
poses (``kept``) joins the shortlist whole, like an external hypothesis; one that gives a candidate per seed
is ranked by correspondence count with SC2-PCR's (the δ pre-selection).

A source whose library does not import is refused when the config is validated (:func:`check`), not
skipped: a registration never runs with fewer sources than asked for. A source that raises on a pair gives
no candidate for that pair; the error is kept in ``Prepared.source_errors`` and warned once.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Callable, Dict, Optional, Tuple

import numpy as np

from .structures import Candidates, Cloud, Correspondences, Features

# A registration's Config (deep_pe_ros.config): not imported here, since config.validate imports this module.
ConfigLike = Any

HYPOTHESIS = "hypothesis"              # the label of external hypotheses (Pipeline.register(hypotheses=...))
FIRST = "sc2pcr"
SECOND_RADIUS_FACTOR = 3.0             # sc2pcr_r3's FPFH radius in voxels


class SourceUnavailable(RuntimeError):
    """A source's library is not installed or fails to import."""


@dataclass(frozen=True)
class PairInput:
    """What a source sees of one pair: the cleaned clouds, their keypoint features, the correspondences."""

    source: Cloud
    target: Cloud
    source_features: Features
    target_features: Features
    corr: Correspondences
    config: ConfigLike


@dataclass(frozen=True)
class Source:
    """A candidate generator: ``generate(pair)`` → Candidates (its labels are set by :func:`run`)."""

    name: str
    generate: Callable[[PairInput], Candidates]
    kept: bool = True                           # its candidates join the shortlist whole (few poses)
    check: Optional[Callable[[ConfigLike], None]] = None  # raises SourceUnavailable if it cannot run (config)

    @property
    def timing_key(self) -> str:
        """Its key in ``Result.timings_ms``: ``sc2pcr`` as before, ``source.NAME`` for the others."""
        return self.name if self.name == FIRST else f"source.{self.name}"


def run(src: Source, pair: PairInput) -> Tuple[Candidates, float]:
    """The source's candidates for ``pair``, labelled with its name, and what it cost (ms)."""
    t0 = time.perf_counter()
    cands = src.generate(pair)
    ms = (time.perf_counter() - t0) * 1000.0
    return cands.labelled(src.name), ms


# ---------------------------------------------------------------------------------------------- sources
def _sc2pcr(corr: Correspondences, cfg: ConfigLike) -> Candidates:
    from . import sc2pcr  # torch at import: not before a pair needs it

    return sc2pcr.generate(corr.P, corr.Q, cfg.d_thr, cfg.nms_radius, cfg.seed_ratio, cfg.k1, cfg.k2, cfg.n_pow,
                           device=cfg.device, count_gemm=cfg.count_gemm)


def _sc2pcr_source(pair: PairInput) -> Candidates:
    return _sc2pcr(pair.corr, pair.config)


def _sc2pcr_second_radius(pair: PairInput) -> Candidates:
    """SC2-PCR on a second set of FPFH correspondences (3 voxels) of the same clouds. The target's are kept
    in its Features' memo, so a target reused across pairs (a keyframe, a latched map) is described once.
    """
    from . import features as feat
    from . import matching

    cfg = pair.config.replace(fpfh_radius_factor=SECOND_RADIUS_FACTOR)
    fs = feat.from_config(pair.source.points, cfg, pair.source.viewpoint, "source")
    memo, key = pair.target_features.memo, ("sc2pcr_r3 features", SECOND_RADIUS_FACTOR)
    ft = memo.get(key)
    if ft is None:
        ft = memo[key] = feat.from_config(pair.target.points, cfg, pair.target.viewpoint, "target")
    corr = matching.match(fs, ft, cfg.max_correspondences, cfg.mutual, 0, cfg.seed, device=cfg.device)
    return _sc2pcr(corr, cfg)


@lru_cache(maxsize=1)
def _kiss_import_error() -> str:
    try:
        import kiss_matcher  # noqa: F401
    except Exception as exc:   # a broken binary wheel raises more than ImportError
        return f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}".rstrip(": ")
    return ""


@lru_cache(maxsize=16)
def _kiss_voxel_error(voxel: float) -> str:
    """KISS-Matcher's own objection to ``voxel`` ("" if none): it refuses small voxels (below ~1 cm, so
    every 2 mm object scan) when its config is built, which would otherwise fail every pair.
    """
    import kiss_matcher

    try:
        kiss_matcher.KISSMatcherConfig(voxel_size=float(voxel))
    except Exception as exc:   # RuntimeError from its C++ check
        return str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return ""


def _check_kiss(config: ConfigLike) -> None:
    why = _kiss_import_error()
    if why:
        raise SourceUnavailable(f"kiss_matcher unavailable ({why}; pip install kiss-matcher)")
    voxel = getattr(config, "voxel_size", None)
    if voxel is not None and (why := _kiss_voxel_error(float(voxel))):
        raise SourceUnavailable(f"kiss_matcher refuses voxel_size {float(voxel):g} m ({why.rstrip('.')}); "
                                "leave it out for small objects")


def kiss_matcher_pose(src_pts: np.ndarray, tgt_pts: np.ndarray, voxel: float) -> Tuple[np.ndarray, bool]:
    """KISS-Matcher with its default config at ``voxel`` on the raw clouds: (pose, whether it is valid);
    the identity when KISS-Matcher says its solution is not.
    """
    import kiss_matcher

    m = kiss_matcher.KISSMatcher(kiss_matcher.KISSMatcherConfig(voxel_size=float(voxel)))
    sol = m.estimate(np.asarray(src_pts, np.float32), np.asarray(tgt_pts, np.float32))
    T = np.eye(4)
    valid = bool(getattr(sol, "valid", True))
    if valid:
        T[:3, :3] = np.asarray(sol.rotation)
        T[:3, 3] = np.asarray(sol.translation).reshape(3)
    return T, valid


def _kiss_source(pair: PairInput) -> Candidates:
    T, valid = kiss_matcher_pose(pair.source.points, pair.target.points, pair.config.voxel_size)
    return Candidates.from_transforms(T) if valid and np.isfinite(T).all() else Candidates.empty()


def ransac_pose(pair: PairInput) -> Optional[np.ndarray]:
    """Open3D RANSAC on the pair's FPFH correspondences (between the keypoints), as its tutorial sets it:
    distance 1.5 voxels, edge-length 0.9 and distance checkers, 100 000 iterations, 0.999 confidence;
    Open3D's generator seeded with ``Config.seed`` first. None when no hypothesis had an inlier.
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    corr = pair.corr
    if len(corr) < 3:
        return None

    def cloud(f: Features):
        return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(f.xyz, np.float64)))

    pairs = o3d.utility.Vector2iVector(np.stack([corr.src_idx, corr.tgt_idx], axis=1).astype(np.int32))
    dist = 1.5 * pair.config.voxel_size
    o3d.utility.random.seed(int(pair.config.seed))
    res = reg.registration_ransac_based_on_correspondence(
        cloud(pair.source_features), cloud(pair.target_features), pairs, dist,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(dist)],
        reg.RANSACConvergenceCriteria(100000, 0.999))
    T = np.asarray(res.transformation, np.float64)
    return T if res.fitness > 0 and np.isfinite(T).all() else None


def _ransac_source(pair: PairInput) -> Candidates:
    T = ransac_pose(pair)
    return Candidates.empty() if T is None else Candidates.from_transforms(T)


SOURCES: Dict[str, Source] = {
    "sc2pcr": Source("sc2pcr", _sc2pcr_source, kept=False),
    "kiss_matcher": Source("kiss_matcher", _kiss_source, check=_check_kiss),
    "ransac": Source("ransac", _ransac_source),
    "sc2pcr_r3": Source("sc2pcr_r3", _sc2pcr_second_radius, kept=False),
}


# ------------------------------------------------------------------------------------------- the config
def parse(text: str) -> Tuple[str, ...]:
    """``"sc2pcr, kiss_matcher"`` → the names; ValueError with the reason."""
    names = tuple(t.strip() for t in text.split(","))
    if any(not n for n in names):
        raise ValueError(f"empty name in {text!r} (comma-separated, e.g. sc2pcr,kiss_matcher)")
    for n in names:
        if n not in SOURCES:
            raise ValueError(f"unknown source {n!r} (use {', '.join(SOURCES)})")
    if names[0] != FIRST:
        raise ValueError(f"must start with {FIRST} (e.g. {FIRST},{names[0]}): the shortlist ranks its "
                         "candidates and the others join it")
    if len(set(names)) < len(names):
        raise ValueError(f"a source named twice in {text!r}")
    return names


def check(names, config: ConfigLike = None) -> None:
    """Raise SourceUnavailable when a named source cannot run: its library does not import, or it refuses
    ``config`` (KISS-Matcher and a voxel below its minimum).
    """
    for n in names:
        if SOURCES[n].check is not None:
            SOURCES[n].check(config)


# ------------------------------------------------------------------------------------------ the pipeline
@dataclass
class Generated:
    """Every source's candidates in shortlist order: SC2-PCR's, then the ranked sources', then the kept
    sources' (``num_kept`` of them, at the end). ``timings_ms`` under each source's timing key.
    """

    candidates: Candidates
    num_kept: int
    timings_ms: Dict[str, float]
    errors: Dict[str, str]


def generate(pair: PairInput, names=None) -> Generated:
    """Run the sources (default: ``pair.config.candidate_sources``) on one pair.

    SC2-PCR's own errors propagate as they always did; another source's error costs its candidates for
    this pair only (recorded in ``errors``, warned once per source and kind of error).
    """
    names = parse(pair.config.candidate_sources if names is None else names)
    ranked, kept, timings, errors = [], [], {}, {}
    for name in names:
        src = SOURCES[name]
        if name == FIRST:
            cands, ms = run(src, pair)
        else:
            t0 = time.perf_counter()
            try:
                cands, ms = run(src, pair)
            except Exception as exc:  # noqa: BLE001 - an extra source must not fail the registration
                cands, ms = Candidates.empty().labelled(name), (time.perf_counter() - t0) * 1000.0
                errors[name] = f"{type(exc).__name__}: {exc}"
                warnings.warn(f"candidate source {name} failed on a pair ({type(exc).__name__}); "
                              "it gives no candidate for it", RuntimeWarning, stacklevel=2)
        timings[src.timing_key] = ms
        (kept if src.kept else ranked).append(cands)
    out = ranked[0]
    for c in ranked[1:] + kept:
        out = out.concat(c)
    return Generated(candidates=out, num_kept=int(sum(len(c) for c in kept)), timings_ms=timings, errors=errors)
