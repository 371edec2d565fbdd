"""Embree through embreex's own scene API (not trimesh's ray wrapper).

The whole scene is one triangle geometry, so Embree's primID is the global triangle index of
`scene.soup`. embreex releases the GIL inside `run`, so large batches are split over threads.
Embree works in float32: distances are good to ~1e-6 relative.
"""
from __future__ import annotations

import logging
import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from ..errors import RimrError
from ..scene import Scene
from . import RayHits

log = logging.getLogger(__name__)

#: below this many rays a batch runs on the calling thread (thread start-up would dominate)
MIN_RAYS_PER_THREAD = 8192
_FAR = np.float32(1e30)


def default_threads() -> int:
    """Threads per caster: RIMR_RAY_THREADS, else the CPUs this process may use (at most 8)."""
    env = os.environ.get("RIMR_RAY_THREADS")
    if env:
        try:
            return max(1, int(env))
        except ValueError:
            raise RimrError(f"RIMR_RAY_THREADS={env!r} must be an integer") from None
    try:
        return max(1, min(8, len(os.sched_getaffinity(0))))
    except AttributeError:  # not on Linux
        return max(1, min(8, os.cpu_count() or 1))


class EmbreeCaster:
    """Embree scene of one `Scene`; build once, query for every view."""

    name = "embree"

    def __init__(self, scene: Scene, threads: int | None = None) -> None:
        try:
            from embreex import mesh_construction, rtcore_scene
        except ImportError as exc:
            raise RimrError(f"embree backend: embreex is not importable ({exc}); pip install embreex") from None
        self.scene = scene
        self.threads = threads or default_threads()
        tri = scene.soup.triangles
        self._scene = rtcore_scene.EmbreeScene()
        # unshared vertices: [T, 3, 3] keeps primID == soup row, seams and duplicates as they are
        self._mesh = mesh_construction.TriangleMesh(self._scene, np.ascontiguousarray(tri, np.float32))
        self._pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None

    def _run(self, origins, directions, tmax, query: str):
        o = np.ascontiguousarray(origins, np.float32)
        d = np.ascontiguousarray(directions, np.float32)
        n = len(o)
        if tmax is None:
            far = np.full(n, _FAR, np.float32)
        else:
            far = np.ascontiguousarray(np.broadcast_to(np.asarray(tmax, np.float32), (n,)))
        if query == "OCCLUDED":
            def call(a, b):
                return self._scene.run(o[a:b], d[a:b], dists=far[a:b].copy(), query="OCCLUDED")
        else:
            def call(a, b):
                return self._scene.run(o[a:b], d[a:b], dists=far[a:b].copy(), output=1)
        chunks = min(self.threads, max(1, n // MIN_RAYS_PER_THREAD))
        if chunks <= 1 or self._pool is None:
            return [call(0, n)]
        edges = np.linspace(0, n, chunks + 1).astype(int)
        return list(self._pool.map(call, edges[:-1], edges[1:]))

    def intersect(self, origins, directions, tmax=None) -> RayHits:
        parts = self._run(origins, directions, tmax, "INTERSECT")
        prim = np.concatenate([p["primID"] for p in parts]).astype(np.int64)
        geom = np.concatenate([p["geomID"] for p in parts])
        t = np.concatenate([p["tfar"] for p in parts]).astype(np.float64)
        prim = np.where(geom >= 0, prim, -1)
        return RayHits.from_triangles(self.scene, t, prim)

    def occluded(self, origins, directions, tmax) -> np.ndarray:
        parts = self._run(origins, directions, tmax, "OCCLUDED")
        # embreex returns the geometry id of the blocker (or -1) for occlusion queries
        return np.concatenate([np.asarray(p) for p in parts]) != -1


class EmbreeBackend:
    name = "embree"

    def __init__(self, threads: int | None = None) -> None:
        self.threads = threads

    def build(self, scene: Scene) -> EmbreeCaster:
        return EmbreeCaster(scene, self.threads)
