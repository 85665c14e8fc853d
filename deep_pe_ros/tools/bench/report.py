"""Turn benchmark records into the paper's tables (Markdown + CSV) and plots (PNG)."""

from __future__ import annotations

import csv
import re
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from ...metrics import ece_if_calibrated, expected_calibration_error, false_alarm_rate, false_alarms_if_calibrated, fsrr

IR_BUCKETS = (0.0, 0.01, 0.02, 0.05, 0.10, 0.20, 1.01)
STAGES = ("features", "matching", "sc2pcr")


OVERLAP_BINS = ("< 10 %", "10–30 %", "> 30 %", "overlap unknown")
OBJECT_RULE = ("object: 15° and 6 voxels (the 3DMatch 15° / 0.3 m rule scaled to the object's voxel; 1.2 cm at "
               "2 mm).")
ECE_BINS = 10
DEFAULT_LAMBDA = 0.5          # Config.lambda_; records since the object kind carry the run's own value


def _sets(records) -> List[str]:
    seen: List[str] = []
    for r in records:
        if r["set"] not in seen:
            seen.append(r["set"])
    return seen


def _methods(records) -> List[str]:
    seen: List[str] = []
    for r in records:
        for m in r["methods"]:
            if m not in seen:
                seen.append(m)
    return seen


def overlap_bin(overlap) -> str:
    """``< 10 %``, ``10–30 %`` (overlap < 0.30) or ``> 30 %``; ``overlap unknown`` without one."""
    if overlap is None or not np.isfinite(overlap):
        return "overlap unknown"
    return "< 10 %" if overlap < 0.10 else "10–30 %" if overlap < 0.30 else "> 30 %"


# LiDAR revisit pairs (records carrying the manifest's distance / direction, `--bin revisit` sets)
REVISIT_DISTANCES = ((5.0, "< 5 m"), (10.0, "5–10 m"), (20.0, "10–20 m"), (30.0, "20–30 m"), (np.inf, "> 30 m"))
REVISIT_DIRECTIONS = {"same": "same direction", "crossing": "crossing (45–135°)", "opposite": "opposite direction"}


def revisit_bins(record: dict) -> List[str]:
    """A revisit pair's distance bin and direction label (``[]`` for pairs without revisit metadata)."""
    if record.get("direction") is None or record.get("distance") is None:
        return []
    dist = next(label for top, label in REVISIT_DISTANCES if record["distance"] < top)
    return [dist, REVISIT_DIRECTIONS.get(record["direction"], record["direction"])]


def groups_of(records, sets: Optional[List[str]] = None) -> Dict[str, List[dict]]:
    """The report's subgroups: per set (and kind, where a set mixes kinds) and overlap bin.

    A set of one kind gives ``SET 10–30 %``, ``SET > 30 %`` (and ``SET < 10 %`` if any pair has overlap
    below 10 %); a set that mixes kinds gives ``SET/KIND`` and ``SET/KIND BIN`` for each kind. Empty
    groups are left out; order: sets, kinds as they first occur, bins from low to high overlap. Revisit
    pairs (see :func:`revisit_bins`) also give ``SET 5–10 m`` … ``SET 20–30 m`` and ``SET same direction``,
    ``SET crossing (45–135°)``, ``SET opposite direction``.
    """
    out: Dict[str, List[dict]] = {}
    for s in sets or _sets(records):
        recs = [r for r in records if r["set"] == s]
        kinds: List[str] = []
        for r in recs:
            if r["kind"] not in kinds:
                kinds.append(r["kind"])
        parts = [(f"{s}/{k}", [r for r in recs if r["kind"] == k]) for k in kinds] if len(kinds) > 1 else [(s, recs)]
        for name, rs in parts:
            if len(kinds) > 1:
                out[name] = rs
            for label in OVERLAP_BINS:
                b = [r for r in rs if overlap_bin(r.get("overlap")) == label]
                if b:
                    out[f"{name} {label}"] = b
            for label in [lab for _, lab in REVISIT_DISTANCES] + list(REVISIT_DIRECTIONS.values()):
                b = [r for r in rs if label in revisit_bins(r)]
                if b:
                    out[f"{name} {label}"] = b
    return out


def _fmt(x, nd=1):
    return "–" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.{nd}f}"


