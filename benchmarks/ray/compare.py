"""Compare two ``deep-pe bench`` folders pair by pair (timings left out) and print the per-pair costs
that the cluster estimate of README.md is built from.

    python benchmarks/ray/compare.py SERIAL_OUT RAY_OUT
"""

from __future__ import annotations

import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np


def records(out: Path) -> dict:
    recs = (json.loads(line) for line in (out / "records.jsonl").read_text().splitlines())
    return {(r["set"], r["pair"]): r for r in recs}


def no_time(x):
    if isinstance(x, dict):
        return {k: no_time(v) for k, v in x.items() if not k.endswith("_ms")}
    if isinstance(x, list):
        return [no_time(v) for v in x]
    return x


def main(serial: str, other: str) -> None:
    a, b = records(Path(serial)), records(Path(other))
    same = [k for k in a if k in b and no_time(a[k]) == no_time(b[k])]
    print(f"{len(a)} pairs in {serial}, {len(b)} pairs in {other}; {len(same)} records identical without timings")
    for k in sorted(set(a) ^ set(b)):
        print("  only in one run:", k)
    by_method = Counter()
    for k in a:
        if k in b and k not in same:
            ma, mb = no_time(a[k]).get("methods", {}), no_time(b[k]).get("methods", {})
            outside = [f for f in no_time(a[k]) if f != "methods" and no_time(a[k])[f] != no_time(b[k]).get(f)]
            for m in sorted(set(ma) | set(mb)):
                if ma.get(m) != mb.get(m):
                    by_method[m] += 1
            if outside:
                print("  differs outside the methods:", k, outside)
    rows = sorted({m for r in a.values() for m in r.get("methods", {})})
    print("records differing, per row: " + ", ".join(f"{m} {by_method[m]}" for m in rows))
    for name, recs in ((Path(serial).name, a), (Path(other).name, b)):
        w = np.array([r["pair_wall_ms"] for r in recs.values() if "pair_wall_ms" in r]) / 1e3
        if len(w):
            print(f"{name}: per-pair task time mean {w.mean():.2f} s, median {np.median(w):.2f} s, "
                  f"p90 {np.percentile(w, 90):.2f} s, max {w.max():.2f} s, sum {w.sum():.1f} s over {len(w)} pairs")
        by_set = {}
        for (s, _), r in recs.items():
            if "pair_wall_ms" in r:
                by_set.setdefault(s, []).append(r["pair_wall_ms"] / 1e3)
        print("   by set: " + ", ".join(f"{s} mean {np.mean(v):.2f} s" for s, v in by_set.items()))


if __name__ == "__main__":
    main(*sys.argv[1:3])
