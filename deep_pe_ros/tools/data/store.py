"""Pair files: byte-deterministic ``.npz`` writing, and the loaders the benchmark and training use.

``np.savez_compressed`` stamps every zip member with the current time, so the same pair written twice
differs in bytes; here each member gets a fixed date and permissions, which makes a data set reproducible
down to its checksum. The files stay ordinary ``.npz`` archives (``np.load`` reads them, no pickle).
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path
from typing import Iterator, Optional, Union

import numpy as np

_DATE = (1980, 1, 1, 0, 0, 0)
PathLike = Union[str, Path]


def save_npz(path: PathLike, arrays: dict) -> None:
    """Write arrays as a deflated .npz whose bytes depend only on the arrays (sorted keys, fixed dates)."""
    path = Path(path)
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for key in sorted(arrays):
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asanyarray(arrays[key]), allow_pickle=False)
            info = zipfile.ZipInfo(key + ".npy", date_time=_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            info.create_system = 3
            zf.writestr(info, buf.getvalue(), compresslevel=6)


def save_pair(path: PathLike, pair: dict) -> None:
    save_npz(path, {
        "src": np.asarray(pair["src"], dtype=np.float32),
        "tgt": np.asarray(pair["tgt"], dtype=np.float32),
        "T": np.asarray(pair["T"], dtype=np.float64),
        "overlap": np.float64(pair["overlap"]),
        "kind": np.array(pair["kind"]),
        "voxel": np.float64(pair["voxel"]),
        "sensor": np.array(json.dumps(pair["sensor"], sort_keys=True)),
    })


def load_pair(path: PathLike, data: Optional[bytes] = None) -> dict:
    """One pair: src, tgt (float32 (N,3)), T (4x4 src→tgt), overlap, kind, voxel, sensor (dict), name.

    ``data``: the file's bytes, read elsewhere (a benchmark worker on another machine); ``path`` names it.
    """
    path = Path(path)
    if data is None and not path.is_file():
        raise ValueError(f"pair file not found: {path}")
    with np.load(path if data is None else io.BytesIO(data), allow_pickle=False) as z:
        missing = {"src", "tgt", "T"} - set(z.files)
        if missing:
            raise ValueError(f"{path}: not a pair file (missing {', '.join(sorted(missing))})")
        return {
            "src": z["src"].astype(np.float32, copy=False),
            "tgt": z["tgt"].astype(np.float32, copy=False),
            "T": z["T"].astype(np.float64, copy=False),
            "overlap": float(z["overlap"]) if "overlap" in z.files else float("nan"),
            "kind": str(z["kind"]) if "kind" in z.files else "",
            "voxel": float(z["voxel"]) if "voxel" in z.files else float("nan"),
            "sensor": json.loads(str(z["sensor"])) if "sensor" in z.files else {},
            "name": path.stem,
        }


def refuse_real(paths, tool: str) -> None:
    """Exit (SystemExit, one line) when a path lies under a ``real`` folder: fitting scripts take
    generated data only; the real sets are for choosing between variants, never for fitting.
    """
    for d in paths:
        if "real" in Path(d).resolve().as_posix().split("/"):
            raise SystemExit(f"{tool}: {d} looks like real data; fit on generated sets only")


def pair_paths(directory: PathLike, pattern: str = "pair_*.npz") -> list:
    """Pair files of a directory in manifest order (or sorted ``pattern`` matches without a manifest)."""
    directory = Path(directory)
    if not directory.is_dir():
        raise ValueError(f"not a directory: {directory}")
    manifest = directory / "manifest.json"
    if manifest.is_file():
        return [directory / p["file"] for p in json.loads(manifest.read_text())["pairs"]]
    return sorted(directory.glob(pattern))


def iter_pairs(directory: PathLike) -> Iterator[dict]:
    """Pairs of a generated directory in manifest order (or sorted ``pair_*.npz`` without a manifest)."""
    for path in pair_paths(directory):
        yield load_pair(path)
