"""Fit the trust head of one Deep-PE weights file on generated cue sets (from collect.py).

    .venv/bin/python training/fit.py --weights deep_pe_ros/weights/deep_pe_indoor.pt \
        --select runs/cues/train_indoor_lo ... --calibrate runs/cues/val_indoor_lo ... [--out HEAD.json]

Selection weights: listwise on the ``--select`` sets (each pair's δ shortlist, correct candidates as
targets). Calibration: logistic on the chosen candidate of every ``--calibrate`` pair (label: the chosen
candidate is correct). Pairs with overlap < 5 % (the ``none`` bin) count every candidate as wrong: with
nothing shared no pose can be verified. Only generated data may be passed here (the real dev set is for
checking, never for fitting); the sets used are written into the head's ``meta``.
"""

from __future__ import annotations

import argparse
import glob
import json
from pathlib import Path

import numpy as np

from deep_pe_ros.confidence import (
    CALIBRATION_FEATURES,
    CALIBRATION_SIGNS,
    SELECT_FEATURES,
    TrustHead,
    calibration_matrix,
    file_sha256,
    fit_listwise,
    fit_logistic,
    head_path_for,
)
from deep_pe_ros.metrics import expected_calibration_error
from deep_pe_ros.tools.data.store import refuse_real

NO_OVERLAP = 0.05


def load_cues(dirs):
    out = []
    for d in dirs:
        for f in sorted(glob.glob(str(Path(d) / "*.npz"))):
            z = np.load(f)
            p = {k: z[k] for k in z.files}
            p["set"] = Path(d).name
            sl = p["shortlist"]
            ok = p["ok"].astype(bool) & (float(p["overlap"]) >= NO_OVERLAP)
            p["ok_sl"] = ok[sl]
            p["any_ok"] = bool(ok.any())
            out.append(p)
    return out


def shortlist_cues(head: TrustHead, p):
    sl = p["shortlist"]
    return head.cues(p["R"][sl], p["t"][sl], p["cc"][sl], p["conf"][sl], int(p["N"]), float(p["voxel"]))


