"""Frames and poses. Pure functions on numpy arrays.

World frame: z up, ground at z = 0. Sensor (radar and camera) frame: OpenCV convention, x right,
y down, z forward, so depth = z. Azimuth is positive toward +x, elevation positive upward (-y):
a target at range R, azimuth az, elevation el sits at R (sin az cos el, -sin el, cos az cos el).
"""
from __future__ import annotations

import numpy as np


def spherical_to_sensor(range_m, az_rad, el_rad) -> np.ndarray:
    """(range, azimuth, elevation) -> sensor-frame points [..., 3]."""
    r, az, el = np.broadcast_arrays(np.asarray(range_m, float), np.asarray(az_rad, float),
                                    np.asarray(el_rad, float))
    return np.stack([r * np.sin(az) * np.cos(el), -r * np.sin(el), r * np.cos(az) * np.cos(el)], axis=-1)


def sensor_to_spherical(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sensor-frame points [..., 3] -> (range, azimuth, elevation), radians."""
    p = np.asarray(points, float)
    r = np.linalg.norm(p, axis=-1)
    el = np.arcsin(np.clip(-p[..., 1] / np.maximum(r, 1e-300), -1.0, 1.0))
    az = np.arctan2(p[..., 0], p[..., 2])
    return r, az, el


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Sensor-to-world 4x4 for a sensor at `eye` looking at `target` (OpenCV axes, world z up)."""
    eye = np.asarray(eye, float)
    forward = np.asarray(target, float) - eye
    norm = np.linalg.norm(forward)
    if norm == 0:
        raise ValueError("look_at: eye and target coincide")
    forward /= norm
    up = np.asarray(up, float)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to the up vector")
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, down, forward, eye
    return pose


def transform_points(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 pose to points [..., 3]."""
    pose = np.asarray(pose, float)
    return np.asarray(points, float) @ pose[:3, :3].T + pose[:3, 3]


def invert_pose(pose: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 pose."""
    pose = np.asarray(pose, float)
    inv = np.eye(4)
    inv[:3, :3] = pose[:3, :3].T
    inv[:3, 3] = -pose[:3, :3].T @ pose[:3, 3]
    return inv


def yaw_pose(yaw_rad: float, translation=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Object-to-world pose: rotation about world z by yaw, then translation."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    pose = np.eye(4)
    pose[:2, :2] = [[c, -s], [s, c]]
    pose[:3, 3] = translation
    return pose
