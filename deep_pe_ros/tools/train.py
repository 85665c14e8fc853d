"""Training Deep-PE from registration pair files (``deep-pe train``).

A pair file is an ``.npz`` with ``src``, ``tgt`` (N×3 float32), ``T`` (4×4, source → target) and
optionally ``kind`` ("indoor" / "outdoor", picks the preset) and ``voxel`` (the registration voxel; it
overrides the preset's, as in the benchmark, unless ``voxel=`` / ``--voxel`` is given).

Per pair, once (cached on disk, so later runs and resumed runs skip it): the pipeline's features,
correspondences and SC2-PCR candidates (``pipeline.prepare`` when it exists, else the same stages called
directly), the two-level Deep-PE features, and the ground-truth correspondences — the fine source points
that land within τ = 2·voxel of a target keypoint under the true pose — kept as their first and second
moments, so that d(x) = RMSE_p ‖x(p) − T_gt(p)‖ of any pose x is a closed form (:func:`pose_rmse`).
A pose is correct when d(x) < β = 4·voxel (0.2 m at 5 cm).

Per step: one pair, 10 correct + 10 incorrect poses. Correct ones are SC2-PCR's correct candidates (up to
half) and perturbations of the truth; incorrect ones are SC2-PCR's wrong candidates (up to half: the hard
negatives that fool CC) and perturbations — tiny (0–5°), small (5–15°) and large
(15–60°) rotations about the overlap centroid plus Gaussian translations — labelled by d(x), so the
small ones land on both sides of the boundary. Adam, lr 1e-3 with linear warm-up and cosine decay to
1e-5 (training from scratch; the paper's 1e-6 is for fine-tuning), gradient clipping at 5.

Validation each epoch, per val pair on its CC shortlist (top ⌈δ·S⌉ SC2-PCR candidates, as at inference):
recall = share of pairs whose highest-confidence candidate is correct; also CC's recall on the same
shortlist, the oracle (share with any correct candidate), and AUC / accuracy of the classification.
The weights file ``out`` keeps the best epoch (by recall, then AUC); ``out`` + ``.ckpt`` the last one,
resumable. Everything random derives from (seed, epoch, step), so a run is reproducible and a resumed
run continues exactly as an uninterrupted one.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import List, Optional, Sequence

import numpy as np

from ..config import PRESETS, Config, preset
from ..geometry import rotation_about, rre_deg, rte_m
from ..metrics import thresholds_for
from ..structures import Cloud

CACHE_VERSION = 1
CKPT_FORMAT = "deep_pe_ros.deep_pe.ckpt"
BETA_VOXELS = 4.0          # correct pose: d(x) < β = 4·voxel
TAU_VOXELS = 2.0           # GT correspondence: within τ = 2·voxel of a target keypoint
NO_OVERLAP = 0.05          # pairs sharing less than this: hard negatives, no pose of them is "correct"
WRONG_D_BETAS = 1e3        # d(x) given to every pose of such a pair (far beyond β: label 0)


# ---------------------------------------------------------------------------------------------------
# Pose-independent pair material
# ---------------------------------------------------------------------------------------------------
@dataclass
class PairData:
    """What training and validation need of one pair (all numpy, no torch)."""

    name: str
    kind: str
    voxel: float
    t: float                  # Deep-PE neighbour threshold of the pair's config
    beta: float               # correctness threshold on d(x)
    src: object               # TwoLevel
    tgt: object               # TwoLevel
    T: np.ndarray             # (4, 4) ground truth
    mu: np.ndarray            # (3,) mean of the GT-correspondence source points
    M2: np.ndarray            # (3, 3) their second moment E[p pᵀ]
    n_gt: int
    cand_R: np.ndarray        # (S, 3, 3) SC2-PCR candidates
    cand_t: np.ndarray        # (S, 3)
    cand_cc: np.ndarray       # (S,)
    cand_d: np.ndarray        # (S,)
    shortlist: np.ndarray     # indices of the CC shortlist (what the evaluator scores at inference)
    vis: object = None        # visibility.PairVisibility of the pair's range images (visibility models)
    negative_only: bool = False   # nothing shared (overlap < NO_OVERLAP): every pose is a wrong answer


def pose_rmse(R: np.ndarray, t: np.ndarray, T_gt: np.ndarray, mu: np.ndarray, M2: np.ndarray) -> np.ndarray:
    """d(x) for poses (R, t): RMSE of ‖x(p) − T_gt(p)‖ over points with mean ``mu``, 2nd moment ``M2``.

    With A = R − R_gt, b = t − t_gt: E‖A p + b‖² = tr(A M2 Aᵀ) + 2 bᵀ A μ + ‖b‖².
    """
    R = np.asarray(R, np.float64).reshape(-1, 3, 3)
    t = np.asarray(t, np.float64).reshape(-1, 3)
    A = R - T_gt[:3, :3]
    b = t - T_gt[:3, 3]
    ms = (np.einsum("sij,jk,sik->s", A, M2, A) + 2.0 * np.einsum("si,sij,j->s", b, A, mu)
          + np.einsum("si,si->s", b, b))
    return np.sqrt(np.maximum(ms, 0.0))


def _pipeline_prepare(src: np.ndarray, tgt: np.ndarray, cfg: Config):
    """(ctx, candidates, cc) from the pipeline, or from its stages when ``pipeline.prepare`` is absent."""
    try:
        from .. import pipeline

        prepare = pipeline.prepare
    except (ImportError, AttributeError):
        prepare = None
    if prepare is not None:
        prep = prepare(Cloud(points=src), Cloud(points=tgt), cfg)
        if isinstance(prep, tuple):
            return prep
        return prep.ctx, prep.candidates, prep.cc
    from .. import features, matching, sc2pcr

    fs = features.from_config(src, cfg, what="source")
    ft = features.from_config(tgt, cfg, what="target")
    corr = matching.match(fs, ft, cfg.max_correspondences, cfg.mutual, seed=cfg.seed)
    cands = sc2pcr.generate(corr.P, corr.Q, cfg.d_thr, cfg.nms_radius, cfg.seed_ratio, cfg.k1, cfg.k2, cfg.n_pow)
    cc = np.zeros(len(cands), np.int64)
    if len(cands):
        cc = (sc2pcr.residuals_sq(cands.R, cands.t, corr.P, corr.Q) < cfg.inlier_threshold ** 2).sum(1)
    ctx = SimpleNamespace(source=fs, target=ft, corr=corr, config=cfg, source_cloud=None, target_cloud=None,
                          cache={})
    return ctx, cands, cc


def pair_config(kind: str, voxel: Optional[float] = None) -> Config:
    cfg = preset(kind if kind in PRESETS else "indoor")
    return cfg.replace(voxel_size=float(voxel)) if voxel else cfg


def prepare_pair(path, extractor, voxel: Optional[float] = None) -> PairData:
    """Run the pipeline's pose-independent stages on a pair file and collect the training material."""
    from scipy.spatial import cKDTree

    z = np.load(path, allow_pickle=False)
    src = np.asarray(z["src"], np.float32)
    tgt = np.asarray(z["tgt"], np.float32)
    T = np.asarray(z["T"], np.float64).reshape(4, 4)
    kind = str(z["kind"]) if "kind" in z.files else "indoor"
    if voxel is None and "voxel" in z.files and np.isfinite(float(z["voxel"])):
        voxel = float(z["voxel"])       # the registration voxel the pair was made for (as the benchmark does)
    cfg = pair_config(kind, voxel)
    overlap = float(z["overlap"]) if "overlap" in z.files else float("nan")
    ctx, cands, cc = _pipeline_prepare(src, tgt, cfg)
    two_s, two_t = extractor.extract(ctx)
    v = cfg.voxel_size
    # GT correspondences: fine source points within τ of a target keypoint under the true pose.
    p = two_s.fine_xyz.astype(np.float64)
    dist, _ = cKDTree(np.asarray(ctx.target.xyz, np.float64)).query(p @ T[:3, :3].T + T[:3, 3], k=1)
    gt = p[dist < TAU_VOXELS * v]
    if len(gt) < 3:          # no overlap to speak of: judge poses over the whole source instead
        gt = p
    mu, M2 = gt.mean(0), (gt.T @ gt) / len(gt)
    R = np.asarray(cands.R, np.float64).reshape(-1, 3, 3)
    t = np.asarray(cands.t, np.float64).reshape(-1, 3)
    cc = np.asarray(cc, np.int64).reshape(-1)
    short = np.argsort(-cc, kind="stable")[:cfg.shortlist_size(len(cc))]   # CC order, as the pipeline's
    return PairData(name=Path(path).name, kind=kind if kind in PRESETS else "indoor", voxel=v, t=cfg.t,
                    beta=BETA_VOXELS * v, src=two_s, tgt=two_t, T=T, mu=mu, M2=M2, n_gt=int(len(gt)),
                    cand_R=R.astype(np.float32), cand_t=t.astype(np.float32), cand_cc=cc,
                    cand_d=pose_rmse(R, t, T, mu, M2).astype(np.float32), shortlist=short.astype(np.int64),
                    negative_only=bool(overlap < NO_OVERLAP))


