r"""Train the learned matching descriptor (deep_pe_ros/descriptor.py) on generated pairs only.

Positives are exact: source keypoints moved by the ground truth whose mutual nearest target keypoint lies
within one voxel. The loss is a symmetric InfoNCE over a batch of such pairs from several scans; target
keypoints within ``--exclude`` voxels of a positive are not used as its negatives. Each pair is seen
clean and once more with a random density (50–100 % of the points) and noise (up to 0.3 voxel), on top of
the generator's own sensor noise, holes and artefacts. The epoch kept is the one whose matches on the
validation pairs (the pipeline's own matching: a seeded 2500-row subset of the source, nearest target
descriptor) find the most overlapping rows' counterparts.

    .venv/bin/python training/train_descriptor.py --train datasets/train_desc/* --val datasets/val_desc/* \\
        --out deep_pe_ros/weights/descriptor.pt
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

from deep_pe_ros import descriptor, features, matching
from deep_pe_ros.config import preset
from deep_pe_ros.tools.data.store import load_pair, pair_paths, refuse_real


def _features(points, kind, voxel):
    cfg = preset(kind or "indoor", voxel_size=float(voxel))
    return features.from_config(points, cfg), cfg


def _augment(points, rng, voxel):
    keep = rng.random(len(points)) < rng.uniform(0.5, 1.0)
    pts = points[keep]
    return (pts + rng.normal(0.0, rng.uniform(0.0, 0.3) * voxel, pts.shape)).astype(np.float32)


def _positives(fs, ft, T, voxel):
    from scipy.spatial import cKDTree

    P = fs.xyz @ T[:3, :3].T + T[:3, 3]
    d, j = cKDTree(ft.xyz).query(P, k=1, workers=-1)
    _, back = cKDTree(P).query(ft.xyz[j], k=1, workers=-1)
    ok = (d < voxel) & (back == np.arange(len(P)))
    return np.nonzero(ok)[0], j[ok]


def prepare(paths, k, radius_factor, anchors, seed, cache: Path):
    """Per pair version: source and target patch inputs of up to ``anchors`` positives (cached on disk)."""
    from tqdm import tqdm

    items = []
    rng = np.random.default_rng(seed)
    for path in tqdm(paths, desc="prepare", unit="pair"):
        key = hashlib.sha1(f"{Path(path).resolve()}|{k}|{radius_factor}|{anchors}|{seed}".encode()).hexdigest()[:16]
        f = cache / f"{key}.npz"
        if f.is_file():
            with np.load(f) as z:
                n = int(z["n"])
                items += [{name: z[f"{v}_{name}"] for name in ("xs", "ms", "cs", "xt", "mt", "ct", "qt")}
                          for v in range(n)]
            continue
        pair = load_pair(path)
        voxel = float(pair["voxel"])
        out = {}
        versions = 0
        for v in range(2):
            src, tgt = pair["src"], pair["tgt"]
            if v == 1:
                src, tgt = _augment(src, rng, voxel), _augment(tgt, rng, voxel)
            try:
                fs, _ = _features(src, pair["kind"], voxel)
                ft, _ = _features(tgt, pair["kind"], voxel)
            except Exception:
                continue
            si, tj = _positives(fs, ft, pair["T"], voxel)
            if len(si) < 16:
                continue
            pick = rng.choice(len(si), min(anchors, len(si)), replace=False)
            si, tj = si[pick], tj[pick]
            xs, ms = descriptor.patch_inputs(fs.xyz, fs.normals, fs.fpfh, voxel, si, k, radius_factor)
            xt, mt = descriptor.patch_inputs(ft.xyz, ft.normals, ft.fpfh, voxel, tj, k, radius_factor)
            rec = {"xs": xs.astype(np.float16), "ms": ms, "cs": fs.fpfh[si], "xt": xt.astype(np.float16), "mt": mt,
                   "ct": ft.fpfh[tj], "qt": (ft.xyz[tj] / voxel).astype(np.float32)}
            items.append(rec)
            out.update({f"{versions}_{name}": a for name, a in rec.items()})
            versions += 1
        np.savez(f, n=versions, **out)
    return items


def _val_pairs(paths):
    """Per val pair: features of both clouds, the pipeline's source rows and the inlier threshold."""
    from tqdm import tqdm

    out = []
    for path in tqdm(paths, desc="val", unit="pair"):
        pair = load_pair(path)
        voxel = float(pair["voxel"])
        fs, cfg = _features(pair["src"], pair["kind"], voxel)
        ft, _ = _features(pair["tgt"], pair["kind"], voxel)
        rows = matching.source_rows(len(fs), cfg.max_correspondences, cfg.seed)
        out.append((fs, ft, rows, pair["T"], cfg.inlier_threshold, voxel))
    return out


