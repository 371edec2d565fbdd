"""Corner reflectors of the known-answer tests: a square trihedral with its symmetry axis toward the
radar (at the origin, boresight +x, 1 m up), optionally turned about the vertical, and a 90-degree
dihedral with a vertical crease."""
from __future__ import annotations

import math

import numpy as np

from rimr.simulator.geometry import transform_points
from rimr.simulator.scene.scene import SceneObject, quad_part


def trihedral(dist: float, a: float, yaw_deg: float = 0.0) -> SceneObject:
    """Square trihedral of edge a [m] at (dist, 0, 1), its symmetry axis turned yaw_deg off the
    line of sight."""
    parts = (quad_part("xy", [[0, 0, 0], [a, 0, 0], [a, a, 0], [0, a, 0]], "metal"),
             quad_part("yz", [[0, 0, 0], [0, a, 0], [0, a, a], [0, 0, a]], "metal"),
             quad_part("zx", [[0, 0, 0], [0, 0, a], [a, 0, a], [a, 0, 0]], "metal"))
    u, v = np.ones(3) / math.sqrt(3), np.array([-1.0, 0, 0])
    k = np.cross(u, v)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    rot = np.eye(3) + kx + kx @ kx * ((1 - u @ v) / (k @ k))  # the symmetry axis toward the radar
    if yaw_deg:
        t = math.radians(yaw_deg)
        rot = np.array([[math.cos(t), -math.sin(t), 0], [math.sin(t), math.cos(t), 0], [0, 0, 1]]) @ rot
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[:3, 3] = [dist, 0, 1.0]
    return SceneObject(0, "trihedral", parts, pose)


def dihedral(dist: float, a: float) -> SceneObject:
    """90-degree dihedral of square a x a faces at (dist, 0, 1), crease vertical, faces at 45 degrees
    to the line of sight."""
    h, s = a / 2, a / math.sqrt(2)
    f1 = [[0, 0, -h], [0, 0, h], [-s, s, h], [-s, s, -h]]
    f2 = [[0, 0, -h], [0, 0, h], [-s, -s, h], [-s, -s, -h]]
    pose = np.eye(4)
    pose[:3, 3] = [dist, 0, 1.0]
    return SceneObject(0, "dihedral", (quad_part("f1", f1, "metal"), quad_part("f2", f2, "metal")), pose)


def world_faces(obj: SceneObject) -> list[np.ndarray]:
    """The object's part polygons in world coordinates."""
    return [transform_points(obj.pose, p.vertices) for p in obj.parts]
