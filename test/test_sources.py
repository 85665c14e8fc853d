"""Candidate sources (deep_pe_ros/sources.py): the interface, labels through the pipeline, the evaluator
choosing another source's pose, the config field and its flag, and SC2-PCR alone unchanged.
"""

from __future__ import annotations

import dataclasses
import sys

import numpy as np
import pytest
from scenes import room_pair

from deep_pe_ros import sc2pcr, sources
from deep_pe_ros.config import ConfigError, preset
from deep_pe_ros.geometry import make_T, rotation_about
from deep_pe_ros.metrics import is_success
from deep_pe_ros.pipeline import Pipeline, prepare, select, shortlist
from deep_pe_ros.structures import Candidates

ALL = "sc2pcr,kiss_matcher,ransac"


@pytest.fixture(scope="module")
def pair():
    return room_pair()


@pytest.fixture(scope="module")
def deep_pe():
    return Pipeline(preset("indoor"), warmup=False).evaluator


def _with(cfg_sources: str):
    return preset("indoor", candidate_sources=cfg_sources)


def test_the_interface_names_times_and_labels():
    assert list(sources.SOURCES)[0] == "sc2pcr"
    assert {"sc2pcr", "kiss_matcher", "ransac", "sc2pcr_r3"} <= set(sources.SOURCES)
    for name, s in sources.SOURCES.items():
        assert s.name == name
        assert s.timing_key == ("sc2pcr" if name == "sc2pcr" else f"source.{name}")
    two = Candidates.from_transforms(np.stack([np.eye(4)] * 2), source="x")
    mine = sources.Source("mine", lambda pair: two)
    cands, ms = sources.run(mine, pair=None)
    assert list(cands.source) == ["mine", "mine"] and ms >= 0.0
    both = cands.concat(Candidates.from_transforms(np.eye(4)))          # external hypotheses' own label
    assert list(both.source) == ["mine", "mine", "hypothesis"]
    assert list(both.subset([2, 0]).source) == ["hypothesis", "mine"]
    assert Candidates(R=np.zeros((3, 3, 3)), t=np.zeros((3, 3)), seeds=np.arange(3)).source.tolist() == ["sc2pcr"] * 3


@pytest.mark.parametrize("bad, why", [("kiss_matcher", "must start with sc2pcr"),
                                      ("sc2pcr,foo", "unknown source 'foo'"), ("sc2pcr,,ransac", "empty name"),
                                      ("", "empty name"), ("sc2pcr,ransac,ransac", "named twice")])
def test_unknown_or_malformed_names_are_refused(bad, why):
    with pytest.raises(ConfigError, match=f"^candidate_sources: .*{why}"):
        preset("indoor", candidate_sources=bad)
    with pytest.raises(ConfigError, match="^candidate_sources: "):
        preset("outdoor", candidate_sources=3)
    assert preset("indoor", candidate_sources=" sc2pcr , ransac ").sources == ("sc2pcr", "ransac")


def test_kiss_matcher_that_does_not_import_is_refused_at_validate(monkeypatch):
    sources._kiss_import_error.cache_clear()
    monkeypatch.setitem(sys.modules, "kiss_matcher", None)          # import kiss_matcher -> ImportError
    try:
        with pytest.raises(ConfigError, match=r"^candidate_sources: kiss_matcher unavailable \(\w+Error: "):
            preset("outdoor", candidate_sources="sc2pcr,kiss_matcher")
        assert preset("outdoor", candidate_sources="sc2pcr,ransac").sources == ("sc2pcr", "ransac")
    finally:
        sources._kiss_import_error.cache_clear()


def test_kiss_matcher_is_refused_at_validate_for_a_voxel_it_cannot_take():
    # KISS-Matcher raises "Too small voxel size" for a 2 mm voxel when its config is built: refused once,
    # with its reason, instead of a warning and no candidate on every object pair.
    with pytest.raises(ConfigError, match=r"^candidate_sources: kiss_matcher refuses voxel_size 0.002 m \(Too small"):
        preset("object", candidate_sources="sc2pcr,kiss_matcher")
    with pytest.raises(ConfigError, match="refuses voxel_size"):
        preset("outdoor", candidate_sources="sc2pcr,kiss_matcher").replace(voxel_size=0.002)
    assert preset("indoor", candidate_sources="sc2pcr,kiss_matcher").sources == ("sc2pcr", "kiss_matcher")
    assert preset("object", candidate_sources="sc2pcr,ransac").sources == ("sc2pcr", "ransac")


