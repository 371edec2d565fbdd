"""Benchmark: fast IF synthesis (finufft, one type-1 NUFFT per antenna) vs the exact direct sum.

The default fast method (compiled per-antenna pre-pass + finufft), the earlier one ("nufft-basic",
numpy passes + finufft) and the direct sum on the same paths, side by side in one run: random
near-field multipath (10k and 100k paths; 48 and 1536 antennas) and one traced car view; single
thread each (OMP_NUM_THREADS=1, nthreads=1), CPU time, so other load on the machine matters less. The direct sum costs exactly the same per antenna (it loops
over antennas), so where it would take minutes it runs on an evenly spaced subset of antennas and its
time is scaled to all antennas; the error is measured on that subset. Also times the radar cube
(numpy and torch) and, with --big, one 1e6-path x 1536-antenna synthesis with its peak memory.

    OMP_NUM_THREADS=1 python benchmarks/bench_signal.py [--big | --big-only] [--quick] [--no-car] [--no-cube]
"""
from __future__ import annotations

import argparse
import os
import resource
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from rimr.dataset import processing as P  # noqa: E402
from rimr.dataset import processing_torch as T  # noqa: E402
from rimr.simulator.radar.paths import PathSet  # noqa: E402
from rimr.simulator.radar.rig import load_rig  # noqa: E402
from rimr.simulator.radar.signal import synthesize_if  # noqa: E402


def random_paths(n: int, seed: int = 0) -> PathSet:
    """Near-field multipath: scattering points 3-7 m out, 1-3 bounces, complex amplitudes."""
    rng = np.random.default_rng(seed)
    first = np.stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(3, 7, n)], axis=1)
    bounces = rng.integers(1, 4, n)
    last = np.where((bounces > 1)[:, None], first + rng.normal(0, 0.7, (n, 3)), first)
    interior = np.where(bounces > 2, rng.uniform(0.5, 4.0, n), 0.0) + np.linalg.norm(last - first, axis=1)
    amp = (rng.normal(size=n) + 1j * rng.normal(size=n)) * 1e-6
    return PathSet(first, last, interior, amp, np.zeros(n), np.arange(n), bounces)


def _timed(fn, repeat: int = 1, clock=time.perf_counter):
    """(result, best time of `repeat` runs [s]) on `clock`: wall time by default; the best run is the
    least disturbed one."""
    best = float("inf")
    for _ in range(repeat):
        t = clock()
        out = fn()
        best = min(best, clock() - t)
    return out, best


def car_view_paths() -> tuple[PathSet, str]:
    """The paths of one traced view of the first project car at default quality, built as
    dataset/generate/sample.py builds them (read-only use of the generator's pieces)."""
    from pathlib import Path

    from rimr.simulator.scene import meshio
    from rimr.simulator.trace.backends import get_backend
    from rimr.dataset.generate.config import build_config, sample_seed
    from rimr.simulator.scene.scenarios import ScenarioConfig, build_scene
    from rimr.simulator.trace.tracer import TraceSettings, trace_paths

    cars = Path(__file__).resolve().parents[1] / "assets" / "cars"
    config = build_config([str(cars)], orientations=1, quality="default", test_fraction=0.0)
    rig, scen, settings = config.rig, ScenarioConfig(**config.scenario), TraceSettings(**config.trace)
    entry = config.meshes[0]
    asset = meshio.load_mesh(entry.path, name=entry.name, **entry.hints)
    scene, _ = build_scene(scen, asset, sample_seed(config.sample_hash, 0), rig, orientation=0)
    caster = get_backend("embree").build(scene)
    pose = rig.views.poses()[0]
    return trace_paths(scene, rig, pose, settings, backend=caster), entry.name


def _cpu_timed(fn, repeat: int):
    """(result, best CPU time of `repeat` runs [s]); CPU time does not grow when others share the cores."""
    return _timed(fn, repeat, clock=time.process_time)


