"""The loop candidates of loop-closure bags as pair files, so that ``measure.py`` runs every candidate source
on the keyframe pairs a SLAM back end would ask about.

    .venv/bin/python benchmarks/sources/loop_pairs.py /tmp/loop_bags/street_s0 /tmp/loop_bags/street_s1 \
        /tmp/loop_bags/street_far_s2 --out datasets/loop_streets

(``bash benchmarks/run.sh sources`` does it on the bags ``benchmarks/loop_closure/run.sh`` makes.) Each bag
goes through the loop-closure experiment's own steps (``experiment.loop_candidates``: KISS-ICP odometry,
keyframe submaps, radius / ring and look-alike candidates, ground-truth labels). Every candidate
becomes one pair: the source and target keyframe clouds, the ground-truth relative pose, the candidate's
overlap, the kind's preset voxel and the bag's sensor. The pairs go to one folder per label,
``OUT/loop_true``, ``OUT/loop_other`` and ``OUT/loop_aliased`` (measure.py names a set by its folder), each
with a ``manifest.json`` that gives every pair's bag and candidate index, so it can be traced to its row
of the loop-closure report's ``candidates.csv``. measure.py's oracle and RR are against the ground truth:
on a look-alike pair no candidate is correct, and what counts is whether the answer is flagged.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def export(bags, out: Path) -> list:
    """Write the pairs of ``bags`` under ``out``; returns the manifest entries."""
    from deep_pe_ros.tools.data.store import save_pair
    from deep_pe_ros.tools.loop_closure.experiment import loop_candidates

    entries = []
    for bag in map(Path, bags):
        lc = loop_candidates(bag, progress=False)
        kind, cfg, kfs, cands = lc.kind, lc.config, lc.keyframes, lc.candidates
        sensor = cfg.sensor_override() or {}
        for i, c in enumerate(cands):
            name = f"{bag.name}_{i:03d}.npz"
            folder = out / f"loop_{c.label}"
            folder.mkdir(parents=True, exist_ok=True)
            save_pair(folder / name, {"src": kfs[c.source].cloud, "tgt": kfs[c.target].cloud, "T": c.T_gt,
                                   "overlap": c.overlap, "kind": kind, "voxel": cfg.voxel_size, "sensor": sensor})
            entries.append({"file": name, "bag": bag.name, "candidate": i, "label": c.label,
                            "origin": c.origin, "overlap": round(float(c.overlap), 6)})
        print(f"{bag.name}: {len(cands)} candidates "
              f"({', '.join(f'{sum(c.label == k for c in cands)} {k}' for k in ('true', 'other', 'aliased'))})",
              flush=True)
    for label in sorted({e["label"] for e in entries}):
        mine = [e for e in entries if e["label"] == label]
        (out / f"loop_{label}" / "manifest.json").write_text(json.dumps(
            {"format": "deep_pe_ros.tools.data/1", "source": "loop-closure bags", "label": label,
             "num_pairs": len(mine), "pairs": mine}, indent=1) + "\n")
    return entries


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("bags", nargs="+")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    missing = [b for b in args.bags if not Path(b).exists()]
    if missing:
        raise SystemExit(f"loop_pairs.py: {missing[0]}: no such bag (make them with benchmarks/loop_closure/run.sh)")
    export(args.bags, Path(args.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
