"""The paper's L-shaped cardboard box and the lab distractor (a small wheeled robot with a tall flag).

3DRIMR's small object is "a L-shaped box ... 95 cm x 73 cm x 59 cm" (length x width x height); the
paper gives no leg sizes, so `make_lbox` builds an L seen from the side (a full-height block at the
rear, a lower step to the front) with legs about half the length and half the height, both settable.
In the paper's lab "a mobile robot carr[ies] a tall flag and move[s] around in the room to simulate
humans walking around"; `make_flag_robot` draws one such robot, its position is the scenario's job.

Frames as for the cars: x forward, y left, z up, standing on z = 0 [m]; the L-box is centred in x and y,
the robot on its chassis (the flag trails behind it).
"""
from __future__ import annotations

import numpy as np
import trimesh

from ..errors import RimrError
from .loft import prism, revolve_y

#: the paper's L-box bounding box, length x width x height [m]
LBOX_SIZE_M = (0.95, 0.73, 0.59)
#: radar material of the L-box
LBOX_MATERIAL = "cardboard"
#: part-name prefix -> radar material of the flag robot (cloth flag: a light dielectric like board)
FLAG_ROBOT_MATERIALS = {"robot": "metal", "wheel": "rubber", "pole": "metal", "flag": "cardboard"}

_RGBA = {"lbox": (190, 150, 100, 255), "robot": (70, 70, 80, 255), "wheel": (25, 25, 25, 255),
         "pole": (180, 180, 180, 255), "flag": (230, 200, 20, 255)}


def _named(mesh: trimesh.Trimesh, name: str, material: str) -> trimesh.Trimesh:
    mat = trimesh.visual.material.PBRMaterial(name=material, baseColorFactor=list(_RGBA[name.split("_")[0]]))
    mesh = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    mesh.visual = trimesh.visual.TextureVisuals(material=mat)
    return mesh


def lbox_mesh(size_m: tuple[float, float, float] = LBOX_SIZE_M, step_length_frac: float = 0.55,
              step_height_frac: float = 0.5) -> trimesh.Trimesh:
    """The L-box as one closed mesh: an L profile in the x-z plane extruded across y.

    The low step takes the front `step_length_frac` of the length at `step_height_frac` of the
    height; the rest is the full-height block."""
    length, width, height = (float(v) for v in size_m)
    if min(length, width, height) <= 0 or not (0 < step_length_frac < 1 and 0 < step_height_frac < 1):
        raise RimrError(f"L-box: sizes must be > 0 and step fractions in (0, 1), got size {size_m}, "
                        f"step_length_frac {step_length_frac}, step_height_frac {step_height_frac}")
    x0, x1 = -length / 2, length / 2
    xs, zs = x1 - step_length_frac * length, step_height_frac * height
    prof = np.array([(x0, 0.0), (x1, 0.0), (x1, zs), (xs, zs), (xs, height), (x0, height)])  # CCW in x-z
    tris = np.array([(0, 1, 2), (0, 2, 3), (0, 3, 4), (0, 4, 5)])
    solid = prism(prof, tris, width)  # profile (x, z) extruded along the third axis
    v = solid.vertices[:, [0, 2, 1]] - [0.0, width / 2, 0.0]  # (x, z, e) -> (x, e - w/2, z)
    mesh = trimesh.Trimesh(v, solid.faces, process=False)
    if mesh.volume < 0:  # the axis swap mirrors the solid
        mesh.invert()
    return mesh


def make_lbox(size_m: tuple[float, float, float] = LBOX_SIZE_M, step_length_frac: float = 0.55,
              step_height_frac: float = 0.5) -> trimesh.Scene:
    """The L-box as a scene with one part, "lbox" (cardboard)."""
    scene = trimesh.Scene()
    scene.add_geometry(_named(lbox_mesh(size_m, step_length_frac, step_height_frac), "lbox", LBOX_MATERIAL),
                       geom_name="lbox", node_name="lbox")
    scene.metadata["rimr_lbox"] = {"size_m": [float(v) for v in size_m], "step_length_frac": step_length_frac,
                                   "step_height_frac": step_height_frac}
    return scene


def make_flag_robot(rng: np.random.Generator) -> trimesh.Scene:
    """A small four-wheeled robot (~0.4 x 0.3 x 0.25 m) carrying a 1.5-1.8 m pole with a ~0.4 x 0.3 m
    flag near its top, the flag turned by up to 30 degrees about the pole (it flaps). Parts "robot",
    "wheel_fl/fr/rl/rr", "pole", "flag"; materials in `FLAG_ROBOT_MATERIALS`."""
    length, width = rng.uniform(0.38, 0.42), rng.uniform(0.28, 0.32)
    wheel_r, top = rng.uniform(0.05, 0.06), rng.uniform(0.23, 0.26)
    pole_len, flag_w, flag_h = rng.uniform(1.5, 1.8), rng.uniform(0.36, 0.44), rng.uniform(0.27, 0.33)
    flap = np.radians(rng.uniform(-30.0, 30.0))
    parts = {}
    chassis = trimesh.creation.box((length, width, top - wheel_r))
    chassis.apply_translation([0.0, 0.0, wheel_r + (top - wheel_r) / 2])
    parts["robot"] = chassis
    tyre = revolve_y(np.array([(0.0, 0.02), (wheel_r, 0.02), (wheel_r, -0.02), (0.0, -0.02)]), 12)
    for tag, x in (("f", 0.3 * length), ("r", -0.3 * length)):
        for side, y in (("l", width / 2 + 0.02), ("r", -width / 2 - 0.02)):
            parts[f"wheel_{tag}{side}"] = trimesh.Trimesh(tyre.vertices + [x, y, wheel_r], tyre.faces,
                                                          process=False)
    pole_r, pole_x = 0.012, -0.35 * length
    pole = trimesh.creation.cylinder(radius=pole_r, height=pole_len, sections=10)
    pole.apply_translation([pole_x, 0.0, top + pole_len / 2])
    parts["pole"] = pole
    flag = trimesh.creation.box((flag_w, 0.004, flag_h))
    flag.apply_translation([pole_x - pole_r - flag_w / 2, 0.0, top + pole_len - flag_h / 2 - 0.02])
    flag.apply_transform(trimesh.transformations.rotation_matrix(flap, [0, 0, 1], [pole_x, 0.0, 0.0]))
    parts["flag"] = flag
    scene = trimesh.Scene()
    for name, mesh in parts.items():
        material = FLAG_ROBOT_MATERIALS[name.split("_")[0]]
        scene.add_geometry(_named(mesh, name, material), geom_name=name, node_name=name)
    scene.metadata["rimr_flag_robot"] = {"pole_length_m": float(pole_len), "flag_m": [float(flag_w), float(flag_h)]}
    return scene