def bench_if(cases, direct_antennas: int, repeat: int) -> None:
    print("IF synthesis: fast (compiled pre-pass + finufft) vs nufft-basic (numpy passes + finufft) vs direct "
          f"sum, 1 thread each, best CPU time of {repeat}; ns = per path per antenna; errors vs the direct sum "
          "on its antennas")
    print(f"{'case':>22} {'paths':>7} {'ant':>5} {'fast s':>7} {'ns':>5} {'basic s':>7} {'ns':>5} {'speed-up':>8} "
          f"{'direct s':>8} {'vs direct':>9} {'fast err':>9} {'basic err':>9}")
    for label, paths, rig_name in cases:
        rig = load_rig(rig_name)
        n_paths, a = len(paths), rig.num_antennas
        synthesize_if(paths, rig, nthreads=1, tx_m=rig.tx_positions_m[:1], rx_m=rig.rx_positions_m[:1])  # compile
        fast, t_fast = _cpu_timed(lambda: synthesize_if(paths, rig, dtype=np.complex128, nthreads=1), repeat)
        basic, t_basic = _cpu_timed(lambda: synthesize_if(paths, rig, method="nufft-basic", dtype=np.complex128,
                                                          nthreads=1), repeat)
        k = min(a, direct_antennas)
        sub = np.unique(np.linspace(0, a - 1, k).round().astype(int))
        direct, t_sub = _cpu_timed(lambda: synthesize_if(paths, rig, method="direct", dtype=np.complex128,
                                                         tx_m=rig.tx_positions_m[sub],
                                                         rx_m=rig.rx_positions_m[sub]), 1)
        t_direct = t_sub * a / len(sub)

        def err(x):
            return np.linalg.norm(x[sub] - direct) / np.linalg.norm(direct)

        ns = 1e9 / (n_paths * a)
        print(f"{label:>22} {n_paths:>7} {a:>5} {t_fast:>7.3f} {t_fast * ns:>5.1f} {t_basic:>7.3f} "
              f"{t_basic * ns:>5.1f} {t_basic / t_fast:>7.2f}x {t_direct:>8.2f} {t_direct / t_fast:>8.0f}x "
              f"{err(fast):>9.1e} {err(basic):>9.1e}", flush=True)


def bench_cube() -> None:
    print("\nradar cube 64 x 64 x 256 from IF [A, 256] (+ Cartesian regrid 64 x 64 x 256), 1 thread, "
          "best of 3")
    torch.set_num_threads(1)
    print(f"{'rig':>14} {'batch':>5} {'numpy cube s':>12} {'torch cube s':>12} {'numpy cart s':>12} "
          f"{'torch cart s':>12}")
    for rig_name, batch in (("3drimr-2snap", 1), ("3drimr-2snap", 8), ("3drimr-sar", 1)):
        rig = load_rig(rig_name)
        rng = np.random.default_rng(0)
        x = (rng.normal(size=(batch, rig.num_antennas, 256)) + 1j * rng.normal(size=(batch, rig.num_antennas, 256))
             ).astype(np.complex64)
        xt = torch.from_numpy(x)
        T.radar_cube(xt[:1], rig)  # warm-up
        cube, t_np = _timed(lambda: P.radar_cube(x, rig), 3)
        cube_t, t_t = _timed(lambda: T.radar_cube(xt, rig), 3)
        _, c_np = _timed(lambda: P.cartesian_cube(cube, rig), 3)
        _, c_t = _timed(lambda: T.cartesian_cube(cube_t, rig), 3)
        print(f"{rig_name:>14} {batch:>5} {t_np:>12.3f} {t_t:>12.3f} {c_np:>12.3f} {c_t:>12.3f}", flush=True)


def bench_big() -> None:
    rig = load_rig("3drimr-sar")
    paths = random_paths(1_000_000, seed=1)
    before = resource.getrusage(resource.RUSAGE_SELF)
    out, t = _timed(lambda: synthesize_if(paths, rig, nthreads=1))
    after = resource.getrusage(resource.RUSAGE_SELF)
    cpu = after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime
    print(f"\n1e6 paths x {rig.num_antennas} antennas (3drimr-sar), fast, 1 thread: {t:.1f} s wall, "
          f"{cpu:.1f} s CPU, output {out.shape} {out.dtype}; peak RSS {after.ru_maxrss / 1024:.0f} MiB "
          f"(before the call {before.ru_maxrss / 1024:.0f} MiB: interpreter, libraries, the path set and "
          "any earlier steps of this run)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--big", action="store_true", help="also run 1e6 paths x 1536 antennas")
    ap.add_argument("--quick", action="store_true", help="10k paths only")
    ap.add_argument("--big-only", action="store_true",
                    help="only the 1e6 x 1536 run, in a fresh process (its peak memory is its own)")
    ap.add_argument("--no-car", action="store_true", help="skip the traced car view")
    ap.add_argument("--no-cube", action="store_true", help="skip the radar cube timings")
    ap.add_argument("--repeat", type=int, default=3, help="runs of each fast method (best one counts)")
    ap.add_argument("--direct-antennas", type=int, default=8,
                    help="antennas the direct sum runs on (its time is scaled to all)")
    args = ap.parse_args()
    if args.big_only:
        bench_big()
        return
    sizes = [10_000] if args.quick else [10_000, 100_000]
    cases = [("random near-field", random_paths(n), rig) for n in sizes for rig in ("3drimr-2snap", "3drimr-sar")]
    if not args.no_car:
        car, name = car_view_paths()
        cases.append((f"car view ({name})", car, "3drimr-2snap"))
    bench_if(cases, args.direct_antennas, args.repeat)
    if not args.no_cube:
        bench_cube()
    if args.big:
        bench_big()


if __name__ == "__main__":
    main()
