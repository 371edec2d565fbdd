"""Embree through embreex's own scene API (not trimesh's ray wrapper).

The whole scene is one triangle geometry, so Embree's primID is the global triangle index of
`scene.soup`. embreex releases the GIL inside `run`, so large batches are split over threads.
Embree traverses in float32; hit distances are recomputed in float64 from the hit triangle's plane.
"""
from __future__ import annotations

import importlib
import logging
import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from ...errors import RimrError
from ...scene.scene import Scene
from . import Backend, Capabilities, RayCaster, RayHits, default_threads

log = logging.getLogger(__name__)

#: below this many rays a batch runs on the calling thread (thread start-up would dominate)
MIN_RAYS_PER_THREAD = 8192
_FAR = np.float32(1e30)


class EmbreeCaster(RayCaster):
    """Embree scene of one `Scene`; build once, query for every view."""

    name = "embree"
    capabilities = Capabilities(prim_queries=True)
    #: the tracer runs blocks of this many rays on its threads (numpy and embreex release the GIL)
    block_rays = 32768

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
        self._pool = None
        self._pool_pid = None

    def _run(self, origins, directions, tmax, query: str):
        o = np.ascontiguousarray(origins, np.float32)
        d = np.ascontiguousarray(directions, np.float32)
        n = len(o)
        # a fresh array: Embree writes hit distances into it
        far = np.full(n, _FAR, np.float32) if tmax is None else \
            np.array(np.broadcast_to(np.asarray(tmax, np.float32), (n,)), np.float32)
        if query == "OCCLUDED":
            def call(a, b):
                return self._scene.run(o[a:b], d[a:b], dists=far[a:b], query="OCCLUDED")
        else:  # primID only: embreex's full output (u, v, Ng, tfar, ...) costs as much as the traversal
            def call(a, b):
                return self._scene.run(o[a:b], d[a:b], dists=far[a:b])
        chunks = min(self.threads, max(1, n // MIN_RAYS_PER_THREAD))
        if chunks <= 1:
            return [call(0, n)]
        if self._pool_pid != os.getpid():  # first use, or a caster inherited through fork()
            self._pool, self._pool_pid = ThreadPoolExecutor(self.threads), os.getpid()
        edges = np.linspace(0, n, chunks + 1).astype(int)
        return list(self._pool.map(call, edges[:-1], edges[1:]))

    def intersect_prim(self, origins32: np.ndarray, directions32: np.ndarray, tmax32: np.ndarray) -> np.ndarray:
        """[N] int32 primID (-1 = miss) of rays given as C-contiguous float32 [N, 3], [N, 3], [N],
        on the calling thread (the tracer's workers call this in parallel). Embree writes the hit
        distances into `tmax32`. A hit is only where the ray meets the triangle's plane in float64
        too: callers recompute the distance from the plane, as `intersect` does."""
        return self._scene.run(origins32, directions32, dists=tmax32)

    def occluded_prim(self, origins32: np.ndarray, directions32: np.ndarray, tmax32: np.ndarray) -> np.ndarray:
        """[N] bool occlusion of float32 rays (as `intersect_prim`), on the calling thread."""
        return self._scene.run(origins32, directions32, dists=tmax32, query="OCCLUDED") != -1

    def intersect(self, origins, directions, tmax=None) -> RayHits:
        prim = np.concatenate(self._run(origins, directions, tmax, "INTERSECT")).astype(np.int64)
        # the distance to the hit triangle's plane, in float64 from the scene's own vertices
        hit = np.nonzero(prim >= 0)[0]
        tri = prim[hit]
        normal = self.scene.soup.normals[tri]
        d = np.asarray(directions, float)[hit]
        dn = np.einsum("ij,ij->i", d, normal)
        t_hit = np.einsum("ij,ij->i", self.scene.soup.triangles[tri, 0] - np.asarray(origins, float)[hit],
                          normal) / np.where(dn == 0, 1.0, dn)
        edge_on = (dn == 0) | ~(t_hit >= 0)  # a ray lying in the triangle's plane: count as a miss
        prim[hit[edge_on]] = -1
        t = np.full(len(prim), np.inf)
        t[hit] = t_hit
        return RayHits(self.scene, t, prim)

    def occluded(self, origins, directions, tmax) -> np.ndarray:
        parts = self._run(origins, directions, tmax, "OCCLUDED")
        # embreex returns the geometry id of the blocker (or -1) for occlusion queries
        return np.concatenate([np.asarray(p) for p in parts]) != -1


class EmbreeBackend(Backend):
    name = "embree"

    def __init__(self, threads: int | None = None) -> None:
        self.threads = threads

    def build(self, scene: Scene) -> EmbreeCaster:
        return EmbreeCaster(scene, self.threads)

    def unavailable_reason(self) -> str | None:
        try:
            importlib.import_module("embreex")
        except ImportError as exc:
            return f"embreex is not importable ({exc}); pip install embreex"
        return None
