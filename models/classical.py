"""The classical baseline: a depth image made straight from the radar cube, no learning.

Peaks of one magnitude cube [Az, El, R] are detected with `dataset.processing.cfar_points` (CA-CFAR
local maxima, the default, or a fixed threshold some dB below the cube's peak) and projected into the
co-located camera. A detection stands for a whole angle cell of the cube, so it is drawn as the
image rectangle its cell covers (direction cosines u +- du/2, v +- dv/2), at the detection's z-depth,
nearest detection winning (a z-buffer). This is what the paper calls inadequate: the radar's angular
cells are coarse, specular surfaces return nothing, and multipath adds ghosts.
"""
from __future__ import annotations

import numpy as np

from rimr.dataset.processing import azimuth_sines, cfar_points, elevation_sines
from rimr.simulator.radar.rig import Rig


def cell_size_cosines(rig: Rig) -> tuple[float, float]:
    """(du, dv): the direction-cosine width of one azimuth and one elevation cell of the cube (the bins
    are set at the sweep-centre frequency, so they are f0 / fc narrower than 1 / (bins * grid pitch))."""
    return (float(abs(np.diff(azimuth_sines(rig)[:2])[0])), float(abs(np.diff(elevation_sines(rig)[:2])[0])))


def splat_points(points_sensor: np.ndarray, du: float, dv: float, intrinsics: np.ndarray,
                 height: int, width: int) -> np.ndarray:
    """Draw sensor-frame points [K, 3] as their angle cells into a z-depth image [H, W] (0 = none)."""
    depth = np.full((height, width), np.inf)
    p = np.asarray(points_sensor, np.float64)
    p = p[p[:, 2] > 0]
    if len(p):
        k = np.asarray(intrinsics, np.float64)
        r = np.linalg.norm(p, axis=1)
        u, v = p[:, 0] / r, -p[:, 1] / r  # direction cosines of the detections
        corners = []
        for cu, cv in ((u - du / 2, v + dv / 2), (u + du / 2, v - dv / 2)):  # top-left, bottom-right
            w = np.sqrt(np.clip(1.0 - cu * cu - cv * cv, 1e-9, None))
            corners.append((cu / w * k[0, 0] + k[0, 2], -cv / w * k[1, 1] + k[1, 2]))
        (x0, y0), (x1, y1) = corners
        c0 = np.clip(np.floor(np.minimum(x0, x1)), 0, width).astype(int)
        c1 = np.clip(np.ceil(np.maximum(x0, x1)), 0, width).astype(int)
        r0 = np.clip(np.floor(np.minimum(y0, y1)), 0, height).astype(int)
        r1 = np.clip(np.ceil(np.maximum(y0, y1)), 0, height).astype(int)
        for i in range(len(p)):  # z-buffer: the nearest detection wins a pixel
            if c1[i] > c0[i] and r1[i] > r0[i]:
                block = depth[r0[i]:r1[i], c0[i]:c1[i]]
                np.minimum(block, p[i, 2], out=block)
    depth[~np.isfinite(depth)] = 0.0
    return depth.astype(np.float32)


def classical_depth(cube: np.ndarray, rig: Rig, intrinsics: np.ndarray, height: int, width: int, *,
                    method: str = "cfar", threshold_db: float = 20.0, min_range_m: float = 1.0,
                    max_range_m: float | None = None) -> np.ndarray:
    """Depth image [H, W] (float32 metres, 0 = none) from one magnitude cube [Az, El, R].

    method "cfar": CA-CFAR local maxima (processing defaults); "threshold": local maxima within
    `threshold_db` of the cube's peak. Detections outside [min_range_m, max_range_m] are dropped.
    """
    if method not in ("cfar", "threshold"):
        raise KeyError(f"unknown classical method {method!r}; known: cfar, threshold")
    pts, _ = cfar_points(cube, rig, min_range_m=min_range_m,
                         threshold_db=threshold_db if method == "threshold" else None)
    if max_range_m is not None and len(pts):
        pts = pts[np.linalg.norm(pts, axis=1) <= max_range_m]
    du, dv = cell_size_cosines(rig)
    return splat_points(pts, du, dv, intrinsics, height, width)
