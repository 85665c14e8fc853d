"""How often a correct candidate survives each shortlist rule, and what it costs in Deep-PE time.

Reads the per-candidate cues of ``training/collect.py`` (one folder per set) and, for every rule, reports
per set and overlap bin: the oracle before the shortlist, the share of pairs that keep a correct candidate
after it, the mean shortlist size (Deep-PE scores every shortlisted candidate, so its time scales with it)
and how often the raw network's favourite in the shortlist is correct. Rules:

* ``cc@δ``: the shipped rule, the top ⌈δ·|H|⌉ by correspondence count;
* ``msac@δ``: the same by the truncated quadratic (MSAC) sum;
* ``nms@δ``: CC order, but a candidate within 5° and 3 voxels of a better-counted one waits until every
  distinct pose is in (pose NMS);
* ``flat@δ``: δ grows with the flatness of the counts: every candidate whose CC is at least ``--flat``
  of the ⌈δ·|H|⌉-th one's joins.

    .venv/bin/python benchmarks/shortlist/analyze.py runs/cues_fpfh/val_indoor_lo runs/cues_fpfh/real_dev \
        --out benchmarks/shortlist/fpfh.md
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from deep_pe_ros.config import preset
from deep_pe_ros.pipeline import shortlist
from deep_pe_ros.structures import Candidates

BINS = ((0.0, 0.10, "< 10 %"), (0.10, 0.30, "10–30 %"), (0.30, 1.01, "> 30 %"))
RULES = ("cc", "msac", "nms", "flat")


def keep(z, rule, delta, flat):
    """The shortlist of one pair's cues: the pipeline's own (``shortlist_prescore`` = rule), or ``flat``."""
    cc = z["cc"]
    prescore = "cc" if rule == "flat" else rule
    cfg = preset("indoor", voxel_size=float(z["voxel"]), delta=delta, shortlist_prescore=prescore)
    if rule == "flat":
        order = np.argsort(-cc, kind="stable")
        m = cfg.shortlist_size(len(cc))
        return order[:max(m, int((cc >= flat * cc[order[m - 1]]).sum()))]
    cands = Candidates(R=z["R"], t=z["t"], seeds=np.zeros(len(cc), np.int64))
    return shortlist(cc, cfg, msac=z["msac"], candidates=cands)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("cues", nargs="+", help="cue folders of training/collect.py (one per set)")
    ap.add_argument("--deltas", type=lambda s: [float(x) for x in s.split(",")], default=[0.2, 0.4, 0.6, 1.0])
    ap.add_argument("--flat", type=float, default=0.9)
    ap.add_argument("--out", help="write the Markdown here too")
    args = ap.parse_args(argv)
    lines = ["| set | overlap | pairs | oracle | rule | correct kept | mean shortlist | raw favourite correct |",
             "|---|---|---|---|---|---|---|---|"]
    for folder in args.cues:
        files = sorted(Path(folder).glob("*.npz"))
        pairs = [dict(np.load(f, allow_pickle=False)) for f in files]
        for lo, hi, label in BINS:
            sub = [z for z in pairs if lo <= float(z["overlap"]) < hi and len(z["cc"])]
            if not sub:
                continue
            oracle = np.mean([z["ok"].any() for z in sub])
            for name, rule, delta in [(f"{r}@{d}", r, d) for d in args.deltas for r in RULES]:
                kept, sizes, fav = [], [], []
                for z in sub:
                    sl = keep(z, rule, delta, args.flat)
                    kept.append(bool(z["ok"][sl].any()))
                    sizes.append(len(sl))
                    fav.append(bool(z["ok"][sl[np.argmax(z["conf"][sl])]]))
                lines.append(f"| {Path(folder).name} | {label} | {len(sub)} | {oracle:.1%} | {name} | "
                             f"{np.mean(kept):.1%} ({sum(kept)}) | {np.mean(sizes):.0f} | "
                             f"{np.mean(fav):.1%} ({sum(fav)}) |")
    text = "\n".join(lines)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
