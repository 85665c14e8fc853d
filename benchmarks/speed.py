"""Every figure of the README's speed section, in one run: our stages against the peers on the same pairs.

    .venv/bin/python benchmarks/speed.py [--pairs 20] [--node] [--write benchmarks/speed/README.md]
                                         [--update-readme]

1. The real 3DMatch pair (``../shared/data/real/3dmatch_demo.npz``): each stage of the default Deep-PE
   pipeline and of CC, in one process, ``--repeats`` interleaved rounds after a warm-up round, beside Open3D FPFH +
   RANSAC (the tutorial's settings, its FPFH timed with it) and KISS-Matcher from the raw clouds; and
   Deep-PE again with ``blas_threads: -1`` (numpy's BLAS pool left as it is: what ``auto`` saves).
2. The first ``--pairs`` pairs of the generated ``indoor_lo`` test set: median total per pair of the
   same three, and how many each registers.
3. SC2-PCR time against the correspondence budget N (2500, 5000, 8000) on the real pair at 2.5 cm (with the
   first power iteration as chosen and forced dense), and at
   N = 2500 with each count-GEMM path forced (``deep_pe_ros/kernels.py`` picks one per machine).
4. With ``--node``: the node's latency on the real pair (``deep_pe_ros.tools.soak --latency``): the second
   and later pairs reuse the unchanged target's features.

``--update-readme`` replaces the README block between ``<!-- speed:begin -->`` and ``<!-- speed:end -->``.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
REAL = REPO.parent / "shared/data/real/3dmatch_demo.npz"
STAGES = ("features", "matching", "sc2pcr", "evaluation", "refine", "total")


def _open3d_ransac(src, tgt, voxel):
    """Open3D's registration tutorial end to end: down-sample, normals, FPFH, RANSAC (as bench's peer)."""
    from deep_pe_ros import features as feat
    from deep_pe_ros.tools.bench.peers import RansacPeer

    t0 = time.perf_counter()
    fs = feat.compute(src, voxel, 2 * voxel, 5 * voxel)
    ft = feat.compute(tgt, voxel, 2 * voxel, 5 * voxel)
    t1 = time.perf_counter()
    T = RansacPeer().run(src, tgt, fs, ft, voxel, 2 * voxel)
    return T, (t1 - t0) * 1e3, (time.perf_counter() - t1) * 1e3


def _kiss(src, tgt, voxel):
    from deep_pe_ros.tools.bench.peers import KissMatcherPeer

    t0 = time.perf_counter()
    T = KissMatcherPeer().run(src, tgt, None, None, voxel, 2 * voxel)
    return T, (time.perf_counter() - t0) * 1e3


def real_pair(repeats: int) -> list:
    """Every run of the table once per round, rounds interleaved, after one uncounted round: a VM whose
    speed drifts by tens of per cent within a minute then slows every row alike, not the later ones.
    """
    from deep_pe_ros.config import preset
    from deep_pe_ros.metrics import is_success
    from deep_pe_ros.pipeline import Pipeline

    z = np.load(REAL)
    src, tgt, T_gt = z["src"], z["tgt"], z["T"]
    variants = (("deep_pe", "deep_pe", {}), ("cc", "cc", {}),
                ("deep_pe", "deep_pe, numpy's BLAS threads as they are", {"blas_threads": -1}))
    pipes = [Pipeline(preset("indoor", evaluator=ev, **over)) for ev, _, over in variants]
    runs = [[] for _ in variants]
    rs, ks, kiss_error = [], [], None
    for rnd in range(repeats + 1):
        x = _open3d_ransac(src, tgt, 0.05)
        if rnd:
            rs.append(x)
        if kiss_error is None:
            try:
                k = _kiss(src, tgt, 0.05)
                if rnd:
                    ks.append(k)
            except Exception as exc:  # noqa: BLE001 - a missing peer is reported, not fatal
                kiss_error = exc
        for pl, out_runs in zip(pipes, runs):      # the BLAS-as-is row last: its pool spins after it
            pl.forget_target()                     # one-shot pairs: nothing reused
            r = pl.register(src, tgt)
            if rnd:
                out_runs.append(r)
        time.sleep(0.2)                            # and settles before the next round's peers
    out = [f"Real 3DMatch pair ({len(src)} / {len(tgt)} points, voxel 5 cm), one process, {repeats} rounds "
           "after a warm-up round (each round runs every row once), median, ms:", "",
           "| run | " + " | ".join(STAGES) + " | correct |", "|---|" + "---|" * (len(STAGES) + 1)]
    for (_, label, _), rr in zip(variants, runs):
        med = {k: float(np.median([r.timings_ms.get(k, 0.0) for r in rr])) for k in STAGES}
        out.append(f"| pipeline, {label} | " + " | ".join(f"{med[k]:.0f}" for k in STAGES)
                   + f" | {bool(is_success(rr[0].transform, T_gt))} |")
    f, r = float(np.median([x[1] for x in rs])), float(np.median([x[2] for x in rs]))
    out.append(f"| Open3D FPFH + RANSAC | {f:.0f} (its FPFH) | | {r:.0f} (RANSAC) | | | {f + r:.0f} | "
               f"{bool(is_success(rs[0][0], T_gt))} |")
    if kiss_error is None:
        out.append(f"| KISS-Matcher | | | | | | {np.median([x[1] for x in ks]):.0f} | "
                   f"{bool(is_success(ks[0][0], T_gt))} |")
    else:
        out.append(f"| KISS-Matcher | unavailable: {type(kiss_error).__name__} | | | | | | |")
    ratio = [a.timings_ms["total"] / (b[1] + b[2]) for a, b in zip(runs[0], rs)]
    out += ["", f"Deep-PE pipeline / Open3D FPFH + RANSAC, per round: median {np.median(ratio):.2f} "
                f"(range {min(ratio):.2f}–{max(ratio):.2f})."]
    return out


def generated(n_pairs: int) -> list:
    from tqdm import tqdm

    from deep_pe_ros.config import preset
    from deep_pe_ros.metrics import is_success
    from deep_pe_ros.pipeline import Pipeline
    from deep_pe_ros.tools.data import load_pair
    from deep_pe_ros.tools.data.store import pair_paths

    d = REPO / "datasets/test/indoor_lo"
    files = pair_paths(str(d), "*.npz")[:n_pairs] if d.is_dir() else []
    if not files:
        return [f"(no generated pairs at {d}: generate them with the commands in benchmarks/run.sh)"]
    pl = Pipeline(preset("indoor"))
    t = {"pipeline": [], "ransac": [], "kiss": []}
    ok = {k: 0 for k in t}
    stages = []
    for f in tqdm(files, desc="indoor_lo", leave=False):
        p = load_pair(f)
        pl.forget_target()
        res = pl.register(p["src"], p["tgt"])
        stages.append(res.timings_ms)
        t["pipeline"].append(res.timings_ms["total"])
        ok["pipeline"] += bool(is_success(res.transform, p["T"]))
        T, fm, rm = _open3d_ransac(p["src"], p["tgt"], 0.05)
        t["ransac"].append(fm + rm)
        ok["ransac"] += bool(is_success(T, p["T"]))
        try:
            T, km = _kiss(p["src"], p["tgt"], 0.05)
            t["kiss"].append(km)
            ok["kiss"] += bool(is_success(T, p["T"]))
        except Exception:  # noqa: BLE001
            pass
    med = {k: float(np.median(v)) if v else float("nan") for k, v in t.items()}
    st = {k: float(np.median([s.get(k, 0.0) for s in stages])) for k in STAGES}
    n = len(files)
    return [f"Generated `indoor_lo`, first {n} test pairs, median per pair, ms:", "",
            "| method | median total | registered | stages (median) |", "|---|---|---|---|",
            f"| Deep-PE pipeline | {med['pipeline']:.0f} | {ok['pipeline']}/{n} | "
            + ", ".join(f"{k} {st[k]:.0f}" for k in STAGES[:-1]) + " |",
            f"| Open3D FPFH + RANSAC | {med['ransac']:.0f} | {ok['ransac']}/{n} | |",
            f"| KISS-Matcher | {med['kiss']:.0f} | {ok['kiss']}/{n} | |", "",
            f"Pipeline / RANSAC: {med['pipeline'] / med['ransac']:.2f}; pipeline / KISS-Matcher: "
            f"{med['pipeline'] / med['kiss']:.2f}."]


def budgets(repeats: int) -> list:
    """SC2-PCR against N, with the first power iteration as chosen (sparse on the CPU from
    ``sc2pcr.SPARSE_POWER_MIN_N``) and forced dense, and whether the two give the same candidates.
    """
    from deep_pe_ros import sc2pcr
    from deep_pe_ros.config import preset
    from deep_pe_ros.devices import resolve_device
    from deep_pe_ros.pipeline import prepare

    z = np.load(REAL)
    out = ["SC2-PCR against the correspondence budget N (real pair at 2.5 cm, CC), median of "
           f"{repeats}, ms; the first power iteration as chosen, and dense:", "",
           "| N | candidates | SC2-PCR | power iteration | SC2-PCR, dense power iteration | same candidates |",
           "|---|---|---|---|---|---|"]
    for n in (2500, 5000, 8000):
        cfg = preset("indoor", evaluator="cc", voxel_size=0.025, max_correspondences=n)
        corr = prepare(z["src"], z["tgt"], cfg).ctx.corr
        med, cands = {}, {}
        for power in ("auto", "dense"):
            ts = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                cands[power] = sc2pcr.generate(corr.P, corr.Q, cfg.d_thr, cfg.nms_radius, cfg.seed_ratio, cfg.k1,
                                               cfg.k2, cfg.n_pow, device=cfg.device, power=power)
                ts.append((time.perf_counter() - t0) * 1e3)
            med[power] = float(np.median(ts))
        a, d = cands["auto"], cands["dense"]
        same = bool(np.array_equal(a.R, d.R) and np.array_equal(a.t, d.t))
        path = sc2pcr.power_path(len(corr), resolve_device(cfg.device))
        out.append(f"| {len(corr)} | {len(a)} | {med['auto']:.0f} | {path} | {med['dense']:.0f} | {same} |")
    return out


def count_paths(repeats: int) -> list:
    """SC2-PCR on the real pair at N = 2500 with each count-GEMM path forced, beside the machine's choice."""
    from deep_pe_ros import kernels, sc2pcr
    from deep_pe_ros.config import preset
    from deep_pe_ros.pipeline import prepare

    z = np.load(REAL)
    cfg = preset("indoor", evaluator="cc", voxel_size=0.025, max_correspondences=2500)
    corr = prepare(z["src"], z["tgt"], cfg).ctx.corr
    out = [f"SC2-PCR's count GEMM by path (real pair at 2.5 cm, N = {len(corr)}), median of {repeats}, ms. "
           f"This machine: {kernels.describe()}.", "", "| path | SC2-PCR | same candidates as float32 |",
           "|---|---|---|"]
    ref = None
    for path in ("float32", "sparse", "int8", "auto"):
        ts, c = [], None
        for _ in range(repeats):
            t0 = time.perf_counter()
            c = sc2pcr.generate(corr.P, corr.Q, cfg.d_thr, cfg.nms_radius, cfg.seed_ratio, cfg.k1, cfg.k2,
                                cfg.n_pow, device="cpu", count_gemm=path)
            ts.append((time.perf_counter() - t0) * 1e3)
        ref = c if ref is None else ref
        same = bool(np.array_equal(c.R, ref.R) and np.array_equal(c.t, ref.t))
        label = "auto (this machine's choice)" if path == "auto" else path
        out.append(f"| {label} | {np.median(ts):.0f} | {same} |")
    return out


