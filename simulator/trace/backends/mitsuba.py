"""Mitsuba 3 / Dr.Jit: `cuda_ad_rgb` when a GPU works, else `llvm_ad_rgb` (needs libllvm).

The scene is one Mitsuba mesh, so `prim_index` is the global triangle index of `scene.soup`.
Mitsuba's variant is process-global; it is chosen here and nowhere else.
"""
from __future__ import annotations

import logging
from functools import lru_cache

import numpy as np

from ...errors import RimrError
from ...scene.scene import Scene
from . import Backend, RayCaster, RayHits

log = logging.getLogger(__name__)

GPU_VARIANT = "cuda_ad_rgb"
CPU_VARIANT = "llvm_ad_rgb"


@lru_cache(maxsize=1)
def _import():
    try:
        import drjit as dr
        import mitsuba as mi
    except ImportError as exc:
        raise RimrError(f"mitsuba backend: mitsuba/drjit not importable ({exc}); pip install mitsuba") from None
    return mi, dr


@lru_cache(maxsize=1)
def gpu_available() -> bool:
    """Whether Dr.Jit can use a CUDA device."""
    try:
        _, dr = _import()
        return bool(dr.has_backend(dr.JitBackend.CUDA))
    except (RimrError, AttributeError, RuntimeError):
        return False


@lru_cache(maxsize=1)
def select_variant() -> str:
    """Set and return the Mitsuba variant (cuda when available, llvm otherwise)."""
    mi, _ = _import()
    tried = []
    for variant in ((GPU_VARIANT, CPU_VARIANT) if gpu_available() else (CPU_VARIANT,)):
        try:
            mi.set_variant(variant)
            log.info("mitsuba variant %s", variant)
            return variant
        except (ImportError, AttributeError, RuntimeError, ValueError) as exc:
            tried.append(f"{variant}: {exc}")
    raise RimrError("mitsuba backend: no usable variant (" + "; ".join(tried) +
                    "); the llvm variants need libllvm (e.g. apt install libllvm19)")


def mitsuba_unavailable_reason() -> str | None:
    """None if the Mitsuba backend can run here, else why not (for test skips and messages)."""
    try:
        select_variant()
    except RimrError as exc:
        return str(exc)
    return None


class MitsubaCaster(RayCaster):
    """Mitsuba scene of one `Scene`."""

    name = "mitsuba"
    #: the tracer hands Mitsuba all rays at once (each call is a kernel launch)
    block_rays = 1 << 30

    def __init__(self, scene: Scene) -> None:
        self.variant = select_variant()
        mi, dr = _import()
        self._mi, self._dr = mi, dr
        self.scene = scene
        tri = scene.soup.triangles.astype(np.float32)  # T 3 3
        mesh = mi.Mesh("rimr", vertex_count=3 * len(tri), face_count=len(tri),
                       has_vertex_normals=False, has_vertex_texcoords=False)
        params = mi.traverse(mesh)
        params["vertex_positions"] = mi.Float(tri.reshape(-1))
        params["faces"] = mi.UInt32(np.arange(3 * len(tri), dtype=np.uint32))
        params.update()
        self._scene = mi.load_dict({"type": "scene", "rimr": mesh})

    def _rays(self, origins, directions, tmax):
        mi = self._mi
        o = np.ascontiguousarray(np.asarray(origins, np.float32).T)
        d = np.ascontiguousarray(np.asarray(directions, np.float32).T)
        ray = mi.Ray3f(mi.Point3f(o), mi.Vector3f(d))
        if tmax is not None:
            ray.maxt = mi.Float(np.ascontiguousarray(np.broadcast_to(np.asarray(tmax, np.float32),
                                                                     (o.shape[1],))))
        return ray

    def intersect(self, origins, directions, tmax=None) -> RayHits:
        if len(origins) == 0:
            return RayHits.from_triangles(self.scene, np.zeros(0), np.zeros(0, np.int64))
        pi = self._scene.ray_intersect_preliminary(self._rays(origins, directions, tmax))
        is_valid, t_hit, prim_index = pi.is_valid(), pi.t, pi.prim_index
        self._dr.eval(is_valid, t_hit, prim_index)  # one kernel launch for all three, not three
        valid = np.array(is_valid, bool)
        t = np.array(t_hit, np.float64)
        prim = np.where(valid, np.array(prim_index, np.int64), -1)
        return RayHits.from_triangles(self.scene, t, prim)

    def occluded(self, origins, directions, tmax) -> np.ndarray:
        if len(origins) == 0:
            return np.zeros(0, bool)
        return np.array(self._scene.ray_test(self._rays(origins, directions, tmax)), bool)


class MitsubaBackend(Backend):
    name = "mitsuba"

    def build(self, scene: Scene) -> MitsubaCaster:
        return MitsubaCaster(scene)

    def unavailable_reason(self) -> str | None:
        return mitsuba_unavailable_reason()
