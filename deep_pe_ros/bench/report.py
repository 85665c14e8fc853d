"""Turn benchmark records into the paper's tables (Markdown + CSV) and plots (PNG)."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Dict, List

import numpy as np

from ..metrics import false_alarm_rate, fsrr

IR_BUCKETS = (0.0, 0.01, 0.02, 0.05, 0.10, 0.20, 1.01)
STAGES = ("features", "matching", "sc2pcr")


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


def write_report(records: List[dict], opts, out: Path, machine: str, wall_s: float) -> str:
    sets = _sets(records)
    methods = _methods(records)
    by_set = {s: [r for r in records if r["set"] == s] for s in sets}
    unavailable: Dict[str, str] = {}
    for r in records:
        unavailable.update({k: v for k, v in r.get("unavailable", {}).items() if k not in methods})
    md = ["# deep-pe bench report", "",
          "Pairs: " + ", ".join(f"{s} {len(by_set[s])}" for s in sets) + f". δ = {opts.delta}. "
          f"Machine: {machine}. Wall time of this run: {wall_s:.0f} s.", ""]

    # --- realism / data ----------------------------------------------------------------------------------
    rows = []
    for s in sets:
        ir = np.array([r["inlier_ratio"] for r in by_set[s]])
        ov = np.array([r["overlap"] for r in by_set[s]])
        nc = np.array([r["num_correspondences"] for r in by_set[s]])
        rows.append([s, str(len(ir)), _fmt(100 * np.nanmean(ov)), _fmt(100 * np.mean(ir), 2),
                     _fmt(100 * np.median(ir), 2), _fmt(100 * np.mean(ir > 0.05)), _fmt(np.mean(nc), 0)])
    md += ["## Data: correspondence quality", "",
           _table(["set", "pairs", "mean overlap (%)", "mean inlier ratio (%)", "median IR (%)",
                   "FMR (IR > 5 %) (%)", "mean #corr"], rows), ""]

    # --- Table 1 --------------------------------------------------------------------------------------------
    header = ["method"] + [f"{s} RR (%)" for s in sets] + [f"{s} RRE (°) / RTE (cm)" for s in sets]
    rows = []
    for m in methods:
        cells = [m]
        stats = [_rr(by_set[s], m) for s in sets]
        cells += [_fmt(st[0]) for st in stats]
        cells += [f"{_fmt(st[1], 2)} / {_fmt(st[2], 2)}" for st in stats]
        rows.append(cells)
    for name, why in unavailable.items():
        rows.append([name] + [why] * len(sets) + ["–"] * len(sets))
    rows.append(["oracle (a correct candidate exists)"] +
                [_fmt(100 * np.mean([r["oracle"] for r in by_set[s]])) for s in sets] + ["–"] * len(sets))
    rows.append([f"oracle within the δ = {opts.delta} shortlist"] +
                [_fmt(100 * np.mean([r["oracle_in_shortlist"] for r in by_set[s]])) for s in sets] +
                ["–"] * len(sets))
    md += ["## Table 1 analog: registration recall", "",
           "RR = share of pairs with RRE < 15° and RTE < 30 cm (indoor) or < 5° and < 60 cm (outdoor); RRE/RTE are "
           "means over the successful pairs. Evaluators choose among the same SC2-PCR candidates; peers run on the "
           "same pairs (RANSAC and FGR on the same FPFH features).", "", _table(header, rows), ""]

    # --- Table 2: time -------------------------------------------------------------------------------------
    rows = []
    for s in sets:
        recs = by_set[s]
        for st in STAGES + tuple(k for k in ("range_images",) if all(k in r["timings_ms"] for r in recs)):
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

    # --- FSRR vs λ -------------------------------------------------------------------------------------------
    conf_methods = [m for m in methods if any(r["methods"].get(m, {}).get("confidence") is not None
                                               for r in records)]
    fs_rows = []
    if conf_methods:
        rows = []
        for m in conf_methods:
            for s in sets:
                recs = [r for r in by_set[s] if m in r["methods"]]
                conf = np.array([r["methods"][m]["confidence"] for r in recs], float)
                fail_scene = np.array([not r["oracle"] for r in recs])
                succ = np.array([r["methods"][m]["success"] for r in recs])
                for lam in opts.lambdas:
                    f, fa = fsrr(conf, fail_scene, lam), false_alarm_rate(conf, succ, lam)
                    fs_rows.append({"method": m, "set": s, "lambda": lam, "fsrr": f, "false_alarm": fa,
                                    "failure_scenes": int(fail_scene.sum()), "successes": int(succ.sum())})
                rows.append([m, s, f"{int(fail_scene.sum())} / {int(succ.sum())}"] +
                            [f"{_fmt(100 * fsrr(conf, fail_scene, lam), 0)} / "
                             f"{_fmt(100 * false_alarm_rate(conf, succ, lam), 0)}" for lam in opts.lambdas])
        md += ["## Table 6 analog: failure-scene recognition vs λ", "",
               "Each cell: FSRR (%) = share of failure scenes (no correct candidate) flagged failed (confidence < λ) / "
               "share of successful registrations wrongly flagged failed (%).", "",
               _table(["method", "set", "#failure scenes / #successes"] + [f"λ={lam}" for lam in opts.lambdas],
                      rows), ""]
    else:
        md += ["## Table 6 analog: failure-scene recognition vs λ", "",
               "No evaluator with a confidence ran (Deep-PE unavailable), so there is no FSRR table.", ""]

    # --- free-space violation gate ------------------------------------------------------------------------
    vis_md = _violation_section(records, methods, sets, by_set)
    if vis_md:
        method = "deep_pe" if "deep_pe" in methods else methods[0]
        if _plot_violation(out / "violation_of_chosen_pose.png", records, method):
            vis_md += [f"![violation of the chosen pose ({method})](violation_of_chosen_pose.png)", ""]
    md += vis_md

    # --- RR vs δ -----------------------------------------------------------------------------------------------
    rows = []
    delta_rows = []
    for m in methods:
        for s in sets:
            recs = [r["methods"][m] for r in by_set[s] if "success_by_delta" in r["methods"].get(m, {})]
            if not recs:
                continue
            vals = [100 * np.mean([x["success_by_delta"][str(d)] for x in recs]) for d in opts.deltas]
            rows.append([m, s] + [_fmt(v) for v in vals])
            delta_rows += [{"method": m, "set": s, "delta": d, "rr": v} for d, v in zip(opts.deltas, vals)]
    md += ["## Table B analog: RR (%) vs δ (CC pre-selection share)", "",
           _table(["method", "set"] + [f"δ={d}" for d in opts.deltas], rows), ""]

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
        _plot_fsrr(out / "fsrr_vs_lambda.png", fs_rows)

    # --- CSVs -------------------------------------------------------------------------------------------------------
    with (out / "results.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["set", "pair", "kind", "overlap", "inlier_ratio", "num_correspondences", "num_candidates",
                    "oracle", "method", "success", "rre_deg", "rte_m", "confidence", "failed", "total_ms",
                    "features_ms", "matching_ms", "sc2pcr_ms", "evaluation_ms"])
        for r in records:
            for m, v in r["methods"].items():
                w.writerow([r["set"], r["pair"], r["kind"], f"{r['overlap']:.4f}", f"{r['inlier_ratio']:.5f}",
                            r["num_correspondences"], r["num_candidates"], int(r["oracle"]), m, int(v["success"]),
                            f"{v['rre_deg']:.4f}", f"{v['rte_m']:.4f}",
                            "" if v["confidence"] is None else f"{v['confidence']:.4f}", int(v["failed"]),
                            f"{v['total_ms']:.1f}", f"{r['timings_ms']['features']:.1f}",
                            f"{r['timings_ms']['matching']:.1f}", f"{r['timings_ms']['sc2pcr']:.1f}",
                            "" if v.get("evaluation_ms") is None else f"{v['evaluation_ms']:.1f}"])
    if fs_rows:
        _write_dicts(out / "fsrr.csv", fs_rows)
    if delta_rows:
        _write_dicts(out / "rr_vs_delta.csv", delta_rows)
    text = "\n".join(md)
    (out / "report.md").write_text(text + "\n")
    return text


VIOLATION_GATES = (0.005, 0.01, 0.02, 0.05, 0.10)


def _violation_section(records, methods, sets, by_set) -> List[str]:
    """How well the chosen pose's free-space violation flags failures (pairs with a sensor model only).

    A cell "a / b": share of failure scenes (no correct candidate) whose chosen pose violates more than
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
            fail_scene = np.array([not r["oracle"] for r in recs])
            succ = np.array([r["methods"][m]["success"] for r in recs])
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
            _table(["method", "set", "#failure scenes / #successes", "median violation, successes (%)",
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
