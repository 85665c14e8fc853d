"""Data-set generation: seed ranges per split, the pair files plus manifest, and the ``deep-pe data`` CLI.

A split owns a disjoint block of scene seeds (train [0, 1e6), val [1e6, 2e6), test [2e6, 3e6)), so no
room or street of a test set can ever appear in training, whatever seed offsets the user picks.
"""

from __future__ import annotations

import json
import re
from dataclasses import replace
from pathlib import Path
from typing import Optional, Union

import numpy as np
from tqdm import tqdm

from .objects import RELIEFS
from .pairs import (
    BINS,
    OUTDOOR_NONE_DISTANCE,
    OVERLAP_RULES,
    VOXEL,
    IndoorParams,
    ObjectParams,
    OutdoorParams,
    RevisitParams,
    indoor_scene_pairs,
    object_scene_pairs,
    outdoor_scene_pairs,
    revisit_scene_pairs,
)
from .sensors import LIDARS
from .store import save_pair

KINDS = ("indoor", "outdoor", "object")
PARAMS = {"indoor": IndoorParams, "outdoor": OutdoorParams, "object": ObjectParams}
SPLITS = {"train": 0, "val": 1_000_000, "test": 2_000_000}
SPLIT_SIZE = 1_000_000
_KIND_ID = {"indoor": 1, "outdoor": 2, "object": 3}
FORMAT = "deep_pe_ros.tools.data/1"
OVERLAP_DEFINITION = ("max over both directions of the fraction of one cloud's points (voxel-downsampled at "
                      "`voxel`) within 1.5*voxel of a voxel-downsampled point of the other, under T; the "
                      "directed values are in each entry as overlap_src_tgt / overlap_tgt_src")
HEADING_DEFINITION = ("heading_deg: yaw of the target sensor in the source sensor's frame, in [0, 360); direction: "
                      "same (within 45 deg of 0), opposite (within 45 deg of 180) or crossing; distance: between the "
                      "two sensors (m)")


def split_range(split: str) -> range:
    """The scene seeds a split may use."""
    if split not in SPLITS:
        raise ValueError(f"split: unknown {split!r} (use {', '.join(SPLITS)})")
    return range(SPLITS[split], SPLITS[split] + SPLIT_SIZE)


def scene_seed(split: str, seed: int, index: int) -> int:
    """Seed of scene ``index`` of a data set = split base + user seed + index, never leaving the split."""
    r = split_range(split)
    s = r.start + int(seed) + int(index)
    if seed < 0 or index < 0 or s not in r:
        raise ValueError(f"seed: {seed} + scene {index} leaves the {split} seed range "
                         f"[{r.start}, {r.stop}) (use 0 <= seed + scenes < {SPLIT_SIZE})")
    return s


