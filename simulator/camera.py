"""Ground truth per view: depth image (ray cast), area-uniform samples of the outer surface, box.

The depth camera shares the radar's sensor frame (x right, y down, z forward). Pixel (u, v) is the
ray through its centre (u + 0.5, v + 0.5); the value is the metric z-depth of the first surface, 0
where the ray meets nothing. By default only the scene's target objects are rendered: ground,
walls and clutter are left out entirely (they neither appear nor occlude).

Ground truth is the object's outer surface only. Interior parts (`Part.interior`: seats, a
dashboard) stay in the radar scene but are left out of the depth image and the GT cloud, neither
appearing nor occluding there. Of the other parts, a GT point is a point some ray from outside can
reach: of a fixed set of directions over the sphere, at least one leaves the point without meeting
the object again. So the inside of a closed body (a third-party car's unnamed seats behind its
windows, an inner box) holds no GT point, while what an opening shows does.
"""
from __future__ import annotations

import dataclasses
import math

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


#: directions a GT candidate point tries to reach the outside along (a spherical Fibonacci set)
REACH_DIRECTIONS = 64
#: directions tried per pass: most outer points escape along one of the first ones
_REACH_BATCH = 8
#: how far along a direction a reach ray starts from its surface point [m], so it does not meet the
#: surface it starts on; thinner walls than this count as open
_REACH_OFFSET_M = 1.0e-4
#: rounds of candidate draws before an object with too little outer surface is refused
_MAX_DRAWS = 20


def outer_object(obj: SceneObject) -> SceneObject:
    """The object without its interior parts: what the ground truth describes."""
    parts = tuple(p for p in obj.parts if not p.interior)
    if not parts:
        raise RimrError(f"object {obj.name!r}: every part is an interior part; nothing is left for ground truth")
    return dataclasses.replace(obj, parts=parts) if len(parts) != len(obj.parts) else obj


def depth_caster(scene: Scene, backend: str | None = None, object_ids=None) -> RayCaster:
    """A caster over the objects the depth camera shows (targets by default, interior parts left
    out); build once per sample and reuse it for every view and for `object_points`."""
    ids = scene.target_ids if object_ids is None else tuple(object_ids)
    if not ids:
        raise RimrError(f"scene {scene.name!r}: no target objects to render")
    shown = scene.subset(ids)
    shown = Scene(tuple(outer_object(o) for o in shown.objects), shown.speckle_seed, shown.name)
    return get_backend(backend or "embree").build(shown)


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


def sphere_directions(n: int) -> np.ndarray:
    """[n, 3] unit vectors spread evenly over the sphere (spherical Fibonacci lattice)."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    phi = k * math.pi * (3.0 - math.sqrt(5.0))
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def reachable_from_outside(points: np.ndarray, caster: RayCaster) -> np.ndarray:
    """[K] bool: for each world point, does a ray along one of REACH_DIRECTIONS directions leave it
    without meeting anything the caster holds?"""
    points = np.asarray(points, float)
    reached = np.zeros(len(points), bool)
    directions = sphere_directions(REACH_DIRECTIONS)
    far = 1.0e4  # every object the ground truth describes fits well inside this [m]
    for start in range(0, len(directions), _REACH_BATCH):
        todo = np.nonzero(~reached)[0]
        if not len(todo):
            break
        d = directions[start:start + _REACH_BATCH]
        dirs = np.repeat(d[None], len(todo), axis=0).reshape(-1, 3)
        origins = np.repeat(points[todo], len(d), axis=0) + _REACH_OFFSET_M * dirs
        free = ~caster.occluded(origins, dirs, far)
        reached[todo] = free.reshape(len(todo), len(d)).any(axis=1)
    return reached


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


def object_points(obj: SceneObject, n: int, rng: np.random.Generator, caster: RayCaster | None = None
                  ) -> np.ndarray:
    """GT cloud: float32 [n, 3] world-frame points uniform by area on the object's outer surface.

    Candidates are drawn uniformly by area over the parts that are not interior, and those that no
    ray from outside reaches (`reachable_from_outside`) are dropped, so what is kept is uniform by
    area over the outer surface. `caster`: the sample's `depth_caster` (the object in the world,
    interior parts left out), or None to build one for this object."""
    outer = outer_object(obj)
    caster = caster if caster is not None else depth_caster(Scene((outer,)))
    mesh = object_mesh(outer)
    kept: list[np.ndarray] = []
    have, share = 0, 1.0
    for _ in range(_MAX_DRAWS):
        want = int(math.ceil(1.1 * (n - have) / max(share, 0.05)))
        candidates = sample_surface(mesh, want, rng)
        good = reachable_from_outside(candidates, caster)
        kept.append(candidates[good])
        have += int(good.sum())
        share = max(float(good.mean()), 1e-3)
        if have >= n:
            return np.concatenate(kept)[:n].astype(np.float32)
    raise RimrError(f"object {obj.name!r}: too little of its surface is reachable from outside for {n} ground-truth "
                    f"points ({have} found); is it a closed shell inside another?")


def object_box(obj: SceneObject) -> np.ndarray:
    """float32 [7]: box centre xyz (world), size l w h (object x, y, z), yaw about world z [rad].

    The box is the object-frame axis-aligned bounds (x = length axis), so yaw is the pose's yaw.
    """
    lo, hi = obj.local_bounds_m
    centre = transform_points(obj.pose, (lo + hi) / 2.0)
    yaw = float(np.arctan2(obj.pose[1, 0], obj.pose[0, 0]))
    return np.array([*centre, *(hi - lo), yaw], np.float32)
