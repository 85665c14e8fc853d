"""Per-stage timings quoted in the README, measured through `deep-pe register --json --warmup` (start-up
and first-call costs excluded: `--warmup` registers the node's small warm-up pair first).

Run from the repo root: `.venv/bin/python benchmarks/speed.py [REAL_PAIR.npz] [INDOOR_TEST_PAIR.npz]`.
Each configuration runs REPEATS times in a fresh process; the median of each stage is printed.
"""

import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPEATS = 3
REPO = Path(__file__).resolve().parents[1]
real = Path(sys.argv[1] if len(sys.argv) > 1 else REPO.parent / "shared/data/real/3dmatch_demo.npz")
test = Path(sys.argv[2] if len(sys.argv) > 2 else REPO / "datasets/test/indoor_lo/pair_00000.npz")
tmp = Path(tempfile.mkdtemp())


def split(npz, name):
    z = np.load(npz)
    np.save(tmp / f"{name}_src.npy", z["src"])
    np.save(tmp / f"{name}_tgt.npy", z["tgt"])
    np.savetxt(tmp / f"{name}_T.txt", z["T"])
    return tmp / f"{name}_src.npy", tmp / f"{name}_tgt.npy", tmp / f"{name}_T.txt"


def run(label, src, tgt, gt, *args):
    rows = []
    for _ in range(REPEATS):
        out = subprocess.run([str(REPO / ".venv/bin/deep-pe"), "register", str(src), str(tgt), "--gt", str(gt),
                              "--json", "--warmup", *args], capture_output=True, text=True, check=True).stdout
        rows.append(json.loads(out))
    keys = rows[0]["timings_ms"].keys()
    med = {k: float(np.median([r["timings_ms"][k] for r in rows])) for k in keys}
    r = rows[0]
    print(f"| {label} | {r['num_correspondences']} | {r['num_candidates']} | "
          + " | ".join(f"{med.get(k, float('nan')):.0f}" for k in ("features", "matching", "sc2pcr", "evaluation",
                                                                      "evaluation.score", "total"))
          + f" | {r['rre_deg']:.2f} / {100 * r['rte_m']:.1f} |")


print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; load average "
      f"{os.getloadavg()[0]:.2f}; median of {REPEATS} runs, ms")
print("| run | corr | cand | features | matching | sc2pcr | evaluation | eval: score | total | RRE° / RTE cm |")
print("|---|---|---|---|---|---|---|---|---|---|")
if real.exists():
    s, t, g = split(real, "real")
    run("real pair, cc, defaults", s, t, g, "--evaluator", "cc")
    run("real pair, deep_pe, defaults", s, t, g)
    for n in (2500, 5000, 8000):
        run(f"real pair, cc, voxel 2.5 cm, N={n}", s, t, g, "--evaluator", "cc", "--voxel-size", "0.025",
            "--max-correspondences", str(n))
if test.exists():
    s, t, g = split(test, "test")
    run(f"{test.parent.name}/{test.stem}, deep_pe, N≤5000", s, t, g, "--max-correspondences", "5000")
print(f"load average after: {os.getloadavg()[0]:.2f}")