def scene_rng(kind: str, seed: int) -> np.random.Generator:
    """Independent stream per (kind, scene seed): indoor and outdoor scene 7 share nothing."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), _KIND_ID[kind]]))


def _overlap_range(bin: str, overlap_min: Optional[float], overlap_max: Optional[float]) -> tuple:
    if bin not in BINS:
        raise ValueError(f"bin: unknown {bin!r} (use {', '.join(BINS)})")
    lo, hi = BINS[bin]
    lo = lo if overlap_min is None else float(overlap_min)
    hi = hi if overlap_max is None else float(overlap_max)
    if not (0.0 <= lo < hi <= 1.0):
        raise ValueError(f"overlap: need 0 <= overlap-min < overlap-max <= 1, got {lo} and {hi}")
    return lo, hi


def generate(kind: str, split: str, pairs: int, seed: int, out: Union[str, Path], bin: str = "any",
             progress: bool = True, overlap_min: Optional[float] = None, overlap_max: Optional[float] = None,
             pairs_per_scene: Optional[int] = None,
             params: Optional[Union[IndoorParams, OutdoorParams, ObjectParams]] = None) -> Path:
    """Write ``out/pair_00000.npz …`` and ``out/manifest.json``; returns ``out``.

    Scenes are generated one after another (scene seeds split base + seed, + 1, …) and each contributes up to
    ``pairs_per_scene`` pairs whose overlap falls in the bin (rejection sampling), until ``pairs`` are written.
    The same arguments always give byte-identical files.
    """
    if kind not in KINDS:
        raise ValueError(f"kind: unknown {kind!r} (use {', '.join(KINDS)})")
    split_range(split)
    if isinstance(pairs, bool) or not isinstance(pairs, (int, np.integer)) or pairs < 1:
        raise ValueError(f"pairs: must be a positive integer, got {pairs!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed: must be a non-negative integer, got {seed!r}")
    scene_seed(split, seed, 0)
    lo, hi = _overlap_range(bin, overlap_min, overlap_max)
    if params is None:
        params = PARAMS[kind]()
    if not isinstance(params, PARAMS[kind]):
        raise ValueError(f"params: wrong parameter type {type(params).__name__} for kind {kind}")
    if bin == "revisit":
        if kind != "outdoor":
            raise ValueError(f"bin: revisit pairs are LiDAR revisits, only for --kind outdoor (not {kind})")
        if params.revisit is None:
            params = replace(params, revisit=RevisitParams())
    elif getattr(params, "revisit", None) is not None:
        raise ValueError(f"revisit: revisit parameters need bin revisit, not {bin}")
    if kind == "outdoor" and bin == "none" and "none" not in params.distance:
        params = replace(params, distance={**params.distance, "none": OUTDOOR_NONE_DISTANCE})
    if pairs_per_scene is not None:
        if pairs_per_scene < 1:
            raise ValueError(f"pairs-per-scene: must be >= 1, got {pairs_per_scene}")
        params = replace(params, pairs_per_scene=int(pairs_per_scene))
    scene_seed(split, seed, -(-pairs // params.pairs_per_scene) - 1)  # the fewest scenes it can take
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"out: {out} exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    for stale in out.iterdir():  # a re-run must not leave pairs of an earlier, larger run behind
        if re.fullmatch(r"pair_\d{5,}\.npz", stale.name) or stale.name == "manifest.json":
            stale.unlink()

    entries: list = []
    seeds_used: list = []
    max_scenes = max(40, 25 * pairs)
    bar = tqdm(total=pairs, disable=not progress, desc=f"{kind} {split} {bin}", unit="pair")
    index = 0
    try:
        while len(entries) < pairs:
            if index >= max_scenes:
                raise ValueError(f"overlap: only {len(entries)} of {pairs} pairs in [{lo}, {hi}] "
                                 f"after {index} scenes; widen the overlap range")
            s = scene_seed(split, seed, index)
            rng = scene_rng(kind, s)
            n_max = min(params.pairs_per_scene, pairs - len(entries))
            if kind == "indoor":
                got = indoor_scene_pairs(s, rng, lo, hi, params, n_max)
            elif kind == "object":
                got = object_scene_pairs(s, rng, lo, hi, bin, params, n_max)
            elif bin == "revisit":
                got = revisit_scene_pairs(s, rng, lo, hi, params, n_max)
            else:
                got = outdoor_scene_pairs(s, rng, lo, hi, bin, params, n_max)
            seeds_used.append(s)
            for p in got:
                name = f"pair_{len(entries):05d}.npz"
                save_pair(out / name, p)
                entries.append({"file": name, "overlap": round(float(p["overlap"]), 6),
                                "src_points": int(len(p["src"])), "tgt_points": int(len(p["tgt"])),
                                **p["meta"]})
                bar.update(1)
            index += 1
    finally:
        bar.close()
    manifest = {
        "format": FORMAT, "kind": kind, "split": split, "seed": int(seed), "bin": bin,
        "overlap_range": [lo, hi], "overlap_definition": OVERLAP_DEFINITION, "voxel": VOXEL[kind],
        "seed_range": [split_range(split).start, split_range(split).stop], "scene_seeds": seeds_used,
        "params": params.to_dict(), "num_pairs": len(entries), "pairs": entries,
    }
    if bin == "revisit":
        manifest["heading_definition"] = HEADING_DEFINITION
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return out


# --- CLI ------------------------------------------------------------------------------------------
def add_cli(subparsers) -> None:
    """Mount ``data generate`` on a ``deep-pe`` argparse sub-parser collection."""
    p = subparsers.add_parser("data", help="synthetic indoor / outdoor / object registration data sets")
    sub = p.add_subparsers(dest="data_command", metavar="{generate}")
    sub.required = True
    g = sub.add_parser("generate", help="write pair_*.npz + manifest.json for one split and overlap bin")
    g.add_argument("--kind", required=True, choices=KINDS,
                   help="indoor (3DMatch-like), outdoor (KITTI-like) or object (laser-triangulation scans "
                   "around a statuette)")
    g.add_argument("--split", required=True, choices=tuple(SPLITS), help="train, val or test (disjoint seeds)")
    g.add_argument("--pairs", required=True, type=int, help="number of pairs to write")
    g.add_argument("--seed", type=int, default=0, help="offset into the split's seed range (default 0)")
    g.add_argument("--out", required=True, help="output directory")
    g.add_argument("--bin", default="any", choices=tuple(BINS),
                   help="overlap bin: hi (>30%%, 3DMatch), lo (10-30%%, 3DLoMatch), any (>=10%%), "
                   "none (<2%%: hard negatives); revisit (outdoor): LiDAR revisits 5-30 m apart, any relative heading")
    g.add_argument("--overlap-min", type=float, default=None, help="override the bin's lower overlap bound")
    g.add_argument("--overlap-max", type=float, default=None, help="override the bin's upper overlap bound")
    g.add_argument("--pairs-per-scene", type=int, default=None, help="pairs drawn from one room / drive / object (4)")
    g.add_argument("--relief", choices=RELIEFS, default=None,
                   help="object surface relief: bumps (default), fine (1-4 mm bumps) or waves (the object "
                   "generator before 2026-12-16)")
    g.add_argument("--overlap", choices=OVERLAP_RULES, default=None,
                   help="object pairs: the overlap that bins a pair, max of both directions (default) or directed "
                   "(src -> tgt, the share of the source the target also saw: the rule of the real dev set)")
    g.add_argument("--plate", type=float, default=None, metavar="P",
                   help="object pairs: probability that an object stands on a flat base plate (default 0.3); 0 "
                   "gives scans like the real dev set's, whose plate-free statues match far more features")
    g.add_argument("--distance", metavar="MIN,MAX", default=None,
                   help="--bin revisit: the sensors' distance range in metres (default 5,30)")
    g.add_argument("--lidar", choices=tuple(LIDARS), default=None,
                   help="outdoor pairs: the spinning LiDAR's beam layout: hdl64 (default, KITTI's), hdl32, vlp16 "
                   "(16 beams, +-15 deg) or os128")
    g.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run_cli)


def run_cli(args) -> int:
    """Run a parsed ``data`` command; raises ValueError (one line) on bad arguments."""
    if getattr(args, "data_command", None) != "generate":
        raise ValueError("data: use `deep-pe data generate ...`")
    params = None
    knobs = {k: v for k, v in (("relief", args.relief), ("overlap", args.overlap),
                               ("plate", getattr(args, "plate", None))) if v is not None}
    if knobs:
        if args.kind != "object":
            raise ValueError(f"{', '.join(knobs)}: only for --kind object")
        params = ObjectParams(**knobs)
    outdoor = {}
    if getattr(args, "distance", None) is not None:
        if args.kind != "outdoor" or args.bin != "revisit":
            raise ValueError("distance: only for --kind outdoor --bin revisit")
        outdoor["revisit"] = RevisitParams(distance=_min_max(args.distance, "distance"))
    if getattr(args, "lidar", None) is not None:
        if args.kind != "outdoor":
            raise ValueError("lidar: only for --kind outdoor")
        outdoor["lidar"] = LIDARS[args.lidar]
    if outdoor:
        params = OutdoorParams(**outdoor)
    out = generate(args.kind, args.split, args.pairs, args.seed, args.out, bin=args.bin,
                   progress=not args.quiet, overlap_min=args.overlap_min, overlap_max=args.overlap_max,
                   pairs_per_scene=args.pairs_per_scene, params=params)
    man = json.loads((out / "manifest.json").read_text())
    ov = [p["overlap"] for p in man["pairs"]]
    extra = ""
    if man["bin"] == "revisit":
        d = [p["distance"] for p in man["pairs"]]
        dirs = [p["direction"] for p in man["pairs"]]
        extra = f"; {min(d):.1f}-{max(d):.1f} m apart, " + ", ".join(f"{dirs.count(k)} {k}" for k in
                                                                   ("same", "crossing", "opposite"))
    print(f"wrote {man['num_pairs']} {args.kind} pairs to {out} (overlap {min(ov):.2f}-{max(ov):.2f}, "
          f"{len(man['scene_seeds'])} scenes{extra})")
    return 0


def _min_max(text: str, name: str) -> tuple:
    """``"5,30"`` → (5.0, 30.0); a one-line ValueError for anything else (the bounds are checked by the params)."""
    parts = str(text).split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        return float(parts[0]), float(parts[1])
    except ValueError:
        raise ValueError(f"{name}: expected MIN,MAX (two numbers), got {text!r}") from None