def test_every_preset_defaults_to_what_was_measured():
    """benchmarks/sources: no extra source paid on the real pairs (docs/design.md), so every preset keeps
    SC2-PCR alone; a preset switch resets the parameter.
    """
    from deep_pe_ros.ros import params as P

    for name in ("indoor", "object", "outdoor"):
        assert preset(name).candidate_sources == "sc2pcr" and preset(name).sources == ("sc2pcr",)
        assert P.preset_values(name)["candidate_sources"] == "sc2pcr"


def test_labels_timings_and_the_kept_tail_through_the_pipeline(pair, deep_pe):
    src, tgt, T = pair
    hyp = T.copy()
    hyp[:3, 3] += 2.0
    cfg = _with(ALL)
    prep = prepare(src, tgt, cfg, hypotheses=hyp[None])
    labels = prep.candidates.source
    n = int((labels == "sc2pcr").sum())
    assert n == len(prep.ctx.corr) // 5 and (labels[:n] == "sc2pcr").all()
    assert list(labels[n:]) == ["kiss_matcher", "ransac", "hypothesis"] and prep.num_hypotheses == 3
    assert {"sc2pcr", "source.kiss_matcher", "source.ransac"} <= set(prep.timings_ms)
    sl = shortlist(prep.cc, cfg, prep.num_hypotheses)
    assert set(range(n, n + 3)) <= set(sl.tolist())                 # the kept ones always reach the evaluator
    ok = is_success(prep.candidates.T, T, "indoor")
    assert ok[labels == "kiss_matcher"].all() and ok[labels == "ransac"].all() and not ok[-1]
    res = select(prep, deep_pe, cfg)
    assert res.candidates.source is prep.candidates.source and res.candidates.source[-1] == "hypothesis"
    assert is_success(res.transform, T, "indoor") and not res.failed


def test_ransac_source_is_deterministic(pair):
    src, tgt, _ = pair
    a, b = (prepare(src, tgt, _with("sc2pcr,ransac")) for _ in range(2))
    np.testing.assert_array_equal(a.candidates.T[-1], b.candidates.T[-1])


def _scrambled(monkeypatch):
    """FPFH correspondences permuted (so refinement cannot rescue a wrong pose), and SC2-PCR's every
    candidate moved 1.5 m and turned 40° on top: none of its candidates is correct.
    """
    from deep_pe_ros import matching

    match = matching.match

    def permuted(*args, **kwargs):
        c = match(*args, **kwargs)
        perm = np.random.default_rng(0).permutation(len(c))
        return dataclasses.replace(c, tgt_idx=c.tgt_idx[perm], Q=c.Q[perm])
    wrong = make_T(rotation_about(np.array([0.0, 0.0, 1.0]), np.deg2rad(40)), np.array([1.5, 0.0, 0.0]))

    def moved(p):
        T = wrong @ sources._sc2pcr_source(p).T
        return Candidates.from_transforms(T, source="sc2pcr")
    monkeypatch.setattr(matching, "match", permuted)
    monkeypatch.setitem(sources.SOURCES, "sc2pcr", sources.Source("sc2pcr", moved, kept=False))


def test_another_sources_correct_pose_is_chosen_when_sc2pcr_has_none(pair, deep_pe, monkeypatch):
    src, tgt, T = pair
    _scrambled(monkeypatch)
    alone = prepare(src, tgt, _with("sc2pcr"))
    assert len(alone.candidates) and not is_success(alone.candidates.T, T, "indoor").any()
    assert not is_success(select(alone, deep_pe, alone.ctx.config).transform, T, "indoor")
    cfg = _with("sc2pcr,kiss_matcher")
    prep = prepare(src, tgt, cfg)
    res = select(prep, deep_pe, cfg)
    assert res.candidates.source[res.best] == "kiss_matcher"
    assert is_success(res.transform, T, "indoor") and res.confidence > cfg.lambda_ and not res.failed