def inlier_ratios(net, val, k, radius_factor):
    """Mean over the val pairs of (inlier ratio of the matches, share of the overlapping source rows matched
    within the inlier threshold), with the network (FPFH when net is None). The second is the one kept:
    at 10–30 % overlap most rows have no counterpart, and the first is then mostly noise.
    """
    from scipy.spatial import cKDTree

    model = None if net is None else descriptor.LearnedDescriptor.from_network(net, k, radius_factor)
    ratios, recalls = [], []
    for fs, ft, rows, T, thr, voxel in val:
        if model is None:
            a, b = fs.fpfh[rows], ft.fpfh
        else:
            a = model.describe(fs.xyz, fs.normals, fs.fpfh, voxel, rows)
            b = model.describe(ft.xyz, ft.normals, ft.fpfh, voxel)
        j = np.argmax(a @ b.T, axis=1)
        P = fs.xyz[rows] @ T[:3, :3].T + T[:3, 3]
        hit = np.linalg.norm(P - ft.xyz[j], axis=1) < thr
        overlap = cKDTree(ft.xyz).query(P, k=1, workers=-1)[0] < voxel
        ratios.append(float(hit.mean()))
        recalls.append(float(hit[overlap].mean()) if overlap.any() else 0.0)
    return float(np.mean(ratios)), float(np.mean(recalls))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--train", nargs="+", required=True, help="generated pair directories to train on")
    ap.add_argument("--val", nargs="+", required=True, help="generated pair directories to choose the epoch on")
    ap.add_argument("--val-limit", type=int, default=20, help="first N pairs of each val directory")
    ap.add_argument("--out", required=True)
    ap.add_argument("--k", type=int, default=32, help="neighbours per patch")
    ap.add_argument("--radius-factor", type=float, default=6.0, help="patch radius in voxels")
    ap.add_argument("--dim", type=int, default=32)
    ap.add_argument("--width", type=int, default=64)
    ap.add_argument("--anchors", type=int, default=256, help="positives per pair version")
    ap.add_argument("--batch", type=int, default=4, help="pair versions per step")
    ap.add_argument("--epochs", type=int, default=12)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--tau", type=float, default=0.07, help="InfoNCE temperature")
    ap.add_argument("--exclude", type=float, default=3.0, help="no negatives within this many voxels of a positive")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache", default="runs/desc/cache")
    args = ap.parse_args(argv)

    import torch
    from tqdm import tqdm

    train_paths = [p for d in args.train for p in pair_paths(d)]
    val_paths = [p for d in args.val for p in pair_paths(d)[:args.val_limit]]
    refuse_real(train_paths + val_paths, "train_descriptor")
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(args.seed)
    items = prepare(train_paths, args.k, args.radius_factor, args.anchors, args.seed, cache)
    val = _val_pairs(val_paths)
    base = inlier_ratios(None, val, args.k, args.radius_factor)
    print(f"{len(items)} training pair versions; val FPFH: inlier ratio {base[0]:.4f}, overlap recall {base[1]:.4f}",
          flush=True)
    net = descriptor.build_network(args.dim, args.width)
    opt = torch.optim.Adam(net.parameters(), lr=args.lr)
    steps = args.epochs * ((len(items) + args.batch - 1) // args.batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=args.lr, total_steps=steps, pct_start=0.1)
    rng = np.random.default_rng(args.seed)
    best, history = -1.0, []
    for epoch in range(args.epochs):
        net.train()
        order = rng.permutation(len(items))
        losses = []
        t0 = time.perf_counter()
        for s in tqdm(range(0, len(order), args.batch), desc=f"epoch {epoch}", unit="step", leave=False):
            batch = [items[i] for i in order[s:s + args.batch]]
            cat = {name: np.concatenate([b[name] for b in batch]) for name in batch[0]}
            group = np.concatenate([np.full(len(b["qt"]), g) for g, b in enumerate(batch)])
            ds = net(torch.from_numpy(cat["xs"].astype(np.float32)), torch.from_numpy(cat["ms"]),
                     torch.from_numpy(cat["cs"].astype(np.float32)))
            dt = net(torch.from_numpy(cat["xt"].astype(np.float32)), torch.from_numpy(cat["mt"]),
                     torch.from_numpy(cat["ct"].astype(np.float32)))
            logits = ds @ dt.T / args.tau
            q = torch.from_numpy(cat["qt"])
            g = torch.from_numpy(group)
            near = (torch.cdist(q, q) < args.exclude) & (g[:, None] == g[None, :])
            near.fill_diagonal_(False)
            logits = logits.masked_fill(near, float("-inf"))
            target = torch.arange(len(ds))
            loss = 0.5 * (torch.nn.functional.cross_entropy(logits, target)
                          + torch.nn.functional.cross_entropy(logits.T, target))
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            losses.append(loss.item())
        net.eval()
        ir = inlier_ratios(net, val, args.k, args.radius_factor)
        history.append({"epoch": epoch, "loss": float(np.mean(losses)), "val_inlier_ratio": ir[0],
                        "val_overlap_recall": ir[1], "seconds": round(time.perf_counter() - t0, 1)})
        print(json.dumps(history[-1]), flush=True)
        if ir[1] > best:
            best = ir[1]
            meta = {"k": args.k, "radius_factor": args.radius_factor, "dim": args.dim, "width": args.width,
                    "epoch": epoch, "val_inlier_ratio": ir[0], "val_overlap_recall": ir[1],
                    "val_fpfh_inlier_ratio": base[0], "val_fpfh_overlap_recall": base[1],
                    "train": [str(d) for d in args.train], "val": [str(d) for d in args.val],
                    "args": vars(args)}
            torch.save({"state": net.state_dict(), "meta": meta}, args.out)
    print(f"kept epoch {meta['epoch']}: val inlier ratio {meta['val_inlier_ratio']:.4f} (FPFH {base[0]:.4f}), "
          f"overlap recall {meta['val_overlap_recall']:.4f} (FPFH {base[1]:.4f}) -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
