"""The δ shortlist's pre-scores: CC (the default), MSAC and pose NMS."""

from __future__ import annotations

import numpy as np
import pytest

from deep_pe_ros.config import ConfigError, preset
from deep_pe_ros.geometry import rotation_about
from deep_pe_ros.pipeline import msac_score, nms_order, shortlist
from deep_pe_ros.structures import Candidates


def _cands(angles_deg, shifts):
    R = np.stack([rotation_about(np.array([0.0, 0.0, 1.0]), np.radians(a)) for a in angles_deg])
    t = np.asarray(shifts, np.float64)
    T = np.tile(np.eye(4), (len(R), 1, 1))
    T[:, :3, :3], T[:, :3, 3] = R, t
    return Candidates.from_transforms(T)


def test_msac_prefers_tighter_inliers_at_equal_count():
    res = np.array([[0.01, 0.02, 0.5], [0.09, 0.09, 0.5]])        # both: two inliers within tau = 0.1
    s = msac_score(res, 0.1)
    assert s[0] > s[1] > 0
    cfg = preset("indoor", delta=0.5, shortlist_prescore="msac")
    cc = np.array([2.0, 2.0])
    assert list(shortlist(cc, cfg, msac=s[::-1])) == [1]
    with pytest.raises(ValueError, match="msac"):
        shortlist(cc, cfg)


def test_pose_nms_puts_near_duplicates_after_every_distinct_pose():
    c = _cands([0, 1, 40, 2, 90], [[0, 0, 0], [0.01, 0, 0], [0, 0, 0], [0, 0.02, 0], [1, 0, 0]])
    cc = np.array([50.0, 48.0, 30.0, 45.0, 10.0])
    order = nms_order(cc, c.R, c.t, deg=5.0, trans=0.15)
    assert list(order) == [0, 2, 4, 1, 3]                    # distinct by CC, then the duplicates by CC
    cfg = preset("indoor", voxel_size=0.05, delta=0.6, shortlist_prescore="nms")
    assert list(shortlist(cc, cfg, candidates=c)) == [0, 2, 4]
    assert list(shortlist(cc, cfg.replace(shortlist_prescore="cc"))) == [0, 1, 3]
    # the kept hypotheses stay last, whatever the rule
    assert list(shortlist(np.append(cc, 0.0), cfg, num_hypotheses=1, candidates=c.concat(c.subset([0]))))[-1] == 5


def test_prescore_is_validated():
    with pytest.raises(ConfigError, match="shortlist_prescore"):
        preset("indoor", shortlist_prescore="random")


# --- shortlist_raw_top: the raw network's best candidates join the pre-score's shortlist ----------------------
def test_raw_top_appends_the_best_missing_candidates_in_score_order():
    from deep_pe_ros.pipeline import with_raw_top

    sl = np.array([3, 0, 1])
    raw = np.array([0.9, 0.1, 0.8, 0.95, 0.2, 0.99])
    assert list(with_raw_top(sl, raw, 0)) == [3, 0, 1]
    assert list(with_raw_top(sl, raw, 1)) == [3, 0, 1, 5]
    assert list(with_raw_top(sl, raw, 3)) == [3, 0, 1, 5]           # 3 and 0 are already in
    assert list(with_raw_top(sl, raw, 4)) == [3, 0, 1, 5, 2]
    assert list(with_raw_top(sl, None, 4)) == [3, 0, 1]
    assert list(with_raw_top(sl, raw, 100)) == [3, 0, 1, 5, 2, 4]  # never a duplicate


def test_raw_top_is_validated_and_is_a_node_parameter_and_a_flag():
    from deep_pe_ros.ros import params as P
    from deep_pe_ros.tools.cli import build_parser, register_config

    for bad in (-1, 10_001, 2.5):
        with pytest.raises(ConfigError, match="^shortlist_raw_top"):
            preset("outdoor", shortlist_raw_top=bad)
    assert P.BY_NAME["shortlist_raw_top"].field == "shortlist_raw_top"
    assert P.config_from({"config": "indoor", "shortlist_raw_top": 7}).shortlist_raw_top == 7
    args = build_parser(plugins=False).parse_args(["register", "a.npy", "b.npy", "--shortlist-raw-top", "5"])
    assert register_config(args).shortlist_raw_top == 5


def test_a_correct_pose_left_out_by_the_counts_is_chosen_when_the_network_rates_it_best():
    """Nine wrong poses with the highest counts and one correct pose: a shortlist of one keeps a wrong
    pose; with shortlist_raw_top = 1 the network's best (the correct pose) is judged too and chosen.
    (The refinement may still pull a wrong pose in on this easy pair; what is tested is the choice.)
    """
    import dataclasses

    from scenes import room_pair

    from deep_pe_ros.geometry import make_T
    from deep_pe_ros.metrics import is_success
    from deep_pe_ros.pipeline import Pipeline, prepare, select

    src, tgt, T = room_pair(shuffle=False)
    cfg = preset("indoor", delta=0.1)
    prep = prepare(src, tgt, cfg)
    good = prep.candidates.T[is_success(prep.candidates.T, T, "indoor")][:1]
    assert len(good) == 1
    offsets = [make_T(rotation_about(np.array([0.0, 0.0, 1.0]), np.deg2rad(20 + 15 * i)), np.array([1.0, 0.2 * i, 0]))
               for i in range(9)]
    poses = np.concatenate([np.stack([o @ good[0] for o in offsets]), good])
    cands = Candidates.from_transforms(poses)
    cc = np.r_[np.arange(100.0, 91.0, -1.0), 10.0]             # the wrong poses count highest
    prep = dataclasses.replace(prep, candidates=cands, cc=cc, num_hypotheses=0)
    ev = Pipeline(cfg, warmup=False).evaluator
    plain = select(prep, ev, cfg)
    assert list(plain.shortlist) == [0] and plain.best == 0
    cfg1 = cfg.replace(shortlist_raw_top=1)
    res = select(prep, ev, cfg1)
    assert list(res.shortlist) == [0, 9] and res.best == 9 and res.confidences[1] > res.confidences[0]
    assert is_success(res.transform, T, "indoor") and not res.failed
    # the shortlisted candidates' raw scores are the network's own (scored with all, or alone)
    alone = ev.score(cands.subset(res.shortlist), prep.ctx)
    np.testing.assert_allclose(res.confidences, alone.confidence, rtol=1e-5, atol=1e-6)
    assert res.timings_ms["evaluation.score"] > 0