def test_a_source_that_raises_gives_no_candidate_and_is_recorded(pair, monkeypatch):
    src, tgt, _ = pair

    def boom(p):
        raise RuntimeError("no solution")
    monkeypatch.setitem(sources.SOURCES, "ransac", sources.Source("ransac", boom))
    with pytest.warns(RuntimeWarning, match="candidate source ransac failed"):
        prep = prepare(src, tgt, _with("sc2pcr,ransac"))
    assert prep.source_errors == {"ransac": "RuntimeError: no solution"} and prep.num_hypotheses == 0
    assert (prep.candidates.source == "sc2pcr").all() and "source.ransac" in prep.timings_ms


def test_sc2pcr_alone_is_sc2pcr_bit_for_bit(pair, deep_pe):
    """The default source list gives exactly SC2-PCR's candidates, and the union keeps them first, unchanged."""
    src, tgt, _ = pair
    cfg = preset("indoor")
    prep = prepare(src, tgt, cfg)
    c = prep.ctx.corr
    direct = sc2pcr.generate(c.P, c.Q, cfg.d_thr, cfg.nms_radius, cfg.seed_ratio, cfg.k1, cfg.k2, cfg.n_pow,
                             device=cfg.device, count_gemm=cfg.count_gemm)
    np.testing.assert_array_equal(prep.candidates.R, direct.R)
    np.testing.assert_array_equal(prep.candidates.t, direct.t)
    np.testing.assert_array_equal(prep.candidates.seeds, direct.seeds)
    assert prep.num_hypotheses == 0 and not any(k.startswith("source.") for k in prep.timings_ms)
    union = prepare(src, tgt, _with(ALL))
    n = len(direct)
    np.testing.assert_array_equal(union.candidates.T[:n], prep.candidates.T)
    np.testing.assert_array_equal(union.cc[:n], prep.cc)


def test_second_radius_source_is_ranked_with_sc2pcrs(pair):
    src, tgt, T = pair
    prep = prepare(src, tgt, _with("sc2pcr,sc2pcr_r3,ransac"))
    labels = prep.candidates.source
    assert prep.num_hypotheses == 1 and labels[-1] == "ransac"
    r3 = np.nonzero(labels == "sc2pcr_r3")[0]
    assert len(r3) and r3.min() > np.nonzero(labels == "sc2pcr")[0].max()     # after SC2-PCR's, before the kept
    assert is_success(prep.candidates.T[r3], T, "indoor").any()


def test_second_radius_target_features_are_kept_with_a_reused_target(pair, monkeypatch):
    from deep_pe_ros import features as feat

    src, tgt, _ = pair
    pipe = Pipeline(_with("sc2pcr,sc2pcr_r3"), warmup=False)
    first = pipe.register(src, tgt)
    described = []
    from_config = feat.from_config
    monkeypatch.setattr(feat, "from_config", lambda pts, cfg, vp, what: described.append(what) or
                        from_config(pts, cfg, vp, what))
    again = pipe.register(src + np.float32(0.01), tgt)         # another source, the same target
    assert again.target_reused and described == ["source", "source"]    # keypoints and second radius
    assert (again.candidates.source == "sc2pcr_r3").sum() == (first.candidates.source == "sc2pcr_r3").sum()


def test_the_parameter_and_its_flag():
    from deep_pe_ros.ros import params as P
    from deep_pe_ros.tools.cli import build_parser, register_config

    row = P.BY_NAME["candidate_sources"]
    assert row.field == "candidate_sources" and row.kind is str
    assert P.config_from({"config": "indoor", "candidate_sources": ALL}).sources == tuple(ALL.split(","))
    with pytest.raises(ConfigError, match="^candidate_sources: unknown source 'icp'"):
        P.config_from({"config": "indoor", "candidate_sources": "sc2pcr,icp"})
    args = build_parser(plugins=False).parse_args(["register", "a.npy", "b.npy", "--candidate-sources", ALL])
    assert register_config(args).candidate_sources == ALL
