"""Deep-PE weights files: format, saving, strict loading, and the shipped defaults.

A weights file is ``torch.save`` of a plain dict, loadable with ``weights_only=True`` (no pickled code):

    {"format": "deep_pe_ros.deep_pe", "format_version": 1,
     "arch": Arch.to_dict(),          # d, heads, k, level sizes, feature kind, mixer, geo, ...
     "state_dict": {name: tensor},
     "meta": {...}}                   # training metadata (JSON-like: data, epochs, val recall, ...)

Anything wrong with a file — missing, unreadable bytes, another format or version, parameters that do
not fit the architecture, non-finite values — raises :class:`WeightsError` with a one-line message
naming the file, because a silently half-loaded evaluator would pick poses at random.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Optional, Tuple

import numpy as np
import torch

from .deep_pe import Arch, DeepPENet

FORMAT = "deep_pe_ros.deep_pe"
FORMAT_VERSION = 1
WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"


class WeightsError(RuntimeError):
    """Deep-PE weights that cannot be used; the message names the file."""


def _plain(obj):
    """JSON-like copy (what ``weights_only`` loading accepts)."""
    return json.loads(json.dumps(obj, default=lambda o: o.item() if hasattr(o, "item") else str(o)))


def pack(model: DeepPENet, meta: Optional[dict] = None) -> dict:
    return {"format": FORMAT, "format_version": FORMAT_VERSION, "arch": model.arch.to_dict(),
            "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
            "meta": _plain(meta or {})}


def save_weights(path, model: DeepPENet, meta: Optional[dict] = None) -> Path:
    """Write atomically (temp file + rename) so a crash never leaves a truncated weights file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(pack(model, meta), tmp)
    tmp.replace(path)
    return path


def _fail(path, why: str):
    raise WeightsError(f"Deep-PE weights {path}: {why}".replace("\n", " "))


def read_file(path) -> dict:
    """The raw dict of a weights (or checkpoint) file, or WeightsError."""
    path = Path(path)
    if not path.is_file():
        _fail(path, "file not found" if not path.exists() else "not a regular file")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any failure to unpickle means the file is unusable
        _fail(path, f"cannot be read ({type(e).__name__}: {str(e).splitlines()[0][:160] if str(e) else ''})")
    if not isinstance(obj, dict):
        _fail(path, f"not a Deep-PE weights file (top level is {type(obj).__name__})")
    return obj


def unpack(obj: dict, path, device="cpu") -> Tuple[DeepPENet, dict]:
    """Model (eval mode, on ``device``) and metadata from a weights dict; strict about everything."""
    if obj.get("format") != FORMAT:
        _fail(path, f"not a Deep-PE weights file (format {obj.get('format')!r}, expected {FORMAT!r})")
    ver = obj.get("format_version")
    if ver != FORMAT_VERSION:
        _fail(path, f"format version {ver!r}, this build reads version {FORMAT_VERSION}")
    try:
        arch = Arch.from_dict(dict(obj["arch"]))
        model = DeepPENet(arch)
    except Exception as e:  # noqa: BLE001
        _fail(path, f"bad architecture ({e})")
    sd = obj.get("state_dict")
    if not isinstance(sd, dict):
        _fail(path, "no state_dict")
    own = model.state_dict()
    missing = sorted(set(own) - set(sd))
    extra = sorted(set(sd) - set(own))
    if missing or extra:
        _fail(path, f"parameters do not match the architecture (missing {missing[:4]}, unexpected {extra[:4]})")
    for k, v in sd.items():
        if not isinstance(v, torch.Tensor) or tuple(v.shape) != tuple(own[k].shape):
            shape = tuple(v.shape) if isinstance(v, torch.Tensor) else type(v).__name__
            _fail(path, f"parameter {k} has shape {shape}, architecture needs {tuple(own[k].shape)}")
        # numpy, not torch.isfinite: 26 tiny parallel torch ops cost ~0.2 s on a busy 2-core box
        if v.is_floating_point() and not np.isfinite(v.detach().cpu().float().numpy()).all():
            _fail(path, f"parameter {k} has non-finite values")
    model.load_state_dict(sd, strict=True)
    model.to(device).eval()
    return model, dict(obj.get("meta") or {})


def load_weights(path, device="cpu") -> Tuple[DeepPENet, dict]:
    return unpack(read_file(path), path, device)


# The network each preset uses. Objects share the indoor network (fine-tuning it on generated object
# scans did not beat it on the real dev set, benchmarks/real_dev) with a trust head of their own
# (deep_pe_indoor.object.trust.json, fitted on generated object scans).
PRESET_WEIGHTS = {"indoor": "deep_pe_indoor.pt", "outdoor": "deep_pe_outdoor.pt", "object": "deep_pe_indoor.pt"}


def default_weights_path(preset: str = "indoor") -> Path:
    """The shipped file for a preset; one that is absent falls back to indoor (with a warning)."""
    path = WEIGHTS_DIR / PRESET_WEIGHTS.get(preset, f"deep_pe_{preset}.pt")
    fallback = WEIGHTS_DIR / "deep_pe_indoor.pt"
    if path != fallback and not path.exists():
        warnings.warn(f"Deep-PE: no {path.name} shipped, using {fallback.name} for preset {preset!r}",
                      stacklevel=2)
        return fallback
    return path


def weights_path_for(config) -> Path:
    """The weights file a Config's Deep-PE loads: its ``weights``, else the preset's shipped file."""
    return Path(config.weights) if getattr(config, "weights", "") else default_weights_path(config.preset)
