"""Ground truth per view: depth image (ray cast), area-uniform surface samples, oriented box.

The depth camera shares the radar's sensor frame (x right, y down, z forward). Pixel (u, v) is the
ray through its centre (u + 0.5, v + 0.5); the value is the metric z-depth of the first surface, 0
where the ray meets nothing. By default only the scene's target objects are rendered: ground,
walls and clutter are left out entirely (they neither appear nor occlude).
"""
from __future__ import annotations

import numpy as np
import trimesh

from .trace.backends import RayCaster, get_backend
from .errors import RimrError
from .geometry import transform_points
from .radar.rig import Rig
from .scene.scene import Scene, SceneObject


def pixel_rays(intrinsics: np.ndarray, height: int, width: int) -> np.ndarray:
    """Sensor-frame rays through pixel centres, [H, W, 3] with z = 1 (not unit length)."""
    k_inv = np.linalg.inv(np.asarray(intrinsics, float))
    v, u = np.meshgrid(np.arange(height) + 0.5, np.arange(width) + 0.5, indexing="ij")
    pix = np.stack([u, v, np.ones_like(u)], axis=-1)  # H W 3
    return pix @ k_inv.T


def depth_caster(scene: Scene, backend: str | None = None, object_ids=None) -> RayCaster:
    """A caster over the objects the depth camera shows (targets by default); build once per sample."""
    ids = scene.target_ids if object_ids is None else tuple(object_ids)
    if not ids:
        raise RimrError(f"scene {scene.name!r}: no target objects to render")
    return get_backend(backend or "embree").build(scene.subset(ids))


def render_depth(scene: Scene, rig: Rig, sensor_to_world: np.ndarray, object_ids=None,
                 backend: "str | RayCaster | None" = None) -> np.ndarray:
    """float32 [H, W] z-depth [m] of the objects `object_ids` (default: targets), 0 = no surface.

    `backend`: a caster from `depth_caster` (reuse it for all views), a backend name, or None. A
    caster over more objects is accepted: pixels whose first hit is another object are 0 there (that
    object occludes).
    """
    ids = scene.target_ids if object_ids is None else tuple(int(i) for i in object_ids)
    caster = backend if isinstance(backend, RayCaster) else depth_caster(scene, backend, ids)
    cam = rig.camera
    rays = pixel_rays(cam.intrinsics, cam.height, cam.width).reshape(-1, 3)  # HW 3, z = 1
    norm = np.linalg.norm(rays, axis=1)
    pose = np.asarray(sensor_to_world, float)
    dirs = (rays / norm[:, None]) @ pose[:3, :3].T
    origins = np.repeat(pose[None, :3, 3], len(dirs), axis=0)
    hits = caster.intersect(origins, dirs)
    ok = hits.hit & np.isin(hits.object_id, ids)
    depth = np.where(ok, hits.t / norm, 0.0)  # t along the unit ray; z = t / |ray with z = 1|
    return depth.reshape(cam.height, cam.width).astype(np.float32)


def object_mesh(obj: SceneObject, world: bool = True) -> trimesh.Trimesh:
    """All parts of an object as one unprocessed mesh (seams kept), world or object frame."""
    offsets = np.cumsum([0] + [len(p.vertices) for p in obj.parts])[:-1]
    verts = np.concatenate([p.vertices for p in obj.parts])
    if world:
        verts = transform_points(obj.pose, verts)
    faces = np.concatenate([p.faces + o for p, o in zip(obj.parts, offsets)])
    return trimesh.Trimesh(verts, faces, process=False)


def sample_surface(mesh: trimesh.Trimesh, n: int, rng: np.random.Generator) -> np.ndarray:
    """[n, 3] points uniform by area on the triangles of `mesh` (open, multi-part meshes are fine)."""
    tri = np.asarray(mesh.vertices, float)[np.asarray(mesh.faces)]  # F 3 3
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    total = area.sum()
    if not total > 0:
        raise RimrError("sample_surface: the mesh has no area")
    face = rng.choice(len(tri), size=n, p=area / total)
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)  # uniform barycentric coordinates on a triangle
    a, b, c = 1.0 - s, s * (1.0 - r2), s * r2
    t = tri[face]
    return a[:, None] * t[:, 0] + b[:, None] * t[:, 1] + c[:, None] * t[:, 2]


def object_points(obj: SceneObject, n: int, rng: np.random.Generator) -> np.ndarray:
    """GT cloud: float32 [n, 3] world-frame points uniform by area on the object's surface."""
    return sample_surface(object_mesh(obj), n, rng).astype(np.float32)


def object_box(obj: SceneObject) -> np.ndarray:
    """float32 [7]: box centre xyz (world), size l w h (object x, y, z), yaw about world z [rad].

    The box is the object-frame axis-aligned bounds (x = length axis), so yaw is the pose's yaw.
    """
    lo, hi = obj.local_bounds_m
    centre = transform_points(obj.pose, (lo + hi) / 2.0)
    yaw = float(np.arctan2(obj.pose[1, 0], obj.pose[0, 0]))
    return np.array([*centre, *(hi - lo), yaw], np.float32)
