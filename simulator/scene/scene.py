"""The scene: objects (mesh parts + material + pose + id), a ground plane, walls and clutter.

A `Scene` is plain validated data. Backends flatten it once (`Scene.soup`) into world-frame triangle
arrays with a per-triangle object id, object-local triangle id and material index, build their
acceleration structure from that, and are reused for every view of a sample.

Roles: "object" (the target the ground truth describes), "clutter" (distractors), "wall", "ground".
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from ..errors import RimrError
from ..geometry import transform_points
from .materials import Material, get_material
from .meshio import MeshAsset, Part

ROLES = ("object", "clutter", "wall", "ground")


@dataclass(frozen=True)
class SceneObject:
    """Parts in the object frame, placed by `pose` (object-to-world 4x4)."""

    object_id: int
    name: str
    parts: tuple[Part, ...]
    pose: np.ndarray = field(default_factory=lambda: np.eye(4))
    role: str = "object"
    category: str = "generic"

    def __post_init__(self) -> None:
        pose = np.asarray(self.pose, float)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            raise RimrError(f"scene object {self.name!r}: pose must be a finite 4x4 matrix")
        rot = pose[:3, :3]
        if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-6) or np.linalg.det(rot) < 0:
            raise RimrError(f"scene object {self.name!r}: pose rotation is not a proper rotation")
        if self.role not in ROLES:
            raise RimrError(f"scene object {self.name!r}: role {self.role!r} not in {ROLES}")
        if not self.parts:
            raise RimrError(f"scene object {self.name!r}: has no parts")
        if not isinstance(self.object_id, (int, np.integer)) or self.object_id < 0:
            raise RimrError(f"scene object {self.name!r}: object_id must be an integer >= 0")
        object.__setattr__(self, "pose", pose)
        object.__setattr__(self, "parts", tuple(self.parts))

    @classmethod
    def from_asset(cls, asset: MeshAsset, object_id: int, pose: np.ndarray, role: str = "object"
                   ) -> "SceneObject":
        return cls(object_id, asset.name, asset.parts, pose, role, asset.category)

    def world_triangles(self) -> np.ndarray:
        """[F, 3, 3] triangles in the world frame, parts in order."""
        tri = np.concatenate([p.vertices[p.faces] for p in self.parts])
        return transform_points(self.pose, tri)

    @property
    def local_bounds_m(self) -> np.ndarray:
        """[2, 3] axis-aligned box in the object frame."""
        v = np.concatenate([p.vertices for p in self.parts])
        return np.stack([v.min(axis=0), v.max(axis=0)])


def box_part(name: str, size_m, material: str, center_m=(0.0, 0.0, 0.0)) -> Part:
    """An axis-aligned box (12 triangles, outward winding) of `size_m` (x, y, z) around `center_m`."""
    sx, sy, sz = (float(s) / 2 for s in size_m)
    c = np.asarray(center_m, float)
    v = np.array([[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)]) + c
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return Part(name, v, f, material)


def quad_part(name: str, corners_m, material: str) -> Part:
    """A planar quad from 4 corners [4, 3] in order (two triangles)."""
    return Part(name, np.asarray(corners_m, float), np.array([[0, 1, 2], [0, 2, 3]]), material)


def make_ground(object_id: int, material: str = "asphalt", size_m=(20.0, 20.0), center_m=(0.0, 0.0)
                ) -> SceneObject:
    """A finite ground rectangle on z = 0."""
    hx, hy = size_m[0] / 2, size_m[1] / 2
    cx, cy = center_m
    corners = [[cx - hx, cy - hy, 0], [cx + hx, cy - hy, 0], [cx + hx, cy + hy, 0], [cx - hx, cy + hy, 0]]
    return SceneObject(object_id, "ground", (quad_part("ground", corners, material),), role="ground")


def make_wall(object_id: int, start_xy, end_xy, height_m: float, material: str = "drywall",
              thickness_m: float = 0.1, name: str = "wall") -> SceneObject:
    """A vertical slab from `start_xy` to `end_xy` on the ground, `height_m` tall."""
    a, b = np.asarray(start_xy, float), np.asarray(end_xy, float)
    length = float(np.linalg.norm(b - a))
    if length <= 0 or height_m <= 0:
        raise RimrError(f"wall {name!r}: needs a positive length and height")
    yaw = float(np.arctan2(*(b - a)[::-1]))
    mid = (a + b) / 2
    c, s = np.cos(yaw), np.sin(yaw)
    pose = np.eye(4)
    pose[:2, :2] = [[c, -s], [s, c]]
    pose[:3, 3] = [mid[0], mid[1], 0.0]
    part = box_part(name, (length, thickness_m, height_m), material, (0.0, 0.0, height_m / 2))
    return SceneObject(object_id, name, (part,), pose, role="wall")


@dataclass(frozen=True, eq=False)
class TriangleSoup:
    """World-frame triangles of a whole scene, one row per triangle."""

    triangles: np.ndarray  #: [T, 3, 3] float64
    normals: np.ndarray  #: [T, 3] unit face normals (winding order; backends treat faces two-sided)
    areas: np.ndarray  #: [T] m^2
    object_id: np.ndarray  #: [T] int32
    local_triangle: np.ndarray  #: [T] int64, index within its object (parts concatenated)
    material_index: np.ndarray  #: [T] int32 into `materials`
    materials: tuple[Material, ...]


@dataclass(frozen=True)
class Scene:
    """Everything radar rays can hit. `speckle_seed` varies the diffuse phases between samples."""

    objects: tuple[SceneObject, ...]
    speckle_seed: int = 0
    name: str = "scene"

    def __post_init__(self) -> None:
        objs = tuple(self.objects)
        object.__setattr__(self, "objects", objs)
        ids = [o.object_id for o in objs]
        if len(set(ids)) != len(ids):
            raise RimrError(f"scene {self.name!r}: object ids repeat: {sorted(ids)}")
        if not objs:
            raise RimrError(f"scene {self.name!r}: has no objects")

    def by_id(self, object_id: int) -> SceneObject:
        for o in self.objects:
            if o.object_id == object_id:
                return o
        raise KeyError(f"no object with id {object_id}; ids: {[o.object_id for o in self.objects]}")

    def ids(self, *roles: str) -> tuple[int, ...]:
        """Object ids with any of `roles` (all if none given)."""
        return tuple(o.object_id for o in self.objects if not roles or o.role in roles)

    @property
    def target_ids(self) -> tuple[int, ...]:
        return self.ids("object")

    def subset(self, object_ids) -> "Scene":
        keep = set(int(i) for i in object_ids)
        return Scene(tuple(o for o in self.objects if o.object_id in keep), self.speckle_seed,
                     f"{self.name}[{','.join(map(str, sorted(keep)))}]")

    @cached_property
    def soup(self) -> TriangleSoup:
        """Flattened world-frame triangles (computed once per scene)."""
        names = sorted({p.material for o in self.objects for p in o.parts})
        index = {n: i for i, n in enumerate(names)}
        tris, oid, local, mat = [], [], [], []
        for o in self.objects:
            t = o.world_triangles()
            tris.append(t)
            oid.append(np.full(len(t), o.object_id, np.int32))
            local.append(np.arange(len(t), dtype=np.int64))
            mat.append(np.concatenate([np.full(len(p.faces), index[p.material], np.int32) for p in o.parts]))
        tri = np.concatenate(tris)
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        norm = np.linalg.norm(cross, axis=1)
        normals = cross / np.maximum(norm, 1e-300)[:, None]
        return TriangleSoup(tri, normals, 0.5 * norm, np.concatenate(oid), np.concatenate(local),
                            np.concatenate(mat), tuple(get_material(n) for n in names))

    def to_dict(self) -> dict:
        """JSON-able summary (names, roles, ids, materials, poses) for shard metadata."""
        return {"name": self.name, "speckle_seed": self.speckle_seed, "objects": [
            {"id": o.object_id, "name": o.name, "role": o.role, "category": o.category,
             "materials": sorted({p.material for p in o.parts}), "pose": o.pose.tolist(),
             "triangles": int(sum(len(p.faces) for p in o.parts))} for o in self.objects]}
