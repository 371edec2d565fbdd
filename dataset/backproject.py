"""Depth images to points. Pure functions on numpy arrays."""
from __future__ import annotations

import numpy as np

from rimr.simulator.geometry import transform_points


def depth_to_points(depth: np.ndarray, intrinsics: np.ndarray, sensor_to_world: np.ndarray | None = None,
                    min_depth_m: float = 0.0) -> np.ndarray:
    """Back-project a metric z-depth image [H, W] (0 = no surface) to points [K, 3].

    Pixel (u, v) is sampled at its centre (u + 0.5, v + 0.5). Points are in the sensor frame
    (x right, y down, z forward), or in the world frame when `sensor_to_world` [4, 4] is given.
    """
    depth = np.asarray(depth, np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth must be [H, W], got shape {depth.shape}")
    v, u = np.nonzero(depth > min_depth_m)
    z = depth[v, u]
    k = np.asarray(intrinsics, np.float64)
    x = (u + 0.5 - k[0, 2]) / k[0, 0] * z
    y = (v + 0.5 - k[1, 2]) / k[1, 1] * z
    pts = np.stack([x, y, z], axis=1)  # K 3
    return pts if sensor_to_world is None else transform_points(sensor_to_world, pts)


def points_to_depth(points_sensor: np.ndarray, intrinsics: np.ndarray, height: int, width: int) -> np.ndarray:
    """Project sensor-frame points [K, 3] into a z-buffer depth image [H, W] (nearest point per pixel)."""
    p = np.asarray(points_sensor, np.float64)
    p = p[p[:, 2] > 0]
    k = np.asarray(intrinsics, np.float64)
    u = np.floor(p[:, 0] / p[:, 2] * k[0, 0] + k[0, 2]).astype(np.int64)
    v = np.floor(p[:, 1] / p[:, 2] * k[1, 1] + k[1, 2]).astype(np.int64)
    ok = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    u, v, z = u[ok], v[ok], p[ok, 2]
    depth = np.full((height, width), np.inf)
    np.minimum.at(depth, (v, u), z)
    depth[~np.isfinite(depth)] = 0.0
    return depth.astype(np.float32)
