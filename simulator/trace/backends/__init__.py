"""Ray-cast backends behind one interface; get_backend() is the one place that chooses.

    caster = get_backend("embree").build(scene)        # once per scene
    hits = caster.intersect(origins, directions)       # any number of times (all views)
    blocked = caster.occluded(origins, directions, tmax)

Backends return the hit distance and the global triangle index into `scene.soup`; the object id,
object-local triangle id and unit normal come from the scene's own triangle table, so every backend
reports them identically.
"""
from __future__ import annotations

import logging
from functools import cached_property
from typing import Protocol

import numpy as np

from ...errors import RimrError
from ...scene.scene import Scene

log = logging.getLogger(__name__)

BACKENDS = ("embree", "mitsuba")


class RayHits:
    """Closest hits of N rays (world frame). Provenance and normals are gathered on first use."""

    def __init__(self, scene: Scene, t: np.ndarray, triangle: np.ndarray) -> None:
        tri = np.asarray(triangle, np.int64)
        self.scene = scene
        self.hit = tri >= 0  #: [N] bool
        self.triangle = tri  #: [N] int64 global triangle index into scene.soup; -1 = miss
        self.t = np.where(self.hit, np.asarray(t, np.float64), np.inf)  #: [N] distance [m]; inf = miss

    @classmethod
    def from_triangles(cls, scene: Scene, t: np.ndarray, triangle: np.ndarray) -> "RayHits":
        return cls(scene, t, triangle)

    def _gather(self, table: np.ndarray, fill) -> np.ndarray:
        out = np.full((len(self.triangle),) + table.shape[1:], fill, table.dtype)
        out[self.hit] = table[self.triangle[self.hit]]
        return out

    @cached_property
    def object_id(self) -> np.ndarray:
        """[N] int32; -1 = miss."""
        return self._gather(self.scene.soup.object_id, -1)

    @cached_property
    def local_triangle(self) -> np.ndarray:
        """[N] int64 triangle index within its object; -1 = miss."""
        return self._gather(self.scene.soup.local_triangle, -1)

    @cached_property
    def normal(self) -> np.ndarray:
        """[N, 3] unit face normal (winding order); 0 where missed."""
        return self._gather(self.scene.soup.normals, 0.0)


class RayCaster(Protocol):
    """A scene's acceleration structure."""

    name: str
    scene: Scene

    def intersect(self, origins: np.ndarray, directions: np.ndarray,
                  tmax: np.ndarray | float | None = None) -> RayHits:
        """Closest hit of rays origins [N, 3] + t directions [N, 3] (unit) with t < tmax."""

    def occluded(self, origins: np.ndarray, directions: np.ndarray, tmax: np.ndarray | float) -> np.ndarray:
        """[N] bool: anything between t = 0 and tmax."""


class Backend(Protocol):
    name: str

    def build(self, scene: Scene) -> RayCaster: ...


def get_backend(name: str = "embree") -> Backend:
    """'embree' (default, CPU), 'mitsuba' (cuda when a GPU works, else llvm) or 'auto' (mitsuba on a
    GPU, embree otherwise). RimrError if the named backend cannot load, KeyError if unknown."""
    name = (name or "embree").lower()
    if name == "auto":
        from . import mitsuba as mitsuba_backend
        if mitsuba_backend.gpu_available():
            return mitsuba_backend.MitsubaBackend()
        name = "embree"
    if name == "embree":
        from .embree import EmbreeBackend
        return EmbreeBackend()
    if name == "mitsuba":
        from .mitsuba import MitsubaBackend
        return MitsubaBackend()
    raise KeyError(f"unknown ray-cast backend {name!r}; backends: {', '.join(BACKENDS)}, auto")


def resolve_caster(scene: Scene, backend: "str | Backend | RayCaster | None") -> RayCaster:
    """A caster for `scene`: reuse one that is built for it, or build from a name / backend."""
    if backend is None or isinstance(backend, str):
        return get_backend(backend or "embree").build(scene)
    if hasattr(backend, "intersect"):
        if getattr(backend, "scene", None) is not scene:
            raise RimrError("the ray caster passed in was built for a different scene")
        return backend
    if hasattr(backend, "build"):
        return backend.build(scene)
    raise RimrError(f"backend must be a name, a backend or a ray caster, got {type(backend).__name__}")