_TWO = ("coarse_xyz", "coarse_desc", "coarse_normals", "fine_xyz", "fine_desc", "fine_normals")
_ARR = ("T", "mu", "M2", "cand_R", "cand_t", "cand_cc", "cand_d", "shortlist")


def _save_pair(pd: PairData, path: Path) -> None:
    arrays = {f"src_{k}": getattr(pd.src, k) for k in _TWO}
    arrays.update({f"tgt_{k}": getattr(pd.tgt, k) for k in _TWO})
    arrays.update({k: getattr(pd, k) for k in _ARR})
    arrays["meta"] = np.array(json.dumps({"name": pd.name, "kind": pd.kind, "voxel": pd.voxel, "t": pd.t,
                                          "beta": pd.beta, "n_gt": pd.n_gt, "negative_only": pd.negative_only}))
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **arrays)
    tmp.replace(path)


def _load_pair(path: Path, beta_voxels: Optional[float] = None) -> PairData:
    """A cached pair; ``beta_voxels`` re-sets the correctness threshold β (not part of the cache)."""
    from ..model.extractor import TwoLevel

    z = np.load(path, allow_pickle=False)
    meta = json.loads(str(z["meta"]))
    if beta_voxels:
        meta["beta"] = float(beta_voxels) * meta["voxel"]
    meta.setdefault("negative_only", False)
    arrays = {k: z[k] for k in _ARR}
    if meta["negative_only"]:
        arrays["cand_d"] = np.full_like(arrays["cand_d"], WRONG_D_BETAS * meta["beta"])
    return PairData(src=TwoLevel(**{k: z[f"src_{k}"] for k in _TWO}),
                    tgt=TwoLevel(**{k: z[f"tgt_{k}"] for k in _TWO}), **arrays, **meta)