def _table(header: List[str], rows: List[List[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out)


def _rr(recs, method):
    ms = [r["methods"][method] for r in recs if method in r["methods"]]
    if not ms:
        return None, None, None, 0
    ok = [m for m in ms if m["success"]]
    rr = 100.0 * len(ok) / len(ms)
    rre = float(np.mean([m["rre_deg"] for m in ok])) if ok else None
    rte = float(np.mean([m["rte_m"] for m in ok])) * 100 if ok else None
    return rr, rre, rte, len(ms)


def _pct(values, q):
    return float(np.percentile(values, q)) if len(values) else float("nan")


def _why_missing(recs, method) -> Optional[str]:
    """The 'unavailable (...)' reason of a method that ran on none of ``recs``, if one was recorded."""
    for r in recs:
        why = r.get("unavailable", {}).get(method)
        if why:
            return why
    return None


def _table1(groups: Dict[str, List[dict]], methods, unavailable, delta) -> str:
    names = list(groups)
    header = ["method"] + [f"{g} RR (%)" for g in names] + [f"{g} RRE (°) / RTE (cm)" for g in names]
    rows = []
    for m in methods:
        stats = [_rr(groups[g], m) for g in names]
        cells = [m]
        cells += [_fmt(st[0]) if st[3] else (_why_missing(groups[g], m) or "–") for g, st in zip(names, stats)]
        cells += [f"{_fmt(st[1], 2)} / {_fmt(st[2], 2)}" for st in stats]
        rows.append(cells)
    for name, why in unavailable.items():
        rows.append([name] + [why] * len(names) + ["–"] * len(names))
    rows.append(["oracle (a correct candidate exists)"] +
                [_fmt(100 * np.mean([r["oracle"] for r in groups[g]])) for g in names] + ["–"] * len(names))
    rows.append([f"oracle within the δ = {delta} shortlist"] +
                [_fmt(100 * np.mean([r["oracle_in_shortlist"] for r in groups[g]])) for g in names] +
                ["–"] * len(names))
    return _table(header, rows)


def _is_peer(m: dict) -> bool:
    return "peer_ms" in m


def _default_lambda(records) -> float:
    lams = [r["lambda"] for r in records if r.get("lambda") is not None]
    return float(lams[0]) if lams else DEFAULT_LAMBDA


def _gate(m: dict, lam_default: float) -> bool:
    """Did a gate other than the confidence flag the pose (free-space violation, too few inliers, …)?"""
    if "gate" in m:
        return bool(m["gate"])
    if not m.get("failed"):
        return False
    if m.get("reason") is not None:                  # records without "gate"
        return not str(m["reason"]).startswith("confidence")
    conf = m.get("confidence")                       # records without a reason either
    return not (conf is not None and conf < lam_default)


def failure_detection(recs: List[dict], method: str, lam: Optional[float], lam_default: float = DEFAULT_LAMBDA):
    """Flags of ``method`` on ``recs`` (those it ran on) and the three shares they reach.

    Flagged at λ: confidence < λ or a gate fired; ``lam=None`` (evaluators without a confidence): the
    pipeline's ``failed`` flag. Returns a dict with counts and the shares (NaN where a group is empty) of
    failure scenes (no correct candidate), wrong answers (chosen pose not a success) and correct answers
    (false alarms) flagged.
    """
    recs = [r for r in recs if method in r["methods"]]
    _, flag, succ = flags(recs, method, lam, lam_default)
    return detection_shares(recs, flag, succ)


def detection_shares(recs: List[dict], flag: np.ndarray, succ: np.ndarray) -> dict:
    """The dict of :func:`failure_detection` from flags and successes already taken (see :func:`flags`)."""
    fail_scene = failure_scenes(recs, succ)

    def share(mask):
        return (int(flag[mask].sum()), int(mask.sum()), float(flag[mask].mean()) if mask.any() else float("nan"))

    # correct answers without a correct candidate: no-candidate pairs that are not failure scenes
    out = {"pairs": len(recs), "rescued": sum(not r["oracle"] for r in recs) - int(fail_scene.sum())}
    for key, mask in (("failure_scenes", fail_scene), ("wrong", ~succ), ("correct", succ)):
        k, n, f = share(mask)
        out[key] = n
        out[f"{key}_flagged"] = k
        out[f"{key}_flagged_rate"] = f
    return out


def flags(recs: List[dict], method: str, lam: Optional[float], lam_default: float = DEFAULT_LAMBDA):
    """(confidence, flagged, success) of ``method`` on ``recs`` (each must hold it), the rule of
    :func:`failure_detection`; confidence is NaN where the method gives none.
    """
    ms = [r["methods"][method] for r in recs]
    conf = np.array([np.nan if m.get("confidence") is None else m["confidence"] for m in ms], float)
    if lam is None:
        flag = np.array([bool(m["failed"]) for m in ms], bool)
    else:
        gate = np.array([_gate(m, lam_default) for m in ms], bool)
        flag = (conf < lam) | gate
    return conf, flag, np.array([bool(m["success"]) for m in ms], bool)


def failure_scenes(recs: List[dict], success: np.ndarray) -> np.ndarray:
    """Pairs whose candidates hold no correct pose *and* whose answer is wrong.

    The paper's failure scene (no correct candidate) assumed that nothing after the evaluator can make
    a pose correct, so "failed" was the only right answer. The final ICP sometimes does: such a pair is
    a correct answer, and flagging it would be a false alarm, so it is counted there, not here.
    """
    return np.array([not r["oracle"] for r in recs], bool) & ~np.asarray(success, bool)


def _detection_at(recs: List[dict], method: str, lam: float, lam_default: float):
    """:func:`failure_detection` at λ and the false alarms calibration implies, from one set of flags."""
    conf, flag, succ = flags(recs, method, lam, lam_default)
    d = detection_shares(recs, flag, succ)
    return d, false_alarms_if_calibrated(conf, flag, d["correct_flagged_rate"])


def _fa_fields(fa) -> dict:
    keys = ("expected", "median", "p90", "p_value")
    return {f"false_alarms_if_calibrated_{k}": (float("nan") if fa is None else getattr(fa, k)) for k in keys}


def _fa_cell(fa) -> str:
    if not np.isfinite(fa.expected):
        return "–"
    return (f"{_fmt(100 * fa.expected, 1)} %; {_fmt(100 * fa.median, 1)} / {_fmt(100 * fa.p90, 1)} %; "
            f"{_fmt(fa.p_value, 2)}")


def _share_cell(d, key, nd=0, counts=False):
    f, k, n = d[f"{key}_flagged_rate"], d[f"{key}_flagged"], d[key]
    if not n:
        return "–"
    return f"{_fmt(100 * f, nd)} % ({k}/{n})" if counts else _fmt(100 * f, nd)


def write_report(records: List[dict], opts, out: Path, machine: str, wall_s: float, engine: str = "",
                 errors: Optional[List[dict]] = None, resumed: Optional[Dict[str, float]] = None) -> str:
    """``resumed``: pair key → its own pair time (s) for pairs taken from records.jsonl, not run now."""
    sets = _sets(records)
    methods = _methods(records)
    by_set = {s: [r for r in records if r["set"] == s] for s in sets}
    sub = groups_of(records, sets)
    groups = {**by_set, **{g: v for g, v in sub.items() if g not in by_set}}
    lam_default = _default_lambda(records)
    unavailable: Dict[str, str] = {}
    for r in records:
        unavailable.update({k: v for k, v in r.get("unavailable", {}).items() if k not in methods})
    evaluators = [m for m in methods if any(m in r["methods"] and not _is_peer(r["methods"][m]) for r in records)]
    conf_methods = [m for m in methods if any(r["methods"].get(m, {}).get("confidence") is not None
                                               for r in records)]
    md = ["# deep-pe bench report", "",
          "Pairs: " + ", ".join(f"{s} {len(by_set[s])}" for s in sets) + f". δ = {opts.delta}. "
          f"Machine: {machine}. Wall time of this run: {wall_s:.0f} s"
          + (f", {engine}" if engine else "")
          + (f" ({len(records) - len(resumed)} pairs run now; {len(resumed)} resumed from records.jsonl, "
             f"{sum(resumed.values()):.0f} s of pair time when they ran)" if resumed else "") + ".", ""]
    if errors:
        md += [f"Pairs that raised ({len(errors)}; left out of every table, tried again by a rerun): "
               + "; ".join(f"{e['set']}/{e['pair']}: {e['error']}" for e in errors), ""]
    revisits = "; revisit pairs also by distance and direction" if any(revisit_bins(r) for r in records) else ""
    md += [f"Groups (set, kind where a set mixes kinds, overlap bin: < 10 %, 10–30 %, > 30 %{revisits}): "
           + ", ".join(f"{g} {len(v)}" for g, v in sub.items()) + ".", ""]

    # --- realism / data ----------------------------------------------------------------------------------
    rows = []
    for g, recs in groups.items():
        ir = np.array([r["inlier_ratio"] for r in recs])
        ov = np.array([r["overlap"] for r in recs], float)
        nc = np.array([r["num_correspondences"] for r in recs])
        rows.append([g, str(len(ir)), _fmt(100 * np.nanmean(ov)) if np.isfinite(ov).any() else "–",
                     _fmt(100 * np.mean(ir), 2), _fmt(100 * np.median(ir), 2), _fmt(100 * np.mean(ir > 0.05)),
                     _fmt(np.mean(nc), 0)])
    md += ["## Data: correspondence quality", "",
           _table(["group", "pairs", "mean overlap (%)", "mean inlier ratio (%)", "median IR (%)",
                   "FMR (IR > 5 %) (%)", "mean #corr"], rows), ""]

    # --- Table 1 --------------------------------------------------------------------------------------------
    md += ["## Table 1 analog: registration recall", "",
           "RR = share of pairs with RRE < 15° and RTE < 30 cm (indoor) or < 5° and < 60 cm (outdoor); RRE/RTE are "
           "means over the successful pairs. Evaluators choose among the same SC2-PCR candidates; peers run on the "
           "same pairs (RANSAC and FGR on the same FPFH features).", "", OBJECT_RULE, "",
           _table1(by_set, methods, unavailable, opts.delta), ""]
    if sub:
        md += ["### Registration recall by kind and overlap bin", "",
               _table1(sub, methods, unavailable, opts.delta), ""]
    rr_rows = []
    for g, recs in groups.items():
        for m in methods:
            rr, rre, rte, n = _rr(recs, m)
            if n:
                rr_rows.append({"group": g, "method": m, "pairs": n, "rr": rr, "rre_deg": rre, "rte_cm": rte})
        rr_rows.append({"group": g, "method": "oracle", "pairs": len(recs),
                        "rr": 100 * float(np.mean([r["oracle"] for r in recs])), "rre_deg": None, "rte_cm": None})
        rr_rows.append({"group": g, "method": "oracle_in_shortlist", "pairs": len(recs),
                        "rr": 100 * float(np.mean([r["oracle_in_shortlist"] for r in recs])), "rre_deg": None,
                        "rte_cm": None})

    # --- Table 2: time -------------------------------------------------------------------------------------
    rows = []
    for s in sets:
        recs = by_set[s]
        for st in STAGES + tuple(k for k in ("descriptor", "range_images") if all(k in r["timings_ms"] for r in recs)):
            v = [r["timings_ms"][st] for r in recs]
            rows.append([s, st, _fmt(np.median(v), 0), _fmt(_pct(v, 90), 0)])
        for m in methods:
            ev = [r["methods"][m].get("evaluation_ms") for r in recs if m in r["methods"]]
            ev = [x for x in ev if x is not None]
            if ev:
                rows.append([s, f"evaluation: {m}", _fmt(np.median(ev), 0), _fmt(_pct(ev, 90), 0)])
        for m in methods:
            tot = [r["methods"][m]["total_ms"] for r in recs if m in r["methods"]]
            if tot:
                rows.append([s, f"total: {m}", _fmt(np.median(tot), 0), _fmt(_pct(tot, 90), 0)])
    md += ["## Table 2 analog: time per pair (ms)", "",
           f"Measured on {machine}. Totals for RANSAC/FGR include our FPFH feature time; KISS-Matcher computes "
           "its own features.", "", _table(["set", "stage", "median", "p90"], rows), ""]

    md += _revisit_section(groups, methods, conf_methods, lam_default)

    # --- FSRR vs λ -------------------------------------------------------------------------------------------
    fs_rows = []
    if conf_methods:
        rows = []
        for m in conf_methods:
            for g, grecs in groups.items():
                recs = [r for r in grecs if m in r["methods"]]
                if not recs:
                    continue
                conf, _, succ = flags(recs, m, None)
                fail_scene = failure_scenes(recs, succ)
                cells = []
                for lam in opts.lambdas:
                    f, fa = fsrr(conf, fail_scene, lam), false_alarm_rate(conf, succ, lam)
                    fs_rows.append({"method": m, "set": recs[0]["set"], "group": g, "lambda": lam, "fsrr": f,
                                    "false_alarm": fa, "failure_scenes": int(fail_scene.sum()),
                                    "successes": int(succ.sum())})
                    cells.append(f"{_fmt(100 * f, 0)} / {_fmt(100 * fa, 0)}")
                rows.append([m, g, f"{int(fail_scene.sum())} / {int(succ.sum())}"] + cells)
        md += ["## Table 6 analog: failure-scene recognition vs λ", "",
               "Each cell: FSRR (%) = share of failure scenes (no correct candidate, and the refined answer "
               "wrong too) flagged failed (confidence < λ) / "
               "share of successful registrations wrongly flagged failed (%).", "",
               _table(["method", "group", "#failure scenes / #successes"] + [f"λ={lam}" for lam in opts.lambdas],
                      rows), ""]
    else:
        md += ["## Table 6 analog: failure-scene recognition vs λ", "",
               "No evaluator with a confidence ran (Deep-PE unavailable), so there is no FSRR table.", ""]

    # --- failure detection: confidence and gates ------------------------------------------------------------
    fd_md, fd_rows = _failure_detection_section(groups, evaluators, conf_methods, opts.lambdas, lam_default)
    md += fd_md

    # --- calibration --------------------------------------------------------------------------------------------
    cal_md, ece_rows, rel_rows = _calibration_section(groups, conf_methods)
    if cal_md:
        for s in sets:
            png = f"reliability_{_safe(s)}.png"
            if _plot_reliability(out / png, s, [d for d in rel_rows if d["group"] == s]):
                cal_md += [f"![reliability {s}]({png})", ""]
    md += cal_md

    # --- free-space violation gate ------------------------------------------------------------------------
    vis_md = _violation_section(records, methods, list(groups), groups)
    if vis_md:
        method = "deep_pe" if "deep_pe" in methods else methods[0]
        if _plot_violation(out / "violation_of_chosen_pose.png", records, method):
            vis_md += [f"![violation of the chosen pose ({method})](violation_of_chosen_pose.png)", ""]
    md += vis_md

    # --- RR vs δ -----------------------------------------------------------------------------------------------
    rows = []
    delta_rows = []
    for m in methods:
        for g, grecs in groups.items():
            recs = [r["methods"][m] for r in grecs if "success_by_delta" in r["methods"].get(m, {})]
            if not recs:
                continue
            vals = [100 * np.mean([x["success_by_delta"][str(d)] for x in recs]) for d in opts.deltas]
            rows.append([m, g] + [_fmt(v) for v in vals])
            delta_rows += [{"method": m, "set": grecs[0]["set"], "group": g, "delta": d, "rr": v}
                           for d, v in zip(opts.deltas, vals)]
    md += ["## Table B analog: RR (%) vs δ (CC pre-selection share)", "",
           _table(["method", "group"] + [f"δ={d}" for d in opts.deltas], rows), ""]

    # --- RR by inlier-ratio bucket --------------------------------------------------------------------------------
    rows = []
    labels = [f"{100 * a:g}–{100 * b:g} %" if b <= 1 else f"≥ {100 * a:g} %" for a, b in
              zip(IR_BUCKETS[:-1], IR_BUCKETS[1:])]
    ir = np.array([r["inlier_ratio"] for r in records])
    bucket = np.digitize(ir, IR_BUCKETS[1:-1])
    counts = [int((bucket == b).sum()) for b in range(len(labels))]
    curves = {}
    for m in methods + ["oracle"]:
        vals = []
        for b in range(len(labels)):
            recs = [r for r, k in zip(records, bucket) if k == b]
            if m == "oracle":
                v = [r["oracle"] for r in recs]
            else:
                v = [r["methods"][m]["success"] for r in recs if m in r["methods"]]
            vals.append(100 * np.mean(v) if v else float("nan"))
        curves[m] = vals
        rows.append([m] + [_fmt(v) for v in vals])
    md += ["## Fig. 1b analog: RR (%) by correspondence inlier ratio (all sets pooled)", "",
           _table(["method"] + [f"{lab} (n={c})" for lab, c in zip(labels, counts)], rows), "",
           "![RR by inlier ratio](rr_by_inlier_ratio.png)", ""]
    if conf_methods:
        md += ["![FSRR vs lambda](fsrr_vs_lambda.png)", ""]
    _plot_ir(out / "rr_by_inlier_ratio.png", labels, counts, curves)
    if fs_rows:
        _plot_fsrr(out / "fsrr_vs_lambda.png", [r for r in fs_rows if r["group"] == r["set"]])

    # --- CSVs -------------------------------------------------------------------------------------------------------
    with (out / "results.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["set", "pair", "kind", "overlap", "inlier_ratio", "num_correspondences", "num_candidates",
                    "oracle", "method", "success", "rre_deg", "rte_m", "confidence", "failed", "total_ms",
                    "features_ms", "matching_ms", "sc2pcr_ms", "evaluation_ms", "overlap_bin", "gate", "reason"])
        for r in records:
            for m, v in r["methods"].items():
                w.writerow([r["set"], r["pair"], r["kind"], f"{r['overlap']:.4f}", f"{r['inlier_ratio']:.5f}",
                            r["num_correspondences"], r["num_candidates"], int(r["oracle"]), m, int(v["success"]),
                            f"{v['rre_deg']:.4f}", f"{v['rte_m']:.4f}",
                            "" if v["confidence"] is None else f"{v['confidence']:.4f}", int(v["failed"]),
                            f"{v['total_ms']:.1f}", f"{r['timings_ms']['features']:.1f}",
                            f"{r['timings_ms']['matching']:.1f}", f"{r['timings_ms']['sc2pcr']:.1f}",
                            "" if v.get("evaluation_ms") is None else f"{v['evaluation_ms']:.1f}",
                            overlap_bin(r.get("overlap")), "" if _is_peer(v) else int(_gate(v, lam_default)),
                            v.get("reason") or v.get("error") or ""])
    _write_dicts(out / "rr_by_group.csv", rr_rows)
    for name, rows_ in (("fsrr.csv", fs_rows), ("rr_vs_delta.csv", delta_rows),
                        ("failure_detection.csv", fd_rows), ("ece.csv", ece_rows), ("reliability.csv", rel_rows)):
        if rows_:
            _write_dicts(out / name, rows_)
    text = "\n".join(md)
    (out / "report.md").write_text(text + "\n")
    return text


def _revisit_section(groups, methods, conf_methods, lam_default) -> List[str]:
    """One table for the groups of LiDAR revisit sets (the set, its distance and direction bins): RR, oracle,
    flags at the default λ, median time.
    """
    names = [g for g, recs in groups.items() if all(revisit_bins(r) for r in recs)
             and not any(g.endswith(f" {label}") for label in OVERLAP_BINS)]
    if not names:
        return []
    rows = []
    for g in names:
        recs = groups[g]
        oracle = (f"{_fmt(100 * np.mean([r['oracle'] for r in recs]), 0)} / "
                  f"{_fmt(100 * np.mean([r['oracle_in_shortlist'] for r in recs]), 0)}")
        for m in methods:
            mine = [r for r in recs if m in r["methods"]]
            if not mine:
                continue
            rr = _rr(mine, m)[0]
            if _is_peer(mine[0]["methods"][m]):
                wrong = correct = "–"
            else:
                d = failure_detection(mine, m, lam_default if m in conf_methods else None, lam_default)
                wrong, correct = (_share_cell(d, k, 0, True) for k in ("wrong", "correct"))
            t = np.median([r["methods"][m]["total_ms"] for r in mine])
            rows.append([g, str(len(mine)), m, _fmt(rr, 0), oracle, wrong, correct, _fmt(t, 0)])
    return ["## LiDAR revisits: by distance and relative heading", "",
            "Per group and method: RR (%), oracle (%: a correct SC2-PCR candidate exists / one is in the δ "
            f"shortlist), wrong and correct answers flagged at λ = {lam_default:g} (confidence < λ or a gate; "
            "evaluators without a confidence: their failed flag; peers: none), median time per pair (ms). "
            "Direction: the relative yaw of the two sensors, same (within 45° of 0), opposite (within 45° of "
            "180°), crossing otherwise.", "",
            _table(["group", "pairs", "method", "RR (%)", "oracle / in shortlist (%)", "wrong answers flagged",
                    "correct answers flagged", "median time (ms)"], rows), ""]


def _failure_detection_section(groups, evaluators, conf_methods, lambdas, lam_default):
    """Markdown and CSV rows: failure scenes / wrong answers / correct answers flagged, per evaluator and λ."""
    md: List[str] = []
    csv_rows: List[dict] = []
    if not evaluators:
        return md, csv_rows
    sweep, plain, head = [], [], []
    for g, recs in groups.items():
        for m in evaluators:
            if not any(m in r["methods"] for r in recs):
                continue
            if m in conf_methods:
                mine = [r for r in recs if m in r["methods"]]
                at = {lam: _detection_at(mine, m, lam, lam_default) for lam in dict.fromkeys([*lambdas, lam_default])}
                for lam in lambdas:
                    d, fa = at[lam]
                    csv_rows.append({"group": g, "method": m, "lambda": lam, "rule": "confidence < lambda or gate",
                                     **d, **_fa_fields(fa)})
                ds = [at[lam][0] for lam in lambdas]
                d0 = ds[0]
                sweep.append([m, g, f"{d0['failure_scenes']} / {d0['wrong']} / {d0['correct']}"] +
                             [" / ".join(_share_cell(d, k) for k in ("failure_scenes", "wrong", "correct"))
                              for d in ds])
                dh, fa = at[lam_default]
                head.append([g, m, f"confidence < {lam_default:g} or gate"] +
                            [_share_cell(dh, k, 1, True) for k in ("failure_scenes", "wrong", "correct")]
                            + [_fa_cell(fa), str(dh["rescued"])])
            else:
                d = failure_detection(recs, m, None, lam_default)
                csv_rows.append({"group": g, "method": m, "lambda": "", "rule": "failed flag (no confidence)", **d,
                                 **_fa_fields(None)})
                cells = [_share_cell(d, k, 1, True) for k in ("failure_scenes", "wrong", "correct")]
                plain.append([m, g, f"{d['failure_scenes']} / {d['wrong']} / {d['correct']}"] + cells)
                head.append([g, m, "failed flag (no confidence, any λ)"] + cells + ["–", str(d["rescued"])])
    md += ["## Failure detection: confidence and gates", "",
           "Three shares per evaluator and group: failure scenes flagged (no correct candidate among all "
           "candidates, and the refined answer wrong too: a pair that the final ICP registers although no "
           "candidate was correct counts as a correct answer; the last column says how many) / wrong answers "
           "flagged (the chosen, refined pose is not a success) / correct answers flagged (false alarms). "
           "Flagged at λ: confidence < λ, or one of the pipeline's other gates fired "
           "(free-space violation above max_violation, too few correspondences). Evaluators without a confidence "
           "are flagged only by their failed flag (too few inliers, free-space violation), the same at every λ.",
           "",
           f"### At the run's default λ = {lam_default:g}", "",
           _table(["group", "method", "flagged by", "failure scenes flagged", "wrong answers flagged",
                   "correct answers flagged (false alarms)",
                   "false alarms if calibrated (expected; median / 90 %; p)",
                   "correct answers without a correct candidate"], head), "",
           "False alarms if calibrated: the share of correct answers the same flags would catch if every "
           "confidence were the true success probability (expected = Σ confidence of the flagged answers / "
           "Σ confidence; median and 90th percentile over 4000 seeded Bernoulli draws of the outcomes; p = the "
           "share of draws at least as high as the observed share). A calibrated confidence of 0.3 is right "
           "three times in ten, so this is the false-alarm rate that calibration alone cannot remove; only a "
           "confidence that separates better lowers it.", ""]
    if sweep:
        md += ["### Evaluators with a confidence, vs λ", "",
               "Each cell: failure scenes / wrong answers / correct answers flagged (%).", "",
               _table(["method", "group", "#failure scenes / #wrong / #correct"] + [f"λ={lam}" for lam in lambdas],
                      sweep), ""]
    if plain:
        md += ["### Evaluators without a confidence (failed flag, independent of λ)", "",
               _table(["method", "group", "#failure scenes / #wrong / #correct", "failure scenes flagged",
                       "wrong answers flagged", "correct answers flagged (false alarms)"], plain), ""]
    return md, csv_rows


def _calibration_section(groups, conf_methods):
    """Reliability (10 equal-width confidence bins) and ECE of the chosen pose's confidence, per group."""
    if not conf_methods:
        return [], [], []
    rows, ece_rows, rel_rows = [], [], []
    for g, recs in groups.items():
        for m in conf_methods:
            ms = [r["methods"][m] for r in recs if r["methods"].get(m, {}).get("confidence") is not None]
            if not ms:
                continue
            conf = np.array([x["confidence"] for x in ms], float)
            ok = np.array([bool(x["success"]) for x in ms])
            cal = expected_calibration_error(conf, ok, ECE_BINS)
            null = ece_if_calibrated(conf, cal.ece, ECE_BINS)
            ece_rows.append({"group": g, "method": m, "pairs": len(ms), "mean_confidence": float(conf.mean()),
                             "success_rate": float(ok.mean()), "ece": cal.ece,
                             "ece_if_calibrated_median": null.median, "ece_if_calibrated_p90": null.p90,
                             "p_value": null.p_value})
            rows.append([m, g, str(len(ms)), _fmt(float(conf.mean()), 3), _fmt(100 * float(ok.mean())),
                         _fmt(cal.ece, 3), f"{_fmt(null.median, 3)} / {_fmt(null.p90, 3)}", _fmt(null.p_value, 2),
                         " ".join(str(int(c)) for c in cal.count)])
            for b in range(ECE_BINS):
                rel_rows.append({"group": g, "method": m, "bin": b, "lo": float(cal.edges[b]),
                                 "hi": float(cal.edges[b + 1]), "pairs": int(cal.count[b]),
                                 "mean_confidence": float(cal.confidence[b]), "success_rate": float(cal.accuracy[b])})
    if not rows:
        return [], [], []
    md = ["## Calibration: reliability and ECE", "",
          f"The chosen pose's confidence in {ECE_BINS} equal-width bins on [0, 1] against the observed success rate "
          "of that pose; ECE = Σ_b (n_b / n) · |success rate_b − mean confidence_b|. On few pairs ECE is "
          "large even for a perfect confidence, so beside it: the ECE of the same confidences when each is the "
          "true success probability (4000 seeded Bernoulli draws of the outcomes: median / 90th percentile), "
          "and p = the share of those draws with an ECE at least the observed one (small p: miscalibrated "
          "beyond sampling noise).", "",
          _table(["method", "group", "pairs", "mean confidence", "RR (%)", "ECE",
                  "ECE if calibrated (median / 90 %)", "p", f"pairs per bin ({ECE_BINS} bins, 0 → 1)"], rows), ""]
    return md, ece_rows, rel_rows


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_") or "set"


VIOLATION_GATES = (0.005, 0.01, 0.02, 0.05, 0.10)


def _violation_section(records, methods, sets, by_set) -> List[str]:
    """How well the chosen pose's free-space violation flags failures (pairs with a sensor model only).

    ``sets`` / ``by_set``: the groups to report (names and their records).

    A cell "a / b": share of failure scenes (see :func:`failure_scenes`) whose chosen pose violates more than
    the gate (a), share of successful registrations that do (b, false alarms). For evaluators with a
    confidence, "+λ" rows combine both flags: failed = confidence < λ or violation > gate.
    """
    rows = []
    for m in methods:
        for s in sets:
            recs = [r for r in by_set[s] if r["methods"].get(m, {}).get("violation") is not None]
            if not recs:
                continue
            v = np.array([r["methods"][m]["violation"] for r in recs], float)
            succ = np.array([r["methods"][m]["success"] for r in recs], bool)
            fail_scene = failure_scenes(recs, succ)
            conf = [r["methods"][m].get("confidence") for r in recs]
            med_ok = _fmt(100 * np.median(v[succ]), 2) if succ.any() else "–"
            med_fail = _fmt(100 * np.median(v[fail_scene]), 2) if fail_scene.any() else "–"

            def cell(flag):
                a = 100 * flag[fail_scene].mean() if fail_scene.any() else float("nan")
                b = 100 * flag[succ].mean() if succ.any() else float("nan")
                return f"{_fmt(a, 0)} / {_fmt(b, 0)}"

            rows.append([m, s, f"{int(fail_scene.sum())} / {int(succ.sum())}", med_ok, med_fail]
                        + [cell(v > g) for g in VIOLATION_GATES])
            if all(c is not None for c in conf):
                low = np.array(conf, float) < 0.5
                rows.append([f"{m} +λ=0.5", s, "", "", "", ] + [cell(low | (v > g)) for g in VIOLATION_GATES])
    if not rows:
        return []
    return ["## Free-space violation of the chosen pose (max_violation gate)", "",
            "Pairs whose sensor model is known. Each gate cell: share of failure scenes (no correct candidate) "
            "whose chosen pose violates more than the gate / share of successful registrations that do (false "
            "alarms), in %. '+λ=0.5' rows: failed = confidence < 0.5 or violation > gate.", "",
            _table(["method", "group", "#failure scenes / #successes", "median violation, successes (%)",
                    "median violation, failure scenes (%)"] + [f"gate {100 * g:g} %" for g in VIOLATION_GATES],
                   rows), ""]


def _write_dicts(path: Path, rows: List[dict]) -> None:
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def _plot_ir(path: Path, labels, counts, curves) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.2), dpi=110)
    x = np.arange(len(labels))
    for m, v in curves.items():
        ax.plot(x, v, marker="o", label=m, linestyle="--" if m == "oracle" else "-")
    ax.set_xticks(x, [f"{lab}\n(n={c})" for lab, c in zip(labels, counts)], fontsize=8)
    ax.set_xlabel("inlier ratio of the FPFH correspondences")
    ax.set_ylabel("registration recall (%)")
    ax.set_ylim(-2, 102)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _plot_violation(path: Path, records: List[dict], method: str) -> bool:
    """Histogram (log x) of the chosen pose's violation: successes vs failure scenes, sets pooled."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = {"successful registrations": [], "failure scenes (no correct candidate)": []}
    for r in records:
        m = r["methods"].get(method, {})
        if m.get("violation") is None:
            continue
        if m["success"]:
            groups["successful registrations"].append(m["violation"])
        elif not r["oracle"]:
            groups["failure scenes (no correct candidate)"].append(m["violation"])
    if not any(groups.values()):
        return False
    floor = 1e-4
    bins = np.logspace(-4, 0, 33)
    fig, ax = plt.subplots(figsize=(7, 3.6), dpi=110)
    for label, v in groups.items():
        if v:
            ax.hist(np.clip(v, floor, 1.0), bins=bins, alpha=0.6, label=f"{label} (n={len(v)})")
    for g in VIOLATION_GATES:
        ax.axvline(g, color="k", linewidth=0.6, linestyle=":")
    ax.set_xscale("log")
    ax.set_xlabel(f"free-space violation of the chosen pose ({method}; 0 drawn at 1e-4; dotted: gates)")
    ax.set_ylabel("pairs")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return True


def _plot_fsrr(path: Path, rows: List[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    keys = sorted({(r["method"], r["set"]) for r in rows})
    for m, s in keys:
        rs = [r for r in rows if r["method"] == m and r["set"] == s]
        lam = [r["lambda"] for r in rs]
        ax.plot(lam, [100 * r["fsrr"] for r in rs], marker="o", label=f"{m} {s}: FSRR")
        ax.plot(lam, [100 * r["false_alarm"] for r in rs], marker="x", linestyle=":", label=f"{m} {s}: false alarms")
    ax.set_xlabel("λ (confidence threshold)")
    ax.set_ylabel("%")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _plot_reliability(path: Path, set_name: str, rows: List[dict]) -> bool:
    """Reliability diagram of one set: success rate vs mean confidence per bin, one line per evaluator."""
    if not rows or not any(r["pairs"] for r in rows):
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, axh) = plt.subplots(2, 1, figsize=(6, 6.2), dpi=110, sharex=True,
                                  gridspec_kw={"height_ratios": [3, 1]})
    ax.plot([0, 1], [0, 1], color="k", linewidth=0.8, linestyle=":", label="perfect calibration")
    methods = list(dict.fromkeys(r["method"] for r in rows))
    width = 0.1 / max(len(methods), 1)
    for i, m in enumerate(methods):
        rs = [r for r in rows if r["method"] == m]
        n = np.array([r["pairs"] for r in rs])
        keep = n > 0
        x = np.array([r["mean_confidence"] for r in rs])[keep]
        y = np.array([r["success_rate"] for r in rs])[keep]
        line, = ax.plot(x, y, marker="o", markersize=0, label=m)
        ax.scatter(x, y, s=20 + 180 * n[keep] / n.max(), color=line.get_color(), alpha=0.7)
        lo = np.array([r["lo"] for r in rs])
        axh.bar(lo + (i + 0.5) * width, n, width=width, color=line.get_color(), alpha=0.8)
    ax.set_xlim(0, 1)
    ax.set_ylim(-0.02, 1.02)
    ax.set_ylabel("success rate of the chosen pose")
    ax.set_title(f"reliability: {set_name} (marker size: pairs per bin)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    axh.set_xlabel("confidence of the chosen pose")
    axh.set_ylabel("pairs")
    axh.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return True
