"""Figures of Stage-2 clouds as in the paper's figure: input | output | ground truth, seen from a 3-D
viewpoint and from the front, left and top (orthographic projections of the object-centred cloud).

Frames: clouds are world frame minus the object centre, world z up. "front" looks along +x (shows y-z),
"left" looks along +y (shows x-z), "top" looks down -z (shows x-y). All panels of one sample share
limits so sizes compare across columns.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from rimr.simulator.files import atomic_file

VIEWS = ("3d", "front", "left", "top")
_AXES = {"front": (1, 2), "left": (0, 2), "top": (0, 1)}
_LABELS = "xyz"
TITLES = ("input", "output", "ground truth")


def _limits(clouds: list[np.ndarray]) -> tuple[np.ndarray, float]:
    allp = np.concatenate([c for c in clouds if len(c)], axis=0)
    lo, hi = np.percentile(allp, 0.5, axis=0), np.percentile(allp, 99.5, axis=0)
    return (lo + hi) / 2, max(float((hi - lo).max()) / 2 * 1.1, 1e-3)


def _figure(rows: list[dict[str, np.ndarray]], titles, point_size: float, dpi: int):
    keys = ("input", "output", "gt")
    nrows = len(rows) * len(VIEWS)
    fig = Figure(figsize=(3 * 2.4, nrows * 2.0), dpi=dpi)
    for s, sample in enumerate(rows):
        clouds = [np.asarray(sample[k], dtype=np.float32).reshape(-1, 3) for k in keys]
        centre, half = _limits(clouds)
        for v, view in enumerate(VIEWS):
            for c, cloud in enumerate(clouds):
                idx = (s * len(VIEWS) + v) * 3 + c + 1
                colour = cloud[:, 2] if len(cloud) else None
                if view == "3d":
                    ax = fig.add_subplot(nrows, 3, idx, projection="3d")
                    ax.scatter(cloud[:, 0], cloud[:, 1], cloud[:, 2], s=point_size, c=colour, cmap="viridis",
                               depthshade=False, linewidths=0)
                    for setter, k in ((ax.set_xlim, 0), (ax.set_ylim, 1), (ax.set_zlim, 2)):
                        setter(centre[k] - half, centre[k] + half)
                    ax.view_init(elev=25, azim=-60)
                    ax.set_box_aspect((1, 1, 1))
                    ax.set_xticks([]), ax.set_yticks([]), ax.set_zticks([])
                else:
                    i, j = _AXES[view]
                    ax = fig.add_subplot(nrows, 3, idx)
                    ax.scatter(cloud[:, i], cloud[:, j], s=point_size, c=colour, cmap="viridis", linewidths=0)
                    ax.set_xlim(centre[i] - half, centre[i] + half)
                    ax.set_ylim(centre[j] - half, centre[j] + half)
                    ax.set_aspect("equal")
                    ax.tick_params(labelsize=5)
                    ax.set_xlabel(f"{_LABELS[i]} (m)", fontsize=6, labelpad=1)
                if s == 0 and v == 0:
                    ax.set_title(titles[c], fontsize=8)
                if c == 0:
                    ax.text2D(-0.15, 0.5, view, transform=ax.transAxes, rotation=90, va="center", fontsize=7) \
                        if view == "3d" else ax.set_ylabel(f"{view}\n{_LABELS[_AXES[view][1]]} (m)", fontsize=6)
    fig.tight_layout(pad=0.3)
    return fig


def render_cloud_rows(rows: list[dict[str, np.ndarray]], titles=TITLES, point_size: float = 1.5,
                      dpi: int = 80) -> np.ndarray:
    """The figure of `plot_cloud_rows` as an RGB uint8 image [H, W, 3]."""
    canvas = FigureCanvasAgg(_figure(rows, titles, point_size, dpi))
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def plot_cloud_rows(rows: list[dict[str, np.ndarray]], path: str | Path, titles=TITLES,
                    point_size: float = 1.5, dpi: int = 80) -> Path:
    """Write a PNG: for each sample (a dict with keys "input", "output", "gt" -> [N, 3] metres), one block of
    four rows (3-D, front, left, top) by three columns (input | output | GT). Returns the path."""
    path = Path(path)
    fig = _figure(rows, titles, point_size, dpi)
    with atomic_file(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    return path