def _vis_path(cache_path: Path) -> Path:
    return cache_path.with_name(cache_path.name[:-len(".npz")] + ".vis.npz")


def save_range_images(pair_path: Path, out: Path) -> bool:
    """Raw range images of a pair file's two clouds from its recorded sensor (False: no sensor)."""
    from .. import visibility

    z = np.load(pair_path, allow_pickle=False)
    sensor = json.loads(str(z["sensor"])) if "sensor" in z.files else {}
    model = visibility.sensor_from_dict(sensor) if sensor else None
    if model is None:
        return False
    src = visibility.RangeImage.build(z["src"], model, window=0)
    tgt = visibility.RangeImage.build(z["tgt"], model, window=0)
    tmp = out.with_name(out.name + ".tmp.npz")
    np.savez(tmp, sensor=np.array(json.dumps(model.to_dict())), src_raw=src.raw.numpy(), tgt_raw=tgt.raw.numpy())
    tmp.replace(out)
    return True


def load_range_images(cache_path: Path, window: int):
    """The PairVisibility (range images only) saved beside a cache file, or None."""
    from .. import visibility

    f = _vis_path(Path(cache_path))
    if not f.exists():
        return None
    z = np.load(f, allow_pickle=False)
    model = visibility.sensor_from_dict(json.loads(str(z["sensor"])))
    return visibility.PairVisibility(target_image=visibility.RangeImage.from_raw(z["tgt_raw"], model, window),
                                     source_points=np.zeros((0, 3)),
                                     source_image=visibility.RangeImage.from_raw(z["src_raw"], model, window))


def _cache_name(path: Path, extractor, voxel) -> str:
    st = path.stat()
    key = json.dumps([CACHE_VERSION, str(path.resolve()), st.st_size, st.st_mtime_ns, extractor.key, voxel])
    return hashlib.sha1(key.encode()).hexdigest()[:20] + ".npz"


