"""Ray-cast backends behind one interface; get_backend() is the one place that chooses.

    caster = get_backend("embree").build(scene)        # once per scene
    hits = caster.intersect(origins, directions)       # any number of times (all views)
    blocked = caster.occluded(origins, directions, tmax)

Backends return the hit distance and the global triangle index into `scene.soup`; the object id,
object-local triangle id and unit normal come from the scene's own triangle table, so every backend
reports them identically. A caster declares what it can do beyond `intersect` / `occluded` in its
`capabilities`; callers read that declaration instead of probing for methods. The ray threads per
process (`default_threads`) are chosen here too.
"""
from __future__ import annotations

import abc
import logging
import os
from dataclasses import dataclass
from functools import cached_property
from typing import ClassVar

import numpy as np

from ...errors import RimrError
from ...scene.scene import Scene

log = logging.getLogger(__name__)

BACKENDS = ("embree", "mitsuba")
#: most ray threads per process when RIMR_RAY_THREADS does not say
MAX_DEFAULT_THREADS = 8


def default_threads() -> int:
    """Ray threads per process: RIMR_RAY_THREADS, else the CPUs this process may use (at most 8)."""
    env = os.environ.get("RIMR_RAY_THREADS")
    if env:
        try:
            return max(1, int(env))
        except ValueError:
            raise RimrError(f"RIMR_RAY_THREADS={env!r} must be an integer") from None
    try:
        return max(1, min(MAX_DEFAULT_THREADS, len(os.sched_getaffinity(0))))
    except AttributeError:  # not on Linux
        return max(1, min(MAX_DEFAULT_THREADS, os.cpu_count() or 1))


@dataclass(frozen=True)
class Capabilities:
    """What a caster offers beyond `intersect` and `occluded`."""

    #: `intersect_prim` / `occluded_prim`: C-contiguous float32 rays in, primitive ids / occlusion out,
    #: on the calling thread with the GIL released, so the tracer runs them on its own threads
    prim_queries: bool = False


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


class RayCaster(abc.ABC):
    """A scene's acceleration structure (build one with `Backend.build`)."""

    name: ClassVar[str]
    capabilities: ClassVar[Capabilities] = Capabilities()
    #: the tracer hands the caster blocks of at most this many rays per call
    block_rays: ClassVar[int] = 32768
    scene: Scene

    @abc.abstractmethod
    def intersect(self, origins: np.ndarray, directions: np.ndarray,
                  tmax: np.ndarray | float | None = None) -> RayHits:
        """Closest hit of rays origins [N, 3] + t directions [N, 3] (unit) with t < tmax."""

    @abc.abstractmethod
    def occluded(self, origins: np.ndarray, directions: np.ndarray, tmax: np.ndarray | float) -> np.ndarray:
        """[N] bool: anything between t = 0 and tmax."""

    def intersect_prim(self, origins32: np.ndarray, directions32: np.ndarray, tmax32: np.ndarray) -> np.ndarray:
        """[N] int32 primitive id (-1 = miss) of float32 rays; only with `capabilities.prim_queries`."""
        raise NotImplementedError(f"the {self.name} caster has no primitive queries (capabilities.prim_queries)")

    def occluded_prim(self, origins32: np.ndarray, directions32: np.ndarray, tmax32: np.ndarray) -> np.ndarray:
        """[N] bool occlusion of float32 rays; only with `capabilities.prim_queries`."""
        raise NotImplementedError(f"the {self.name} caster has no primitive queries (capabilities.prim_queries)")


class Backend(abc.ABC):
    """A ray-cast library: builds a caster per scene."""

    name: ClassVar[str]

    @abc.abstractmethod
    def build(self, scene: Scene) -> RayCaster: ...

    @abc.abstractmethod
    def unavailable_reason(self) -> str | None:
        """None if this backend can run here, else why not (one line, with the fix)."""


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
    if isinstance(backend, RayCaster):
        if backend.scene is not scene:
            raise RimrError("the ray caster passed in was built for a different scene")
        return backend
    if isinstance(backend, Backend):
        return backend.build(scene)
    raise RimrError(f"backend must be a name, a backend or a ray caster, got {type(backend).__name__}")