def chosen(head: TrustHead, pairs, by_confidence: bool = False):
    """Per pair with candidates: (calibration row of the chosen candidate, its label, raw conf, set).

    The chosen one is the ranking score's best, or (``by_confidence``, as at inference) the candidate
    with the highest calibrated confidence under the head's current calibration weights.
    """
    X, y, raw, sets = [], [], [], []
    for p in pairs:
        if len(p["shortlist"]) == 0:
            continue
        cues = shortlist_cues(head, p)
        s, cal = head.apply(cues)
        i = int(np.argmax(cal if by_confidence else s))
        X.append(calibration_matrix(cues, s)[i])
        y.append(bool(p["ok_sl"][i]))
        raw.append(float(cues.conf[i]))
        sets.append(p["set"])
    return np.array(X), np.array(y), np.array(raw), np.array(sets)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", required=True)
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--select", nargs="+", help="cue sets to fit the ranking weights on (listwise)")
    g.add_argument("--select-from", help="take the ranking weights (and support radius) of this fitted head; "
                   "only the calibration is fitted")
    ap.add_argument("--calibrate", nargs="+", required=True)
    ap.add_argument("--out")
    ap.add_argument("--preset", help="fit for this preset's data: writes WEIGHTS_STEM.PRESET.trust.json")
    ap.add_argument("--l2", type=float, default=1e-2)
    ap.add_argument("--free-signs", action="store_true", help="no sign constraints on the calibration weights")
    ap.add_argument("--logit-jitter", type=float, default=0.0,
                    help="repeat calibration rows with the network logit shifted by N(0, J^2) (robustness)")
    ap.add_argument("--support-deg", type=float, default=10.0)
    ap.add_argument("--support-voxels", type=float, default=6.0)
    args = ap.parse_args(argv)
    refuse_real((args.select or []) + args.calibrate, "fit")
    cal_pairs = load_cues(args.calibrate)
    head = TrustHead(select_w=np.zeros(len(SELECT_FEATURES)), cal_w=np.zeros(len(CALIBRATION_FEATURES)),
                     cal_b=0.0, support_deg=args.support_deg, support_voxels=args.support_voxels)
    init = np.zeros(len(SELECT_FEATURES))
    init[0] = 1.0                                     # start from "the network's ranking"
    if args.select_from:
        src = TrustHead.load(args.select_from)
        head.select_w, head.support_deg, head.support_voxels = src.select_w, src.support_deg, src.support_voxels
        select_sets = [f"{args.select_from}: " + ", ".join(src.meta.get("select_sets", []))]
        groups = []
    else:
        sel_pairs = load_cues(args.select)
        select_sets = [str(d) for d in args.select]
        groups = [(shortlist_cues(head, p).select_matrix(), p["ok_sl"]) for p in sel_pairs if len(p["shortlist"])]
        head.select_w = fit_listwise(groups, init=init)

    def top1(w):
        hits = [ok[int(np.argmax(X @ w))] for X, ok in groups if ok.any()]
        return float(np.mean(hits)) if hits else None

    signs = None if args.free_signs else CALIBRATION_SIGNS

    def fit_rows(X, y):
        # Logit jitter: the network's output scale is what moves most off its training domain (real
        # correct poses at 0.90 where generated ones sit at 0.99), so every row is repeated with its
        # logit (and the ranking score's share of it) shifted by N(0, jitter²): the fit cannot lean on
        # the logit's exact level alone and must use the consensus cues as well.
        if args.logit_jitter > 0:
            rng = np.random.default_rng(0)
            k = 8
            d = rng.normal(0.0, args.logit_jitter, (k, len(X)))
            Xs = np.repeat(X[None], k, 0)
            Xs[:, :, CALIBRATION_FEATURES.index("logit")] += d
            Xs[:, :, CALIBRATION_FEATURES.index("score")] += head.select_w[0] * d
            X, y = np.concatenate([X, Xs.reshape(-1, X.shape[1])]), np.concatenate([y, np.tile(y, k)])
        return fit_logistic(X, y, l2=args.l2, signs=signs)

    X, y, raw, sets = chosen(head, cal_pairs)
    head.cal_w, head.cal_b = fit_rows(X, y)
    for _ in range(3):     # inference picks the most confident candidate: calibrate on that choice
        X, y, raw, sets = chosen(head, cal_pairs, by_confidence=True)
        head.cal_w, head.cal_b = fit_rows(X, y)
    w, b = head.cal_w, head.cal_b
    conf = 1.0 / (1.0 + np.exp(-(X @ w + b)))
    ece_raw = expected_calibration_error(raw, y).ece
    ece_cal = expected_calibration_error(conf, y).ece
    report = {
        "select_pairs": len(groups), "select_top1_network": top1(init), "select_top1_head": top1(head.select_w),
        "calibrate_pairs": int(len(y)), "calibrate_correct": int(y.sum()),
        "ece_network": float(ece_raw), "ece_head": float(ece_cal),
        "flag@0.5_wrong_head": float(np.mean(conf[~y] < 0.5)) if (~y).any() else None,
        "flag@0.5_correct_head": float(np.mean(conf[y] < 0.5)) if y.any() else None,
        "flag@0.5_wrong_network": float(np.mean(raw[~y] < 0.5)) if (~y).any() else None,
    }
    head.meta = {"weights": Path(args.weights).name, "weights_sha256": file_sha256(args.weights),
                 "select_sets": select_sets, "calibrate_sets": [str(d) for d in args.calibrate],
                 "l2": args.l2, "logit_jitter": args.logit_jitter,
                 "signs": None if args.free_signs else list(CALIBRATION_SIGNS), "fit": report}
    out = Path(args.out) if args.out else head_path_for(args.weights, args.preset)
    head.save(out)
    print(json.dumps({"out": str(out), "select_w": head.select_w.round(4).tolist(),
                      "cal_w": head.cal_w.round(4).tolist(), "cal_b": round(head.cal_b, 4), **report}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