def _prepare_worker(args):
    """Process-pool entry: one thread per worker (the pool supplies the parallelism)."""
    path, cache_path, arch_dict, voxel = args
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from ..model.deep_pe import Arch

    try:
        pd = prepare_pair(path, Arch.from_dict(arch_dict).extractor(), voxel)
    except Exception as e:  # noqa: BLE001 - one unusable pair must not stop the run
        return str(path), f"{type(e).__name__}: {e}"
    _save_pair(pd, Path(cache_path))
    return str(path), ""


def list_pairs(d) -> List[Path]:
    d = Path(d)
    if d.is_file():
        return [d]
    if not d.is_dir():
        raise FileNotFoundError(f"{d}: no such pair directory")
    return sorted(p for p in d.rglob("*.npz") if not p.name.endswith(".tmp.npz"))


def prepare_all(paths: Sequence[Path], arch, cache_dir: Path, voxel=None, workers: int = 2,
                progress: bool = True, what: str = "pairs") -> List[Path]:
    """Cache files of the usable pairs (computed where missing, in ``workers`` processes); with a
    visibility model also their range images beside them (cheap, done here).
    """
    cache_dir.mkdir(parents=True, exist_ok=True)
    ext = arch.extractor()
    jobs = [(p, cache_dir / _cache_name(p, ext, voxel)) for p in paths]
    todo = [(str(p), str(c), arch.to_dict(), voxel) for p, c in jobs if not c.exists()]
    if todo:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc=f"preparing {what}", disable=not progress, file=sys.stderr)
        if workers > 1 and len(todo) > 1:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
                for name, err in pool.map(_prepare_worker, todo):
                    _report(name, err)
                    bar.update()
        else:
            for job in todo:
                _report(*_prepare_worker(job))
                bar.update()
        bar.close()
    if getattr(arch, "visibility", False):
        from tqdm import tqdm

        for p, c in tqdm([(p, c) for p, c in jobs if c.exists() and not _vis_path(c).exists()],
                         desc=f"range images of {what}", disable=not progress, file=sys.stderr):
            save_range_images(p, _vis_path(c))
    return [c for _, c in jobs if c.exists()]


def _report(name: str, err: str) -> None:
    if err:
        warnings.warn(f"skipping pair {name}: {err}", stacklevel=2)


# ---------------------------------------------------------------------------------------------------
# Pose sampling
# ---------------------------------------------------------------------------------------------------
_BANDS = ((0.0, 5.0, 0.25), (5.0, 15.0, 0.5), (15.0, 60.0, 1.5))   # (min°, max°, translation σ / β)


def perturb(pd: PairData, rng: np.random.Generator, n: int):
    """``n`` perturbations of the truth (rotations about the overlap centroid + translations), with d(x)."""
    Rg, tg = pd.T[:3, :3], pd.T[:3, 3]
    band = rng.integers(0, len(_BANDS), n)
    R = np.empty((n, 3, 3))
    t = np.empty((n, 3))
    for i, b in enumerate(band):
        lo, hi, sig = _BANDS[b]
        dR = rotation_about(rng.normal(size=3), np.deg2rad(rng.uniform(lo, hi)))
        R[i] = Rg @ dR
        t[i] = Rg @ (pd.mu - dR @ pd.mu) + tg + rng.normal(0.0, sig * pd.beta, 3)
    if pd.negative_only:
        return R, t, np.full(n, WRONG_D_BETAS * pd.beta)
    return R, t, pose_rmse(R, t, pd.T, pd.mu, pd.M2)


