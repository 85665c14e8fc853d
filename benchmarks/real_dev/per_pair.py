"""Per pair of one overlap bin of a bench report: who chose a correct pose, and what any choice could reach.

Reads a ``records.jsonl`` written by ``deep-pe bench`` (default: this folder's) and prints, for the pairs of
``--kind`` whose overlap lies in [``--lo``, ``--hi``), the inlier ratio of the correspondences, whether a
correct candidate exists (and survives the δ shortlist), and which methods succeeded; then how many pairs
each method registers, how many *some* method registers (the best any choice among these methods could
do, pair by pair), and how many hold a correct candidate that no method picks.
It reads a report and fits nothing.

    .venv/bin/python benchmarks/real_dev/per_pair.py [records.jsonl] [--kind object] [--lo 0.1 --hi 0.3]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("records", nargs="?", type=Path, default=HERE / "records.jsonl")
    ap.add_argument("--kind", default="object")
    ap.add_argument("--lo", type=float, default=0.1)
    ap.add_argument("--hi", type=float, default=0.3)
    ap.add_argument("--methods", default="cc,mae,mse,fs_tcd,deep_pe,deep_pe_raw",
                    help="comma-separated rows of the report (default %(default)s)")
    args = ap.parse_args(argv)
    try:
        rows = [json.loads(line) for line in args.records.read_text().splitlines() if line.strip()]
    except (OSError, ValueError) as exc:
        raise SystemExit(f"per_pair: cannot read {args.records}: {exc}")
    pairs = sorted((r for r in rows if r["kind"] == args.kind and args.lo <= r["overlap"] < args.hi),
                   key=lambda r: r["overlap"])
    if not pairs:
        raise SystemExit(f"per_pair: no {args.kind} pairs with overlap in [{args.lo}, {args.hi}) in {args.records}")
    methods = [m for m in args.methods.split(",") if any(m in r["methods"] for r in pairs)]
    print("| pair | overlap | inlier ratio | oracle | in shortlist | " + " | ".join(methods) + " |")
    print("|---|---|---|---|---|" + "---|" * len(methods))
    ok = {m: 0 for m in methods}
    some = missed = 0
    for r in pairs:
        got = {m: bool(r["methods"].get(m, {}).get("success", False)) for m in methods}
        for m in methods:
            ok[m] += got[m]
        some += any(got.values())
        missed += bool(r["oracle"]) and not any(got.values())
        print(f"| {r['pair']} | {r['overlap']:.2f} | {r['inlier_ratio']:.3f} | {int(r['oracle'])} | "
              f"{int(r['oracle_in_shortlist'])} | " + " | ".join("✓" if got[m] else "" for m in methods) + " |")
    n = len(pairs)
    oracle = sum(bool(r["oracle"]) for r in pairs)
    print()
    print(f"{n} {args.kind} pairs at {100 * args.lo:.0f}–{100 * args.hi:.0f} % overlap: "
          + ", ".join(f"{m} {ok[m]}" for m in methods)
          + f"; some method {some} ({100 * some / n:.1f} %); a correct candidate exists in {oracle}, "
            f"{missed} of them picked by no method")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
