"""Benchmark: dataset generation speed, size on disk and memory, and where a sample's time goes.

For each mesh set (the project's cars in assets/cars when present, the third-party cars in
../shared/meshes/cars, read in place) it generates one orientation per mesh at the given quality
(default: default) with 1 and with 2 worker processes, side by side in one run, each case in a
fresh subprocess so peak memory is its own. Reports four-view samples per second, bytes per view on
disk, peak resident memory per worker, and a per-stage breakdown of one sample (scene, ray tracing,
IF synthesis, noise, depth, GT) with the number of paths per view.

    OMP_NUM_THREADS=1 python benchmarks/bench_generate.py [--quality draft] [--orientations 1]

Targets (issue 4): a four-view 2-snapshot car sample <= 0.5 s on 2 cores, <= 150 KB per view,
<= 1.5 GB per worker.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("RIMR_CODE_REVISION", "bench")

REPO = Path(__file__).resolve().parents[1]
MESH_SETS = {"project": REPO / "assets" / "cars", "third-party": REPO.parent / "shared" / "meshes" / "cars"}


def _one_case(meshes: str, workers: int, quality: str, orientations: int) -> dict:
    """Run in a subprocess: generate into a temporary folder and report rate, bytes and memory."""
    from rimr.dataset.generate import build_config, plan_run, run_plan

    config = build_config([meshes], orientations=orientations, quality=quality, test_fraction=0.0,
                          shard_size=1000)
    with tempfile.TemporaryDirectory() as out:
        plan = plan_run(config, out)
        t0 = time.perf_counter()
        run_plan(plan, workers=workers)
        dt = time.perf_counter() - t0
        size = sum(p.stat().st_size for p in Path(out).glob("shard-*.h5"))
    n_views = config.rig.views.count
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    self_kb, child_kb = me.ru_maxrss, kids.ru_maxrss
    cpu = me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime
    return {"samples": config.num_samples, "seconds": dt, "samples_per_s": config.num_samples / dt,
            "cpu_s_per_sample": cpu / config.num_samples,
            "bytes_per_view": size / (config.num_samples * n_views),
            "peak_worker_mb": (child_kb if workers > 1 else self_kb) / 1024.0, "parent_mb": self_kb / 1024.0}


def _breakdown(meshes: str, quality: str) -> dict:
    """CPU time (all threads of this process) of each stage of one sample of every mesh, the pipeline of
    dataset/generate/sample.py stage by stage; CPU time, unlike wall time, does not grow when others share the cores."""
    import numpy as np

    from rimr.simulator import camera
    from rimr.simulator.scene import meshio
    from rimr.simulator.trace.backends import get_backend
    from rimr.dataset.generate.config import build_config, sample_seed
    from rimr.simulator.scene.scenarios import ScenarioConfig, build_scene
    from rimr.simulator.radar.signal import add_thermal_noise, synthesize_if
    from rimr.simulator.trace.tracer import TraceSettings, trace_paths

    config = build_config([meshes], orientations=1, quality=quality, test_fraction=0.0)
    rig, scen, settings = config.rig, ScenarioConfig(**config.scenario), TraceSettings(**config.trace)
    poses = rig.views.poses()
    t = dict.fromkeys(("load", "scene+bvh", "trace", "if", "noise", "depth", "gt"), 0.0)
    paths_per_view = []
    for m, entry in enumerate(config.meshes):
        t0 = time.process_time()
        asset = meshio.load_mesh(entry.path, name=entry.name, **entry.hints)
        t1 = time.process_time()
        scene, _ = build_scene(scen, asset, sample_seed(config.sample_hash, m), rig, orientation=0)
        caster = get_backend("embree").build(scene)
        dcaster = camera.depth_caster(scene, "embree")
        t2 = time.process_time()
        t["load"] += t1 - t0
        t["scene+bvh"] += t2 - t1
        rng = np.random.default_rng(m)
        for v, pose in enumerate(poses):
            a = time.process_time()
            paths = trace_paths(scene, rig, pose, settings, backend=caster)
            b = time.process_time()
            x = synthesize_if(paths, rig)
            c = time.process_time()
            add_thermal_noise(x, rig, rng)
            d = time.process_time()
            camera.render_depth(scene, rig, pose, backend=dcaster)
            e = time.process_time()
            t["trace"] += b - a
            t["if"] += c - b
            t["noise"] += d - c
            t["depth"] += e - d
            paths_per_view.append(len(paths))
        a = time.process_time()
        target = scene.by_id(scene.target_ids[0])
        camera.object_points(target, config.gt_points, rng)
        camera.object_box(target)
        t["gt"] += time.process_time() - a
    n = len(config.meshes)
    return {"per_sample_s": {k: v / n for k, v in t.items()}, "paths_per_view_median": float(np.median(paths_per_view)),
            "paths_per_view_max": int(np.max(paths_per_view)), "meshes": n}


def _run(cmd: list[str]) -> dict:
    out = subprocess.run(cmd, capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"benchmark case failed: {' '.join(cmd)}\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quality", default="default", choices=["draft", "default", "high"])
    ap.add_argument("--orientations", type=int, default=1, help="orientations per mesh in each case")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--case", nargs=2, metavar=("MESHES", "WORKERS"), help=argparse.SUPPRESS)
    ap.add_argument("--breakdown", metavar="MESHES", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.case:
        print(json.dumps(_one_case(args.case[0], int(args.case[1]), args.quality, args.orientations)))
        return
    if args.breakdown:
        print(json.dumps(_breakdown(args.breakdown, args.quality)))
        return
    print(f"quality {args.quality}, {args.orientations} orientation(s) per mesh, rig 3drimr-2snap, scenario cars, "
          f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} (other processes share the cores: "
          "compare CPU-s, and wall times only within one run)")
    for label, folder in MESH_SETS.items():
        if not folder.is_dir():
            print(f"{label}: {folder} not present, skipped")
            continue
        base = [sys.executable, __file__, "--quality", args.quality, "--orientations", str(args.orientations)]
        bd = _run(base + ["--breakdown", str(folder)])
        stages = ", ".join(f"{k} {v:.3f}" for k, v in bd["per_sample_s"].items())
        print(f"{label} cars ({bd['meshes']} meshes): one worker, CPU-s per sample: {stages}; paths per view "
              f"median {bd['paths_per_view_median']:.0f}, max {bd['paths_per_view_max']}")
        rates = {}
        for w in args.workers:
            r = _run(base + ["--case", str(folder), str(w)])
            rates[w] = r["samples_per_s"]
            print(f"  {w} worker(s): {r['samples']} samples in {r['seconds']:.1f} s = {r['samples_per_s']:.3f} "
                  f"samples/s ({1.0 / r['samples_per_s']:.2f} s wall, {r['cpu_s_per_sample']:.2f} CPU-s per "
                  f"four-view sample incl. start-up), "
                  f"{r['bytes_per_view'] / 1024:.1f} KB per view, peak {r['peak_worker_mb']:.0f} MB per worker")
        if 1 in rates and 2 in rates:
            print(f"  speed-up 2 vs 1 workers: {rates[2] / rates[1]:.2f}x")


if __name__ == "__main__":
    main()
