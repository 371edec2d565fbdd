"""Tracer throughput against raw ray casting of the very same rays, in the same run.

    python benchmarks/bench_tracer.py [--meshes /work/shared/meshes/cars] [--meshes assets/cars]
                                      [--repeats 3] [--quick]

For each mesh (loaded with its folder's sidecar, placed by the `cars` scenario) and view:
1. trace one view with the Embree backend, recording every ray batch the tracer casts;
2. replay exactly those batches through embreex's own `EmbreeScene.run` (float32 arrays ready, same
   thread split) and through Mitsuba's `ray_intersect_preliminary` / `ray_test`;
3. report rays/s of the whole tracer and of the raw casts, and their ratio (target >= 0.7), in
   wall time on the default threads and in CPU time on one thread (robust on a loaded machine).
   The tracer's time includes everything it does besides casting (tube fields, PO integrals,
   refinement, edge terms, compaction), so the ratio is the share of its time spent in Embree.
Then: time of one car view at the default density, and its growth with tube density and bounces.
Times are the best of `--repeats` interleaved runs on whatever machine runs this; compare ratios, not seconds.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

from rimr.simulator.trace.backends import RayCaster, get_backend
from rimr.simulator.trace.backends.mitsuba import mitsuba_unavailable_reason
from rimr.simulator.scene.meshio import list_meshes, load_mesh
from rimr.simulator.radar.rig import load_rig
from rimr.simulator.scene.scenarios import build_scene, load_scenario
from rimr.simulator.trace.tracer import TraceSettings, trace_paths, trace_settings


class Recorder(RayCaster):
    """Wraps a caster, declares what it declares, and keeps every batch it is asked to cast."""

    def __init__(self, caster):
        self.caster, self.scene, self.name = caster, caster.scene, caster.name
        self.capabilities, self.block_rays = caster.capabilities, caster.block_rays
        self.batches: list[tuple[str, np.ndarray, np.ndarray, np.ndarray | None]] = []

    def intersect(self, o, d, tmax=None):
        self.batches.append(("hit", o, d, None if tmax is None else np.broadcast_to(tmax, (len(o),))))
        return self.caster.intersect(o, d, tmax)

    def occluded(self, o, d, tmax):
        self.batches.append(("occ", o, d, np.broadcast_to(tmax, (len(o),))))
        return self.caster.occluded(o, d, tmax)

    # the float32 entry points of a caster with prim_queries (Embree), which the tracer's workers call
    # (Embree writes the hit distances into tmax, so keep a copy); recorded from several threads:
    # list.append is atomic
    def intersect_prim(self, o, d, tmax):
        self.batches.append(("hit", o, d, tmax.copy()))
        return self.caster.intersect_prim(o, d, tmax)

    def occluded_prim(self, o, d, tmax):
        self.batches.append(("occ", o, d, tmax.copy()))
        return self.caster.occluded_prim(o, d, tmax)

    @property
    def rays(self) -> int:
        return sum(len(b[1]) for b in self.batches)


def _best_times(fns, repeats: int, clock=time.perf_counter) -> list[float]:
    """Best-of-`repeats` time (wall by default) of each callable, run interleaved so that load from
    other processes on a shared machine hits all of them alike (the minimum is the least disturbed run)."""
    best = [float("inf")] * len(fns)
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            t0 = clock()
            fn()
            best[i] = min(best[i], clock() - t0)
    return best


@contextlib.contextmanager
def _one_thread():
    """The tracer on the calling thread only (RIMR_RAY_THREADS=1) for the duration."""
    old = os.environ.get("RIMR_RAY_THREADS")
    os.environ["RIMR_RAY_THREADS"] = "1"
    try:
        yield
    finally:
        if old is None:
            del os.environ["RIMR_RAY_THREADS"]
        else:
            os.environ["RIMR_RAY_THREADS"] = old


def _median_time(fn, repeats: int) -> float:
    return _best_times([fn], repeats)[0]


def raw_embree(scene, batches, threads: int, full_output: bool = False):
    """A callable casting the recorded rays through embreex directly, as fast as it goes: all
    closest-hit rays in one float32 array, all shadow rays in another (converted beforehand), each
    cut into equal pieces run by `threads` threads, so little per-call overhead or imbalance counts.

    full_output: closest-hit queries return embreex's distances, normals and ids (output=1) instead
    of the primID alone (what the tracer's backend asks for, computing the distance itself)."""
    from embreex import mesh_construction, rtcore_scene
    es = rtcore_scene.EmbreeScene()
    mesh = mesh_construction.TriangleMesh(es, np.ascontiguousarray(scene.soup.triangles, np.float32))
    prepared = []
    for kind in ("hit", "occ"):
        sel = [b for b in batches if b[0] == kind and len(b[1])]
        if not sel:
            continue
        o = np.ascontiguousarray(np.concatenate([b[1] for b in sel]), np.float32)
        d = np.ascontiguousarray(np.concatenate([b[2] for b in sel]), np.float32)
        t = np.ascontiguousarray(np.concatenate([np.full(len(b[1]), 1e30) if b[3] is None else b[3] for b in sel]),
                                 np.float32)
        # many equal pieces on a pool: one piece per thread would be unbalanced (sky rays are cheap)
        edges = np.linspace(0, len(o), max(1, min(16 * threads, len(o) // 2048)) + 1).astype(int)
        prepared += [(kind, o[a:b], d[a:b], t[a:b]) for a, b in zip(edges[:-1], edges[1:])]
    pool = ThreadPoolExecutor(threads)

    def one(job):
        kind, o, d, t = job
        # the cheapest closest-hit query embreex has (primID only), as the tracer's backend uses
        if kind == "hit":
            if full_output:
                return es.run(o, d, dists=t.copy(), output=1)
            return es.run(o, d, dists=t.copy())
        return es.run(o, d, dists=t.copy(), query="OCCLUDED")

    def run():
        for kind in ("hit", "occ"):
            list(pool.map(one, [job for job in prepared if job[0] == kind]))
    run.keep = (es, mesh, pool)  # keep the Embree scene alive
    return run


def raw_mitsuba(scene, batches):
    """A callable casting the recorded rays through Mitsuba directly: all closest-hit rays in one
    `ray_intersect_preliminary`, all shadow rays in one `ray_test` (rays built beforehand)."""
    caster = get_backend("mitsuba").build(scene)  # only for its Mitsuba scene and ray packing
    mi_scene = caster._scene
    prepared = []
    for kind in ("hit", "occ"):
        sel = [b for b in batches if b[0] == kind and len(b[1])]
        if sel:
            t = np.concatenate([np.full(len(b[1]), 1e30) if b[3] is None else b[3] for b in sel])
            prepared.append((kind, caster._rays(np.concatenate([b[1] for b in sel]),
                                                np.concatenate([b[2] for b in sel]), t)))

    def run():
        for kind, ray in prepared:
            if kind == "hit":
                pi = mi_scene.ray_intersect_preliminary(ray)
                np.array(pi.t), np.array(pi.prim_index)  # force evaluation and the copy back
            else:
                np.array(mi_scene.ray_test(ray))
    return run


def bench_mesh(path: Path, rig, settings: TraceSettings, repeats: int, with_mitsuba: bool) -> dict:
    asset = load_mesh(path)
    scene, _ = build_scene(load_scenario("cars"), asset, seed=1, rig=rig, orientation=7)
    pose = rig.views.poses()[0]
    caster = get_backend("embree").build(scene)
    rec = Recorder(caster)
    trace_paths(scene, rig, pose, settings, backend=rec)
    rays = rec.rays

    def trace():
        return trace_paths(scene, rig, pose, settings, backend=caster)

    t_trace, t_raw, t_full = _best_times([trace, raw_embree(scene, rec.batches, caster.threads),
                                          raw_embree(scene, rec.batches, caster.threads, True)], repeats)
    # CPU seconds on one thread (process time): what other processes on a shared machine do to the
    # wall clock does not count, only what they do to the caches
    with _one_thread():
        c_trace, c_raw = _best_times([trace, raw_embree(scene, rec.batches, 1)], repeats, time.process_time)
    row = {"mesh": f"{path.parent.name}/{path.name}", "triangles": len(scene.soup.triangles), "rays": rays, "paths": len(trace()),
           "trace_s": t_trace, "raw_embree_s": t_raw, "ratio_embree": t_raw / t_trace,
           "raw_full_s": t_full, "ratio_full": t_full / t_trace,
           "cpu_trace_s": c_trace, "cpu_raw_s": c_raw, "ratio_cpu": c_raw / c_trace}
    if with_mitsuba:
        mcaster = get_backend("mitsuba").build(scene)
        trace_paths(scene, rig, pose, settings, backend=mcaster)  # JIT warm-up
        raw = raw_mitsuba(scene, rec.batches)
        raw()
        t_mtrace, t_mraw = _best_times([lambda: trace_paths(scene, rig, pose, settings, backend=mcaster), raw],
                                       repeats)
        row.update(mitsuba_trace_s=t_mtrace, raw_mitsuba_s=t_mraw, ratio_mitsuba=t_mraw / t_mtrace)
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", action="append", type=Path, help="mesh folder (with meshes.toml)")
    ap.add_argument("--rig", default="3drimr-2snap")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--quick", action="store_true", help="one mesh per folder, fewer sweeps")
    args = ap.parse_args(argv)
    folders = args.meshes or [Path("/work/shared/meshes/cars"), Path("assets/cars")]
    rig = load_rig(args.rig)
    reason = mitsuba_unavailable_reason()
    if reason:
        print(f"# Mitsuba skipped: {reason}")
    settings = trace_settings("default")
    print(f"# default settings: step {settings.step_deg} deg, FOV az {settings.az_fov_deg} el "
          f"{settings.el_fov_deg}, max_bounces {settings.max_bounces}; embree threads "
          f"{get_backend('embree').build(_tiny_scene()).threads}")
    print("| mesh | triangles | rays cast | paths | tracer s (Mrays/s) | raw embree s (primID) | raw/tracer | "
          "raw embree s (output=1) | raw/tracer | 1 thread CPU s: tracer / raw | raw/tracer | "
          "tracer (mitsuba) s | raw mitsuba s | raw/tracer |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    first_scene_path = None
    for folder in folders:
        if not folder.is_dir():
            print(f"# {folder}: not found, skipped")
            continue
        meshes = list_meshes(folder)
        for path in meshes[:1] if args.quick else meshes:
            first_scene_path = first_scene_path or path
            r = bench_mesh(path, rig, settings, args.repeats, reason is None)
            m = (f"{r['mitsuba_trace_s']:.3f} | {r['raw_mitsuba_s']:.3f} | {r['ratio_mitsuba']:.2f}"
                 if "ratio_mitsuba" in r else "- | - | -")
            print(f"| {r['mesh']} | {r['triangles']} | {r['rays']} | {r['paths']} | {r['trace_s']:.4f} "
                  f"({r['rays'] / r['trace_s'] / 1e6:.1f}) | {r['raw_embree_s']:.4f} | {r['ratio_embree']:.2f} | "
                  f"{r['raw_full_s']:.4f} | {r['ratio_full']:.2f} | {r['cpu_trace_s']:.4f} / {r['cpu_raw_s']:.4f} | "
                  f"{r['ratio_cpu']:.2f} | {m} |", flush=True)
    if first_scene_path is None:
        return 1
    asset = load_mesh(first_scene_path)
    scene, _ = build_scene(load_scenario("cars"), asset, seed=1, rig=rig, orientation=7)
    caster = get_backend("embree").build(scene)
    pose = rig.views.poses()[0]
    print(f"\n# one view of {first_scene_path.name} (embree): growth with ray density and bounces")
    print("| step deg | tubes/deg^2 | bounces | primary tubes | paths | s/view |")
    print("|---|---|---|---|---|---|")
    steps = (0.5, 0.25) if args.quick else (0.5, 0.25, 0.125)
    for step in steps:
        for bounces in ((1, 3) if args.quick else (1, 2, 3, 4)):
            s = replace(settings, angular_step_deg=step, max_bounces=bounces)
            t = _median_time(lambda: trace_paths(scene, rig, pose, s, backend=caster), args.repeats)
            n = len(trace_paths(scene, rig, pose, s, backend=caster))
            primary = int(round((s.az_fov_deg[1] - s.az_fov_deg[0]) / step)) * int(
                round((s.el_fov_deg[1] - s.el_fov_deg[0]) / step))
            print(f"| {step} | {1 / step ** 2:.0f} | {bounces} | {primary} | {n} | {t:.3f} |", flush=True)
    return 0


def _tiny_scene():
    from rimr.simulator.scene.scene import Scene, SceneObject, box_part
    return Scene((SceneObject(0, "b", (box_part("b", (1, 1, 1), "metal"),)),))


if __name__ == "__main__":
    sys.exit(main())
