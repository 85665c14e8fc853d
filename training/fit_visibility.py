"""Fit the free-space stage of a trust head on generated pairs that carry a sensor model.

The trust head's confidence sees the candidates, not the sensor. When the sensor is known, the chosen
pose's free-space violation (the share of its points that the target sensor would have seen in front of
its surface) is evidence the head never had. This fits the stage that adds it:

    confidence = σ(a · logit(head confidence) + b · violation % + c),   a ≥ 0, b ≤ 0

For every pair: the pipeline with the preset of its kind and the head *without* its free-space stage,
then (chosen pose's confidence, its violation, is it correct). Pairs with overlap < 5 % count as wrong.
The stage also decides the choice (``free_space_rerank``: the most confident candidates are tested and
the most confident after the test wins), so a second pass registers again with the first pass's stage
and refits on what that pipeline chooses (``--passes``, as fit.py calibrates on its own choice).
Generated data only (a path with a ``real`` folder is refused); the sets are written into the head's
``meta.visibility``. Rows are cached (``--cache``), so a refit does not re-register.

    .venv/bin/python training/fit_visibility.py --weights deep_pe_ros/weights/deep_pe_indoor.pt \
        --head deep_pe_ros/weights/deep_pe_indoor.trust.json --cache runs/vis_rows/indoor.jsonl \
        datasets/val/indoor_lo datasets/val/indoor_hi datasets/val/indoor_none
"""

from __future__ import annotations

import argparse
import json
import tempfile
import warnings
from pathlib import Path

import numpy as np
from tqdm import tqdm

from deep_pe_ros.confidence import VISIBILITY_FEATURES, VISIBILITY_SIGNS, TrustHead, fit_logistic, visibility_matrix
from deep_pe_ros.config import preset
from deep_pe_ros.metrics import expected_calibration_error, is_success
from deep_pe_ros.pipeline import Pipeline
from deep_pe_ros.structures import Cloud
from deep_pe_ros.tools.data import load_pair
from deep_pe_ros.tools.data.store import pair_paths, refuse_real

NO_OVERLAP = 0.05


def collect(dirs, weights: str, head: TrustHead, cache: Path) -> list:
    """One row per pair: set, pair, kind, overlap, the chosen candidate's head confidence (before the
    free-space stage), its violation, correct. ``head`` (with or without a stage) is the pipeline's.
    """
    rows = {}
    if cache.exists():
        for line in cache.read_text().splitlines():
            r = json.loads(line)
            rows[(r["set"], r["pair"])] = r
    cache.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        bare = head.save(Path(tmp) / "head.trust.json")
        pipes = {}
        jobs = [(f"{Path(d).resolve().parent.name}/{Path(d).name}", f) for d in dirs for f in pair_paths(d, "*.npz")]
        with open(cache, "a") as fh:
            for set_name, f in tqdm(jobs, desc="free-space rows", unit="pair"):
                if (set_name, f.stem) in rows:
                    continue
                p = load_pair(f)
                kind = p["kind"] or "indoor"
                voxel = float(p["voxel"]) if np.isfinite(p["voxel"]) else None
                cfg = preset(kind, voxel_size=voxel, weights=weights, calibration=str(bare))
                key = (kind, cfg.voxel_size)
                if key not in pipes:
                    pipes[key] = Pipeline(cfg, warmup=False)
                sensor = p.get("sensor") or None
                res = pipes[key].register(Cloud(p["src"], sensor=sensor), Cloud(p["tgt"], sensor=sensor))
                ok = bool(is_success(res.transform[None], p["T"], kind, voxel=cfg.voxel_size)[0]) and \
                    float(p["overlap"]) >= NO_OVERLAP and res.best >= 0
                pick = np.flatnonzero(res.shortlist == res.best)
                before = float(res.confidences[pick[0]]) if len(pick) and res.confidences is not None else None
                r = {"set": set_name, "pair": f.stem, "kind": kind, "overlap": float(p["overlap"]),
                     "confidence": before, "reported": res.confidence, "violation": res.visibility, "correct": ok,
                     "gate": bool(res.gate)}
                rows[(set_name, f.stem)] = r
                fh.write(json.dumps(r) + "\n")
                fh.flush()
    return [rows[k] for k in sorted(rows) if k[0] in {f"{Path(d).resolve().parent.name}/{Path(d).name}"
                                                        for d in dirs}]


def rates(conf: np.ndarray, y: np.ndarray, lam: float = 0.5) -> dict:
    return {"wrong_flagged": float(np.mean(conf[~y] < lam)) if (~y).any() else None,
            "correct_flagged": float(np.mean(conf[y] < lam)) if y.any() else None,
            "ece": float(expected_calibration_error(conf, y).ece)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", nargs="+", help="generated pair folders with a sensor model")
    ap.add_argument("--weights", required=True)
    ap.add_argument("--head", required=True, help="trust-head file to extend (rewritten in place unless --out)")
    ap.add_argument("--cache", required=True, help="JSON-lines file of the per-pair rows")
    ap.add_argument("--out")
    ap.add_argument("--l2", type=float, default=1e-2)
    ap.add_argument("--passes", type=int, default=2, help="fit, then register again with the fitted stage "
                    "choosing and refit, this many times in all (default 2)")
    args = ap.parse_args(argv)
    refuse_real(args.data, "fit_visibility")
    warnings.simplefilter("ignore")
    head = TrustHead.load(args.head)
    head.vis_w = None                           # pass 1: the head's own choice, no stage
    passes = []
    for k in range(max(1, args.passes)):
        cache = Path(args.cache)
        cache = cache.with_name(f"{cache.stem}.pass{k + 1}{cache.suffix}")
        rows = [r for r in collect(args.data, args.weights, head, cache)
                if r["violation"] is not None and r["confidence"] is not None]
        if not rows:
            raise SystemExit("fit_visibility: no pair has a sensor model (nothing to fit)")
        conf = np.array([r["confidence"] for r in rows])
        vio = np.array([r["violation"] for r in rows])
        y = np.array([r["correct"] for r in rows])
        w, b = fit_logistic(visibility_matrix(conf, vio), y, l2=args.l2, signs=VISIBILITY_SIGNS)
        passes.append({"pass": k + 1, "pairs": len(rows), "correct": int(y.sum()), "vis_w": w.round(4).tolist(),
                       "vis_b": round(b, 4)})
        head.vis_w, head.vis_b = w, b
    new = np.array([head.with_visibility(c, v) for c, v in zip(conf, vio)])
    report = {"pairs": len(rows), "correct": int(y.sum()), "before": rates(conf, y), "after": rates(new, y),
              "passes": passes, "sets": sorted({r["set"] for r in rows}), "features": list(VISIBILITY_FEATURES),
              "l2": args.l2}
    head.meta["visibility"] = report
    out = head.save(args.out or args.head)
    print(json.dumps({"out": str(out), "vis_w": w.round(4).tolist(), "vis_b": round(b, 4), **report}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
