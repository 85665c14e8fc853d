"""Collect per-candidate evidence of pair sets for fitting and checking the confidence head.

For every pair: the pipeline's own ``prepare`` (preset of the pair's kind at the pair's voxel), then
every SC2-PCR candidate's correspondence count, Deep-PE confidence (of the given weights), success
under the benchmark rule of the pair's kind, and the δ shortlist. One ``.npz`` per pair under OUT/SET/,
resumable. The fitting script (fit.py) reads them; nothing here decides anything.

    .venv/bin/python training/collect.py --out runs/cues DIR [DIR ...] [--weights W.pt] [--limit N]
"""

from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path

import numpy as np
from tqdm import tqdm

from deep_pe_ros.config import FEATURES, preset
from deep_pe_ros.evaluators import get_evaluator
from deep_pe_ros.metrics import is_success
from deep_pe_ros.pipeline import msac_of, prepare, shortlist_of
from deep_pe_ros.structures import Cloud
from deep_pe_ros.tools.data import load_pair
from deep_pe_ros.tools.data.store import pair_paths


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", nargs="+")
    ap.add_argument("--out", required=True)
    ap.add_argument("--weights", default="", help="Deep-PE weights (default: the preset's shipped file)")
    ap.add_argument("--limit", type=int)
    ap.add_argument("--max-correspondences", type=int, help="override the presets' correspondence cap")
    ap.add_argument("--no-sensor", action="store_true")
    ap.add_argument("--features", choices=FEATURES, default=None,
                    help="matching descriptor (default: the preset's)")
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore")
    evs = {}
    # set name = parent_name (val/indoor_lo -> val_indoor_lo), so train and val sets never collide
    jobs = [(f"{Path(d).resolve().parent.name}_{Path(d).name}", f) for d in args.data
            for f in pair_paths(d, "*.npz")[:args.limit]]
    for set_name, f in tqdm(jobs, desc="cues", unit="pair"):
        out = Path(args.out) / set_name / (f.stem + ".npz")
        if out.exists():
            continue
        p = load_pair(f)
        kind = p["kind"] or "indoor"
        cfg = preset(kind, voxel_size=float(p["voxel"]) if np.isfinite(p["voxel"]) else None,
                     calibration="none", features=args.features,
                     max_correspondences=args.max_correspondences)   # the raw network output: the head is fitted on top
        if args.weights:
            cfg = cfg.replace(weights=args.weights)
        if kind not in evs:
            evs[kind] = get_evaluator("deep_pe", cfg)
        ev = evs[kind]
        ev.config = cfg
        sensor = None if args.no_sensor else (p.get("sensor") or None)
        prep = prepare(Cloud(p["src"], sensor=sensor), Cloud(p["tgt"], sensor=sensor), cfg)
        c = prep.candidates
        n = len(c)
        conf = ev.score(c, prep.ctx).confidence if n else np.zeros(0)
        ok = is_success(c.T, p["T"], kind, voxel=cfg.voxel_size) if n else np.zeros(0, bool)
        sl = shortlist_of(prep, cfg, 0, raw=conf) if n else np.zeros(0, np.int64)   # with shortlist_raw_top
        msac = msac_of(prep)
        out.parent.mkdir(parents=True, exist_ok=True)
        np.savez(out, R=c.R, t=c.t, cc=prep.cc, msac=msac, conf=conf, ok=ok, shortlist=sl, T_gt=p["T"],
                 N=len(prep.ctx.corr), kind=kind, voxel=cfg.voxel_size, overlap=p["overlap"],
                 timings=json.dumps(prep.timings_ms))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
