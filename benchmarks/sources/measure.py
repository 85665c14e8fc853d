"""Candidates from more than one source: per source and for their union, on the same pairs.

    .venv/bin/python benchmarks/sources/measure.py --data datasets/test/outdoor ../shared/data/real/dev \
        datasets/test/outdoor_revisit datasets/loop_streets/loop_true datasets/loop_streets/loop_aliased \
        --kinds outdoor --out benchmarks/sources

(``datasets/loop_streets``: the loop-closure report's street candidates as pairs, by ``loop_pairs.py``;
``loop_*`` sets get no per-pair table.)

Per pair, features, correspondences and every source's candidates are computed once
(``candidate_sources`` = all of ``deep_pe_ros.sources.SOURCES``); each variant (SC2-PCR alone, SC2-PCR
with one other source, the union) is then the subset of those candidates whose label it names, in the
pipeline's order, and Deep-PE with the preset's shipped trust head chooses among it (``pipeline.select``,
λ of the preset). Written: ``OUT/records.jsonl`` (one line per pair) and ``OUT/README.md`` (the tables).

- oracle: a correct candidate exists among the variant's candidates (``metrics.is_success``, the preset's
  bounds: outdoor 5° / 0.6 m);
- RR: Deep-PE's refined answer is correct; wrong flagged = wrong answers with confidence < λ (or a gate);
  correct flagged = correct answers failed all the same;
- cost: ms per pair of each source (``Result.timings_ms``: ``sc2pcr``, ``source.NAME``) and the variant's
  total (features + matching + its sources + evaluation + refinement + visibility), also as the median
  per-pair difference to SC2-PCR alone; KISS-Matcher alone = its source time + the same final ICP (as
  ``deep-pe bench`` charges its peer);
- repeat: ``ransac`` and ``kiss_matcher`` run a second time on the same input: is their pose bit for bit
  the same, and if not, how far apart are the two.

Each variant's evaluation starts from nothing memoised (Deep-PE features, range images), and the first
pair runs once unrecorded first, so no variant is charged first-call costs.

A set directory that does not exist is reported as missing, not an error. ``--render`` rewrites the README
from ``OUT/records.jsonl`` without running anything.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Dict, List

import numpy as np

REPO = Path(__file__).resolve().parents[2]
VARIANTS = (("sc2pcr",), ("sc2pcr", "kiss_matcher"), ("sc2pcr", "ransac"), ("sc2pcr", "sc2pcr_r3"),
            ("sc2pcr", "kiss_matcher", "ransac"), ("sc2pcr", "kiss_matcher", "ransac", "sc2pcr_r3"))
SHARED_STAGES = ("features", "matching")
AFTER_STAGES = ("evaluation", "refine", "visibility")


def _key(name: str) -> str:
    from deep_pe_ros import sources

    return sources.SOURCES[name].timing_key


def _variant_prep(prep, names):
    """The Prepared of a registration whose candidate_sources were ``names``: the same candidates, subset."""
    from deep_pe_ros import sources
    from deep_pe_ros.pipeline import Prepared

    labels = prep.candidates.source
    idx = np.nonzero(np.isin(labels, names))[0]
    kept = int(sum(int((labels == n).sum()) for n in names if sources.SOURCES[n].kept))
    timings = {k: v for k, v in prep.timings_ms.items()
               if not (k == "sc2pcr" or k.startswith("source.")) or k in {_key(n) for n in names}}
    return Prepared(ctx=prep.ctx, candidates=prep.candidates.subset(idx), cc=prep.cc[idx], timings_ms=timings,
                    num_hypotheses=kept)


def _repeat(prep, pair_in, name: str) -> dict:
    """Run source ``name`` again on the same input: bit-for-bit the same pose? else how far apart."""
    from deep_pe_ros import sources
    from deep_pe_ros.metrics import pose_errors

    first = prep.candidates.T[prep.candidates.source == name]
    again = sources.run(sources.SOURCES[name], pair_in)[0].T
    if first.shape != again.shape:
        return {"same": False, "rre_deg": None, "rte_m": None}
    rre, rte = pose_errors(again[0], first[0]) if len(first) else (0.0, 0.0)
    return {"same": bool(np.array_equal(first, again)), "rre_deg": float(rre), "rte_m": float(rte)}


def _forget(ctx) -> None:
    """Drop what the evaluator memoised for this pair (Deep-PE features, range images): each variant then
    pays the whole evaluation, as a registration with only those sources would.
    """
    ctx.cache.clear()
    ctx.source.memo.clear()
    ctx.target.memo.clear()


def pair_record(p: dict, set_name: str, evaluators: Dict[str, object], repeat: bool) -> dict:
    """One pair (``tools.data.load_pair``'s dict): every source once, then Deep-PE on each variant."""
    from deep_pe_ros import icp, sources
    from deep_pe_ros.config import preset
    from deep_pe_ros.evaluators import get_evaluator
    from deep_pe_ros.metrics import is_success
    from deep_pe_ros.pipeline import prepare, select
    from deep_pe_ros.structures import Cloud

    kind = p["kind"] or "indoor"
    overrides = {"candidate_sources": ",".join(sources.SOURCES)}
    if np.isfinite(p["voxel"]):
        overrides["voxel_size"] = float(p["voxel"])
    cfg = preset(kind, **overrides)
    if kind not in evaluators:
        evaluators[kind] = get_evaluator("deep_pe", cfg)
    ev = evaluators[kind]

    def ok(T):
        return is_success(T, p["T"], kind, voxel=cfg.voxel_size)

    sensor = p["sensor"] or None
    prep = prepare(Cloud(p["src"], sensor=sensor), Cloud(p["tgt"], sensor=sensor), cfg)
    labels = prep.candidates.source
    good = ok(prep.candidates.T) if len(labels) else np.zeros(0, bool)
    rec = {"set": set_name, "pair": p["name"], "kind": kind, "overlap": p["overlap"], "lambda": cfg.lambda_,
           "num_candidates": {n: int((labels == n).sum()) for n in sources.SOURCES},
           "oracle": {n: bool(good[labels == n].any()) for n in sources.SOURCES},
           "source_ms": {n: float(prep.timings_ms[_key(n)]) for n in sources.SOURCES},
           "shared_ms": float(sum(prep.timings_ms[k] for k in SHARED_STAGES)),
           "source_errors": prep.source_errors, "variants": {}}
    kiss = prep.candidates.T[labels == "kiss_matcher"]
    t0 = time.perf_counter()
    T_kiss = icp.refine_pair(kiss[0], prep.ctx, cfg) if len(kiss) else np.eye(4)
    rec["kiss_alone"] = {"success": bool(len(kiss) and ok(T_kiss)),
                         "ms": rec["source_ms"]["kiss_matcher"] + (time.perf_counter() - t0) * 1e3}
    for names in VARIANTS:
        sub = _variant_prep(prep, names)
        _forget(prep.ctx)
        res = select(sub, ev, cfg)
        success = bool(ok(res.transform))
        after = float(sum(res.timings_ms.get(k, 0.0) for k in AFTER_STAGES))
        rec["variants"]["+".join(names)] = {
            "oracle": bool(any(rec["oracle"][n] for n in names)), "success": success, "failed": bool(res.failed),
            "confidence": res.confidence, "chosen": str(sub.candidates.source[res.best]) if res.best >= 0 else "",
            "ms": rec["shared_ms"] + sum(rec["source_ms"][n] for n in names) + after}
    if repeat:
        pair_in = sources.PairInput(prep.ctx.source_cloud, prep.ctx.target_cloud, prep.ctx.source, prep.ctx.target,
                                    prep.ctx.corr, cfg)
        rec["repeat"] = {n: _repeat(prep, pair_in, n) for n in ("ransac", "kiss_matcher")}
    return rec


# ------------------------------------------------------------------------------------------------ report
def _pct(k: int, n: int) -> str:
    return f"{100.0 * k / n:.0f} % ({k}/{n})" if n else "–"


def _table(head: List[str], rows: List[List[str]]) -> str:
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    return "\n".join(out + ["| " + " | ".join(r) + " |" for r in rows])


def render(records: List[dict], missing: List[str], machine: str) -> str:
    from deep_pe_ros import sources

    sets = list(dict.fromkeys(r["set"] for r in records))
    lines = ["# Candidate sources: per source and their union", "",
             "Regenerate: `bash benchmarks/run.sh sources`, which writes the loop-closure bags' street candidates "
             "as pairs (`benchmarks/sources/loop_pairs.py ... --out datasets/loop_streets`, when the bags of "
             "`benchmarks/loop_closure/run.sh` exist) and then runs `.venv/bin/python benchmarks/sources/measure.py "
             "--data datasets/test/outdoor ../shared/data/real/dev datasets/test/outdoor_revisit "
             "datasets/loop_streets/loop_true datasets/loop_streets/loop_aliased --kinds outdoor --out "
             "benchmarks/sources` (the script's docstring defines every column). `loop_true` = the true loop "
             "candidates of street_s0, street_s1 and street_far_s2 (revisits 10–25 m away at the opposite heading), "
             "`loop_aliased` = their look-alike candidates, where no candidate is correct and the answer should "
             f"be flagged. Machine: {machine}; times compare within this run only.", ""]
    lines += ["What was made the default, and why: "
              "[docs/design.md](../../docs/design.md#candidates-from-more-than-one-source).", ""]
    if missing:
        lines += [f"Not measured (no such set when this ran): {', '.join(f'`{m}`' for m in missing)}.", ""]
    lines += ["## Oracle and cost per source", "",
              "Oracle = pairs with a correct candidate from that source; candidates = median per pair; "
              "cost = median (mean) ms per pair.", ""]
    rows = []
    for s in sets:
        rs = [r for r in records if r["set"] == s]
        for n in sources.SOURCES:
            ms = [r["source_ms"][n] for r in rs]
            rows.append([s, f"`{n}`", _pct(sum(r["oracle"][n] for r in rs), len(rs)),
                         f"{np.median([r['num_candidates'][n] for r in rs]):.0f}",
                         f"{np.median(ms):.0f} ({np.mean(ms):.0f})"])
        ka = [r["kiss_alone"] for r in rs]
        rows.append([s, "KISS-Matcher alone (+ final ICP)", f"RR {_pct(sum(k['success'] for k in ka), len(ka))}", "1",
                     f"{np.median([k['ms'] for k in ka]):.0f} ({np.mean([k['ms'] for k in ka]):.0f})"])
    lines += [_table(["set", "source", "oracle", "candidates", "cost (ms)"], rows), ""]
    lines += ["## Deep-PE choosing among each variant's candidates", "",
              "Trust head: the preset's shipped one (fitted on SC2-PCR candidates only), λ = "
              f"{records[0]['lambda'] if records else 0.5}. Total = median ms per pair of the whole registration "
              "with that variant's sources. Chosen = the source of the candidate Deep-PE picked, over the "
              "pairs.", ""]
    rows = []
    for s in sets:
        rs = [r for r in records if r["set"] == s]
        for v in rs[0]["variants"]:
            m = [r["variants"][v] for r in rs]
            wrong = [x for x in m if not x["success"]]
            right = [x for x in m if x["success"]]
            chosen = {}
            for x in m:
                chosen[x["chosen"]] = chosen.get(x["chosen"], 0) + 1
            rows.append([s, v.replace("+", " + "), _pct(sum(x["oracle"] for x in m), len(m)),
                         _pct(len(right), len(m)), _pct(sum(x["failed"] for x in wrong), len(wrong)),
                         _pct(sum(x["failed"] for x in right), len(right)),
                         f"{np.median([x['ms'] for x in m]):.0f}",
                         f"{np.median([x['ms'] - r['variants']['sc2pcr']['ms'] for x, r in zip(m, rs)]):+.0f}",
                         ", ".join(f"{k or 'none'} {c}" for k, c in sorted(chosen.items(), key=lambda kv: -kv[1]))])
    lines += [_table(["set", "variant", "oracle", "RR", "wrong flagged", "correct flagged", "total (ms)",
                      "over sc2pcr (ms)", "chosen"], rows), ""]
    lines += ["Over sc2pcr = median per pair of the variant's total minus SC2-PCR alone's, beside 1.5 × KISS-Matcher "
              "alone (median ms per pair): " + ", ".join(
                  f"{s} {1.5 * np.median([r['kiss_alone']['ms'] for r in records if r['set'] == s]):.0f}"
                  for s in sets) + ".", ""]
    rep = [r for r in records if "repeat" in r]
    if rep:
        lines += ["## Determinism", "",
                  "The same source run twice on the same input (same process, same correspondences): pairs whose "
                  "pose came out bit for bit the same, and the largest difference between the two runs' poses.", ""]
        rows = []
        for s in sets:
            for n in ("ransac", "kiss_matcher"):
                x = [r["repeat"][n] for r in rep if r["set"] == s]
                rre = [v["rre_deg"] for v in x if v["rre_deg"] is not None]
                rte = [v["rte_m"] for v in x if v["rte_m"] is not None]
                rows.append([s, f"`{n}`", _pct(sum(v["same"] for v in x), len(x)),
                             f"{max(rre, default=0):.2g}° / {max(rte, default=0):.2g} m",
                             str(sum(v["rre_deg"] is None for v in x))])
        lines += [_table(["set", "source", "bit for bit", "largest difference", "pose count differed"], rows), ""]
    errs = [(r["set"], r["pair"], e) for r in records for e in r.get("source_errors", {}).items()]
    if errs:
        lines += ["Source errors: " + "; ".join(f"{s}/{p} {n}: {e}" for s, p, (n, e) in errs), ""]
    per_pair = [r for r in records if r["set"] != "outdoor" and not r["set"].startswith("loop_")]
    if per_pair:
        lines += ["## Per pair (real and revisit sets)", "",
                  _table(["set", "pair", "overlap", *[f"oracle {n}" for n in sources.SOURCES], "sc2pcr alone",
                          "union"],
                         [[r["set"], r["pair"], f"{r['overlap']:.2f}",
                           *("yes" if r["oracle"][n] else "no" for n in sources.SOURCES),
                           *(("ok" if r["variants"][v]["success"] else "wrong")
                             + (" (flagged)" if r["variants"][v]["failed"] else "")
                             for v in ("sc2pcr", "+".join(VARIANTS[-1])))] for r in per_pair]), ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", nargs="+", default=[])
    ap.add_argument("--kinds", default="", help="only pairs of these kinds (comma-separated), e.g. outdoor")
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "sources"))
    ap.add_argument("--limit", type=int, help="at most N pairs per set (quick runs)")
    ap.add_argument("--no-repeat", action="store_true", help="skip the determinism re-runs")
    ap.add_argument("--render", action="store_true", help="only rewrite README.md from records.jsonl")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rec_path = out / "records.jsonl"
    meta_path = out / "run.json"
    if args.render:
        records = [json.loads(line) for line in rec_path.read_text().splitlines() if line.strip()]
        meta = json.loads(meta_path.read_text())
    else:
        from deep_pe_ros.tools.bench.runner import machine
        from deep_pe_ros.tools.data import load_pair
        from deep_pe_ros.tools.data.store import pair_paths

        kinds = {k for k in args.kinds.split(",") if k}
        records, missing, evaluators = [], [], {}
        warm = False
        with rec_path.open("w") as log:
            for d in map(Path, args.data):
                if not d.is_dir():
                    missing.append(str(d))
                    continue
                pairs = (load_pair(q) for q in pair_paths(d, "*.npz"))
                pairs = [p for p in pairs if not kinds or (p["kind"] or "indoor") in kinds][:args.limit]
                for p in pairs:
                    if not warm:       # first-call costs (imports, thread pools, the network) off the books
                        pair_record(p, d.name, evaluators, repeat=False)
                        warm = True
                    rec = pair_record(p, d.name, evaluators, repeat=not args.no_repeat)
                    records.append(rec)
                    log.write(json.dumps(rec) + "\n")
                    log.flush()
                    v = rec["variants"]
                    print(f"{d.name}/{rec['pair']}: oracle {rec['oracle']} sc2pcr {v['sc2pcr']['success']} "
                          f"union {v['+'.join(VARIANTS[-1])]['success']} ms {rec['source_ms']}", flush=True)
        meta = {"missing": missing, "machine": machine()}
        meta_path.write_text(json.dumps(meta, indent=1) + "\n")
    (out / "README.md").write_text(render(records, meta["missing"], meta["machine"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