def node_latency() -> list:
    cmd = [sys.executable, "-m", "deep_pe_ros.tools.soak", "--latency", "--isolate", "--no-progress",
           "--params-file", str(REPO / "launch_configs/indoor.yaml"), "--params", "evaluator:=deep_pe"]
    run = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    keep = [_relative(ln) for ln in run.stdout.splitlines()
            if re.match(r"\s*(latency|stages|warm-up|accuracy|pairs)", ln)]
    return ["Node latency (`" + _relative(" ".join(["python"] + cmd[1:])) + "`):", "", "```", *keep, "```"]


def _relative(text: str) -> str:
    """Paths relative to the repository, so the report names no machine's folders."""
    return text.replace(str(REPO.parent) + "/shared/", "../shared/").replace(str(REPO) + "/", "")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=20, help="generated indoor_lo pairs (default %(default)d)")
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--node", action="store_true", help="also measure the node's latency (about a minute)")
    ap.add_argument("--write", type=Path, help="also write the report to this markdown file")
    ap.add_argument("--update-readme", action="store_true")
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore")
    if not REAL.exists():
        print(f"speed: the real pair is missing ({REAL})", file=sys.stderr)
        return 2
    from deep_pe_ros.tools.bench.runner import machine

    t0 = time.time()
    lines = [f"Machine: {machine()}; load average {os.getloadavg()[0]:.2f} at the start.", ""]
    from deep_pe_ros import kernels

    lines += [f"Compute paths chosen here: {kernels.describe()}.", ""]
    for part in (real_pair(args.repeats), generated(args.pairs), budgets(3), count_paths(3)):
        lines += part + [""]
    if args.node:
        lines += node_latency() + [""]
    lines.append(f"Load average {os.getloadavg()[0]:.2f} at the end; {time.time() - t0:.0f} s in all "
                 f"(`python benchmarks/speed.py{' --node' if args.node else ''} --pairs {args.pairs}`).")
    text = "\n".join(lines)
    print(text)
    if args.write:
        args.write.parent.mkdir(parents=True, exist_ok=True)
        args.write.write_text(text + "\n")
    if args.update_readme:
        readme = REPO / "README.md"
        s = readme.read_text()
        a, b = "<!-- speed:begin -->", "<!-- speed:end -->"
        if a not in s or b not in s:
            print("speed: README has no speed markers", file=sys.stderr)
            return 2
        readme.write_text(s[:s.index(a) + len(a)] + "\n" + text + "\n" + s[s.index(b):])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
