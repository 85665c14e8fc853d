"""Pictures of the synthetic worlds for the docs: a room, an aligned fragment pair, an aligned LiDAR pair.

``python -m deep_pe_ros.data.render --out docs/img`` writes room.png, fragment_pair.png, lidar_pair.png.
Matplotlib (Agg) scatter plots only, so it runs headless in CI.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Optional

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .generate import scene_rng, scene_seed  # noqa: E402
from .pairs import IndoorParams, OutdoorParams, indoor_scene_pairs, outdoor_scene_pairs, transform  # noqa: E402
from .primitives import sample_surface  # noqa: E402
from .scenes import make_room  # noqa: E402

ORANGE, BLUE = "#f28e2b", "#4e79a7"


def _equal_3d(ax, pts: np.ndarray) -> None:
    lo, hi = pts.min(0), pts.max(0)
    c, r = 0.5 * (lo + hi), 0.5 * (hi - lo).max()
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(c[2] - r, c[2] + r)
    ax.set_box_aspect((1, 1, 1))


def _thin(pts: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    return pts if len(pts) <= n else pts[rng.choice(len(pts), n, replace=False)]


def render_room(path: Path, seed: int, n: int = 60000) -> Path:
    """The whole room mesh sampled as points, ceiling removed, coloured by height (oblique + top view)."""
    room = make_room(scene_rng("indoor", seed))
    rng = np.random.default_rng(0)
    pts = sample_surface(room.vertices, room.triangles, n, rng)
    pts = pts[pts[:, 2] < room.height - 0.02]
    fig = plt.figure(figsize=(12, 5.5))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    ax.scatter(*pts.T, c=pts[:, 2], s=0.3, cmap="viridis", linewidths=0)
    _equal_3d(ax, pts)
    ax.view_init(elev=45, azim=-60)
    ax.set_title(f"{room.shape}-shaped room, seed {seed} (ceiling hidden)")
    ax2 = fig.add_subplot(1, 2, 2)
    o = np.argsort(pts[:, 2])
    ax2.scatter(pts[o, 0], pts[o, 1], c=pts[o, 2], s=0.3, cmap="viridis", linewidths=0)
    ax2.set_aspect("equal")
    ax2.set_title("top view (colour = height)")
    ax2.set_xlabel("x [m]")
    ax2.set_ylabel("y [m]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def render_pair(path: Path, pair: dict, title: str, n: int = 40000, top_axes: tuple = (0, 1),
                side_axes: Optional[tuple] = None) -> Path:
    """Source (orange) mapped by T onto the target (blue): a 3-D view and an orthographic projection."""
    rng = np.random.default_rng(0)
    src = transform(pair["T"], _thin(pair["src"].astype(np.float64), n, rng))
    tgt = _thin(pair["tgt"].astype(np.float64), n, rng)
    fig = plt.figure(figsize=(12, 5.5))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    ax.scatter(*tgt.T, c=BLUE, s=0.2, linewidths=0, alpha=0.6)
    ax.scatter(*src.T, c=ORANGE, s=0.2, linewidths=0, alpha=0.6)
    _equal_3d(ax, np.concatenate([src, tgt]))
    if pair["kind"] == "indoor":  # optical frame: look from behind the camera, y down
        ax.view_init(elev=-60, azim=-90)
    else:
        ax.view_init(elev=35, azim=-120)
    ax.set_title(f"{title}: source (orange) by T onto target (blue), overlap {pair['overlap']:.0%}")
    ax2 = fig.add_subplot(1, 2, 2)
    a, b = top_axes
    ax2.scatter(tgt[:, a], tgt[:, b], c=BLUE, s=0.2, linewidths=0, alpha=0.5)
    ax2.scatter(src[:, a], src[:, b], c=ORANGE, s=0.2, linewidths=0, alpha=0.5)
    ax2.set_aspect("equal")
    names = "xyz"
    ax2.set_xlabel(f"{names[a]} [m]")
    ax2.set_ylabel(f"{names[b]} [m]")
    ax2.set_title("projection in the target frame")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def render_all(out: Path, seed: int = 0) -> list:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    s_in = scene_seed("test", seed, 0)
    paths = [render_room(out / "room.png", s_in)]
    pairs = indoor_scene_pairs(s_in, scene_rng("indoor", s_in), 0.3, 0.7, IndoorParams(), 1)
    if pairs:
        p = pairs[0]
        paths.append(render_pair(out / "fragment_pair.png", p, "indoor fragments", top_axes=(0, 2)))
    s_out = scene_seed("test", seed, 0)
    pairs = outdoor_scene_pairs(s_out, scene_rng("outdoor", s_out), 0.1, 1.0, "any", OutdoorParams(), 1)
    if pairs:
        paths.append(render_pair(out / "lidar_pair.png", pairs[0], "LiDAR scans", n=60000))
    return paths


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m deep_pe_ros.data.render", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs/img", help="output directory (default docs/img)")
    ap.add_argument("--seed", type=int, default=0, help="test-split seed offset of the scenes shown")
    args = ap.parse_args(argv)
    for p in render_all(Path(args.out), args.seed):
        print(p)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