def sample_poses(pd: PairData, rng: np.random.Generator, n_pos: int = 10, n_neg: int = 10):
    """(R, t, d, y) of n_pos correct and n_neg incorrect poses of one pair (see the module docstring)."""
    ok = pd.cand_d < pd.beta
    parts_R, parts_t, parts_d = [], [], []
    for want, mask in ((n_pos, ok), (n_neg, ~ok)):
        idx = np.nonzero(mask)[0]
        take = rng.choice(idx, min(len(idx), want // 2), replace=False) if len(idx) else idx
        parts_R.append(pd.cand_R[take].astype(np.float64))
        parts_t.append(pd.cand_t[take].astype(np.float64))
        parts_d.append(pd.cand_d[take].astype(np.float64))
    need = [0 if pd.negative_only else n_pos - len(parts_d[0]), n_neg - len(parts_d[1])]
    extra = [[], []]
    for _ in range(20):
        if need[0] <= 0 and need[1] <= 0:
            break
        R, t, d = perturb(pd, rng, 4 * (n_pos + n_neg))
        for j, sel in enumerate((d < pd.beta, d >= pd.beta)):
            idx = np.nonzero(sel)[0][:max(need[j], 0)]
            extra[j].append((R[idx], t[idx], d[idx]))
            need[j] -= len(idx)
    out_R, out_t, out_d = [], [], []
    for j in range(2):
        out_R += [parts_R[j]] + [e[0] for e in extra[j]]
        out_t += [parts_t[j]] + [e[1] for e in extra[j]]
        out_d += [parts_d[j]] + [e[2] for e in extra[j]]
    R, t, d = np.concatenate(out_R), np.concatenate(out_t), np.concatenate(out_d)
    return R, t, d, (d < pd.beta).astype(np.float32)


# ---------------------------------------------------------------------------------------------------
# Metrics
# ---------------------------------------------------------------------------------------------------
def auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve (Mann–Whitney, ties counted half); NaN when one class is absent."""
    from scipy.stats import rankdata

    labels = np.asarray(labels) > 0.5
    n_pos, n_neg = int(labels.sum()), int((~labels).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    r = rankdata(scores)
    return float((r[labels].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def validation_poses(pd: PairData, index: int):
    """The candidates a val pair is judged on: its CC shortlist, or fixed perturbations without SC2-PCR."""
    if len(pd.shortlist):
        s = pd.shortlist
        return pd.cand_R[s], pd.cand_t[s], pd.cand_d[s], pd.cand_cc[s]
    R, t, d = perturb(pd, np.random.default_rng([12345, index]), 50)
    return R, t, d, None


def evaluate(model, pairs: Sequence[Path], device="cpu", chunk: int = 128, progress: bool = False,
             beta_voxels: float = BETA_VOXELS) -> dict:
    """Validation metrics of a model over cached val pairs (eval mode, no gradients)."""
    import torch
    from tqdm import tqdm

    hits, cc_hits, oracle, n = 0, 0, 0, 0
    rr_hits = 0
    all_p, all_y = [], []
    for i, path in enumerate(tqdm(pairs, desc="validating", disable=not progress, leave=False, file=sys.stderr)):
        pd = _load_pair(path, beta_voxels)
        if model.arch.visibility:
            pd.vis = load_range_images(path, model.arch.vis_window)
        R, t, d, cc = validation_poses(pd, i)
        if len(R) == 0:
            n += 1
            continue
        with torch.no_grad():
            geom = model.geometry(pd.src, pd.tgt, pd.t, model.arch.k, device, vis=pd.vis,
                                  margin=model.arch.vis_margin_factor * pd.voxel)
            p = model.predict(geom, R, t, chunk)
        y = d < pd.beta
        best = int(np.argmax(p))
        hits += bool(y[best])
        th = thresholds_for(pd.kind if pd.kind in PRESETS else "indoor", pd.voxel)
        rr_hits += bool(rre_deg(R[best], pd.T[:3, :3]) < th.rre_deg and rte_m(t[best], pd.T[:3, 3]) < th.rte_m)
        if cc is not None:
            cc_hits += bool(y[int(np.argmax(cc))])
        oracle += bool(y.any())
        n += 1
        all_p.append(p)
        all_y.append(y)
    p = np.concatenate(all_p) if all_p else np.zeros(0)
    y = np.concatenate(all_y) if all_y else np.zeros(0, bool)
    eps = 1e-7
    bce = float(-np.mean(y * np.log(p + eps) + (1 - y) * np.log(1 - p + eps))) if len(p) else float("nan")
    return {"pairs": n, "recall": hits / max(n, 1), "rr": rr_hits / max(n, 1), "cc_recall": cc_hits / max(n, 1),
            "oracle": oracle / max(n, 1), "auc": auc(p, y), "accuracy": float(np.mean((p > 0.5) == y)) if len(p)
            else float("nan"), "bce": bce, "candidates": int(len(p)), "positives": int(y.sum())}


# ---------------------------------------------------------------------------------------------------
# Training loop
# ---------------------------------------------------------------------------------------------------
def lr_at(step: int, total: int, lr: float, lr_min: float, warmup: int) -> float:
    """Linear warm-up, then cosine decay from ``lr`` to ``lr_min`` at ``total`` steps."""
    if step < warmup:
        return lr * (step + 1) / warmup
    frac = min(1.0, (step - warmup) / max(1, total - warmup))
    return lr_min + 0.5 * (lr - lr_min) * (1.0 + math.cos(math.pi * frac))


def _default_cache() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "deep_pe_ros" / "train"


def _better(a: dict, b: Optional[dict]) -> bool:
    if b is None:
        return True
    key = lambda m: (m["recall"], -1.0 if math.isnan(m["auc"]) else m["auc"])  # noqa: E731
    return key(a) > key(b)


def train(data_dir, val_dir, out, epochs: int = 20, resume=None, seed: int = 0, loss: str = "weighted",
          progress: bool = True, ablation: str = "paa", lr: float = 1e-3, lr_min: float = 1e-5,
          n_pos: int = 10, n_neg: int = 10, device: str = "cpu", cache_dir=None, workers: int = 2,
          voxel: Optional[float] = None, threads: Optional[int] = None, max_steps_per_epoch: int = 0,
          geo: bool = True, val_fraction: float = 0.1, arch: Optional[dict] = None,
          beta_voxels: float = BETA_VOXELS, log=None, init=None, vis_dropout: float = 0.2) -> dict:
    """Train Deep-PE; returns {"out", "checkpoint", "history", "best"}. See the module docstring.

    ``val_dir=None`` holds out ``val_fraction`` of the training pairs. ``max_steps_per_epoch`` > 0
    caps an epoch (quick experiments). ``ablation="nn_residual"`` replaces PAA by the nearest
    neighbour's feature residual (paper Tables E/F). ``arch`` overrides other Arch fields (d, k, ...).
    ``beta_voxels``: a pose is correct when d(x) < beta_voxels·voxel (4 → 0.2 m indoor, 1.2 m outdoor).
    ``init``: start from this weights file (fine-tuning; ``arch`` may add e.g. ``visibility``: the new
    inputs start at zero weight, so the first step is the loaded model). ``vis_dropout``: share of
    steps whose pair is shown without range images, so a visibility model still works without a sensor.
    """
    import torch

    from ..model.deep_pe import Arch, DeepPENet, clip_gradients
    from ..model.loss import LOSSES, loss_fn
    from ..model.weights import WeightsError, pack, read_file, save_weights, unpack

    if loss not in LOSSES:
        raise ValueError(f"loss must be one of {', '.join(LOSSES)}, not {loss!r}")
    if threads:
        torch.set_num_threads(int(threads))
    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    out = Path(out)
    ckpt_path = out.with_name(out.name + ".ckpt")
    cache = Path(cache_dir) if cache_dir else _default_cache()
    dev = torch.device(device if device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu"))

    start_epoch, history, best, opt_state = 0, [], None, None
    if resume:
        ck = read_file(resume)
        if ck.get("format") != CKPT_FORMAT:
            raise WeightsError(f"Deep-PE checkpoint {resume}: not a training checkpoint")
        model, _ = unpack(ck["weights"], resume, dev)
        start_epoch, history, best, opt_state = int(ck["epoch"]), list(ck["history"]), ck.get("best"), ck["optimizer"]
        seed = int(ck.get("seed", seed))
        if model.arch.mixer != ablation:
            log(f"resuming {resume}: keeping its mixer {model.arch.mixer!r}")
    elif init:
        from ..model.weights import load_weights

        base, _ = load_weights(init, dev)
        torch.manual_seed(seed)
        model = DeepPENet(Arch.from_dict({**base.arch.to_dict(), **(arch or {})})).to(dev)
        transplant(base, model)
    else:
        torch.manual_seed(seed)
        model = DeepPENet(Arch(**{"mixer": ablation, "geo": geo, **(arch or {})})).to(dev)
    arch = model.arch

    train_paths = list_pairs(data_dir)
    if val_dir:
        val_paths = list_pairs(val_dir)
    else:
        perm = np.random.default_rng(seed).permutation(len(train_paths))
        n_val = max(1, int(round(val_fraction * len(train_paths)))) if len(train_paths) > 1 else 0
        val_paths = [train_paths[i] for i in sorted(perm[:n_val])]
        train_paths = [train_paths[i] for i in sorted(perm[n_val:])]
    if not train_paths:
        raise FileNotFoundError(f"{data_dir}: no .npz pair files")
    t0 = time.perf_counter()
    train_c = prepare_all(train_paths, arch, cache, voxel, workers, progress, "training pairs")
    val_c = prepare_all(val_paths, arch, cache, voxel, workers, progress, "validation pairs")
    log(f"prepared {len(train_c)} training / {len(val_c)} validation pairs in {time.perf_counter() - t0:.0f} s "
        f"(cache {cache})")
    if not train_c:
        raise RuntimeError("no usable training pairs")

    opt = torch.optim.Adam(model.parameters(), lr=lr)
    if opt_state is not None:
        opt.load_state_dict(opt_state)
    steps_per_epoch = len(train_c) if not max_steps_per_epoch else min(len(train_c), max_steps_per_epoch)
    total = max(1, epochs * steps_per_epoch)
    warmup = max(1, min(200, total // 20))
    meta_base = {"data": str(data_dir), "val": str(val_dir) if val_dir else None, "pairs": len(train_c),
                 "val_pairs": len(val_c), "seed": seed, "loss": loss, "lr": lr, "lr_min": lr_min,
                 "epochs": epochs, "n_pos": n_pos, "n_neg": n_neg, "torch": torch.__version__,
                 "beta_voxels": beta_voxels, "tau_voxels": TAU_VOXELS, "init": str(init) if init else None}
    from tqdm import tqdm

    for epoch in range(start_epoch, epochs):
        torch.manual_seed(seed * 1_000_003 + epoch)
        order = np.random.default_rng([seed, epoch]).permutation(len(train_c))[:steps_per_epoch]
        model.train()
        losses, t_ep = [], time.perf_counter()
        bar = tqdm(order, desc=f"epoch {epoch + 1}/{epochs}", disable=not progress, file=sys.stderr)
        for j, pi in enumerate(bar):
            step = epoch * steps_per_epoch + j
            for g in opt.param_groups:
                g["lr"] = lr_at(step, total, lr, lr_min, warmup)
            pd = _load_pair(train_c[pi], beta_voxels)
            rng = np.random.default_rng([seed, epoch, j])
            R, t, d, y = sample_poses(pd, rng, n_pos, n_neg)
            if arch.visibility and rng.random() >= vis_dropout:
                pd.vis = load_range_images(train_c[pi], arch.vis_window)
            geom = model.geometry(pd.src, pd.tgt, pd.t, arch.k, dev, knn="kdtree", vis=pd.vis,
                                  margin=arch.vis_margin_factor * pd.voxel)
            code = model.encode(geom)
            logits = model(geom, code, torch.as_tensor(R, dtype=torch.float32, device=dev),
                           torch.as_tensor(t, dtype=torch.float32, device=dev))
            value = loss_fn(loss, logits, torch.as_tensor(y, device=dev), torch.as_tensor(d, device=dev), pd.beta)
            opt.zero_grad(set_to_none=True)
            value.backward()
            clip_gradients(model, 5.0)
            opt.step()
            losses.append(float(value.detach()))
            if j % 10 == 0:
                bar.set_postfix(loss=f"{np.mean(losses[-50:]):.4f}")
        bar.close()
        train_time = time.perf_counter() - t_ep
        metrics = {"recall": 0.0, "auc": float("nan")}
        if val_c:
            metrics = evaluate(model, val_c, dev, progress=progress, beta_voxels=beta_voxels)
        rec = {"epoch": epoch + 1, "loss": float(np.mean(losses)), "train_s": round(train_time, 1),
               "step_ms": round(1e3 * train_time / max(1, len(order)), 1), **metrics}
        history.append(rec)
        log("epoch {epoch}: loss {loss:.4f}, val recall {recall:.3f} (RRE/RTE {rr:.3f}; CC {cc:.3f}, "
            "oracle {orc:.3f}), AUC {auc:.3f}, acc {acc:.3f}, {ms} ms/step".format(
                epoch=epoch + 1, loss=rec["loss"], recall=metrics.get("recall", float("nan")),
                rr=metrics.get("rr", float("nan")),
                cc=metrics.get("cc_recall", float("nan")), orc=metrics.get("oracle", float("nan")),
                auc=metrics.get("auc", float("nan")), acc=metrics.get("accuracy", float("nan")),
                ms=rec["step_ms"]))
        meta = {**meta_base, "epoch": epoch + 1, "val_metrics": metrics, "created": time.strftime("%Y-%m-%d %H:%M:%S")}
        if _better(metrics, best) or not out.exists():
            best = {**metrics, "epoch": epoch + 1}
            save_weights(out, model, meta)
        ck = {"format": CKPT_FORMAT, "format_version": 1, "epoch": epoch + 1, "seed": seed,
              "weights": pack(model, meta), "optimizer": opt.state_dict(), "history": history, "best": best}
        tmp = ckpt_path.with_name(ckpt_path.name + ".tmp")
        torch.save(json_safe_ckpt(ck), tmp)
        tmp.replace(ckpt_path)
    if not out.exists():     # resumed past the last epoch: still leave a weights file
        save_weights(out, model, {**meta_base, "epoch": start_epoch})
    return {"out": str(out), "checkpoint": str(ckpt_path), "history": history, "best": best}


def transplant(src, dst) -> None:
    """Copy ``src``'s weights into ``dst``; tensors that grew (new input columns) keep zeros there."""
    import torch

    theirs = src.state_dict()
    with torch.no_grad():
        for name, mine in dst.state_dict().items():
            if name not in theirs:
                continue
            w = theirs[name]
            if w.shape == mine.shape:
                mine.copy_(w)
            elif w.dim() == mine.dim() == 2 and w.shape[0] == mine.shape[0] and w.shape[1] < mine.shape[1]:
                mine.zero_()
                mine[:, :w.shape[1]] = w


def json_safe_ckpt(ck: dict) -> dict:
    """History/best dicts as plain JSON types (NaN kept as float) so weights_only loading accepts them."""
    ck = dict(ck)
    ck["history"] = json.loads(json.dumps(ck["history"]))
    ck["best"] = json.loads(json.dumps(ck["best"])) if ck["best"] is not None else None
    return ck


# ---------------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------------
def add_cli(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("train", help="train the Deep-PE pose evaluator on pair files",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="directory of training pair .npz files")
    p.add_argument("--val", default=None, help="directory of validation pairs (default: hold out 10%%)")
    p.add_argument("--out", required=True, help="weights file to write (best epoch); FILE.ckpt = last epoch")
    p.add_argument("--epochs", type=int, default=20)
    p.add_argument("--resume", default=None, metavar="CKPT", help="continue from a FILE.ckpt checkpoint")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--loss", choices=("weighted", "bce"), default="weighted")
    p.add_argument("--ablation", choices=("paa", "nn_residual"), default="paa",
                   help="nn_residual: nearest-neighbour feature residual instead of pose-aware attention")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--device", choices=("cpu", "cuda", "auto"), default="cpu")
    p.add_argument("--cache", default=None, help="cache of prepared pairs (default ~/.cache/deep_pe_ros/tools/train)")
    p.add_argument("--workers", type=int, default=2, help="processes for preparing pairs")
    p.add_argument("--voxel", type=float, default=None, help="override the preset voxel size")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--init", default=None, metavar="WEIGHTS", help="start from these weights (fine-tune)")
    p.add_argument("--visibility", action="store_true",
                   help="add the free-space visibility channel (needs pairs that record their sensor)")
    p.add_argument("--lr-min", type=float, default=1e-5)
    p.add_argument("--beta-voxels", type=float, default=BETA_VOXELS,
                   help="a pose is correct when the GT-correspondence RMSE < this many voxels (4)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run_cli)
    return p


def run_cli(args) -> int:
    res = train(args.data, args.val, args.out, epochs=args.epochs, resume=args.resume, seed=args.seed,
                loss=args.loss, progress=not args.no_progress, ablation=args.ablation, lr=args.lr,
                device=args.device, cache_dir=args.cache, workers=args.workers, voxel=args.voxel,
                threads=args.threads, beta_voxels=args.beta_voxels, init=args.init, lr_min=args.lr_min,
                arch={"visibility": True} if args.visibility else None)
    best = res["best"] or {}
    print(f"wrote {res['out']} (best epoch {best.get('epoch')}, val recall {best.get('recall', float('nan')):.3f})")
    return 0
