"""Benchmark: fast IF synthesis (finufft, one type-1 NUFFT per antenna) vs the exact direct sum.

Same random near-field multipath paths for both, side by side in one run; single thread for both
(OMP_NUM_THREADS=1, finufft nthreads=1). The direct sum costs exactly the same per antenna (it loops
over antennas), so where it would take minutes it runs on an evenly spaced subset of antennas and its
time is scaled to all antennas; the error is measured on that subset. Also times the radar cube
(numpy and torch) and, with --big, one 1e6-path x 1536-antenna synthesis with its peak memory.

    OMP_NUM_THREADS=1 python benchmarks/bench_signal.py [--big | --big-only] [--quick]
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
from rimr.simulator.paths import PathSet  # noqa: E402
from rimr.simulator.rig import load_rig  # noqa: E402
from rimr.simulator.signal import synthesize_if  # noqa: E402


def random_paths(n: int, seed: int = 0) -> PathSet:
    """Near-field multipath: scattering points 3-7 m out, 1-3 bounces, complex amplitudes."""
    rng = np.random.default_rng(seed)
    first = np.stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(3, 7, n)], axis=1)
    bounces = rng.integers(1, 4, n)
    last = np.where((bounces > 1)[:, None], first + rng.normal(0, 0.7, (n, 3)), first)
    interior = np.where(bounces > 2, rng.uniform(0.5, 4.0, n), 0.0) + np.linalg.norm(last - first, axis=1)
    amp = (rng.normal(size=n) + 1j * rng.normal(size=n)) * 1e-6
    return PathSet(first, last, interior, amp, np.zeros(n), np.arange(n), bounces)


def _timed(fn, repeat: int = 1):
    """(result, best wall time of `repeat` runs [s]); the best run is the least disturbed one."""
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return out, best


def bench_if(cases, direct_antennas: int) -> None:
    print("IF synthesis, fast (finufft) vs direct sum, 1 thread each")
    print(f"{'paths':>8} {'antennas':>8} {'fast s':>9} {'direct s':>10} {'direct on':>9} {'speed-up':>9} "
          f"{'rel L2 err':>11} {'max rel err':>11}")
    for n_paths, rig_name in cases:
        rig = load_rig(rig_name)
        paths = random_paths(n_paths)
        a = rig.num_antennas
        fast, t_fast = _timed(lambda: synthesize_if(paths, rig, dtype=np.complex128, nthreads=1))
        k = min(a, direct_antennas)
        sub = np.unique(np.linspace(0, a - 1, k).round().astype(int))
        direct, t_sub = _timed(lambda: synthesize_if(paths, rig, method="direct", dtype=np.complex128,
                                                     tx_m=rig.tx_positions_m[sub], rx_m=rig.rx_positions_m[sub]))
        t_direct = t_sub * a / len(sub)
        f = fast[sub]
        rel = np.linalg.norm(f - direct) / np.linalg.norm(direct)
        mx = np.abs(f - direct).max() / np.abs(direct).max()
        print(f"{n_paths:>8} {a:>8} {t_fast:>9.3f} {t_direct:>10.2f} {len(sub):>6} ant {t_direct / t_fast:>8.1f}x "
              f"{rel:>11.2e} {mx:>11.2e}", flush=True)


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
    ap.add_argument("--direct-antennas", type=int, default=8,
                    help="antennas the direct sum runs on (its time is scaled to all)")
    args = ap.parse_args()
    if args.big_only:
        bench_big()
        return
    cases = [(10_000, "3drimr-2snap"), (10_000, "3drimr-sar")]
    if not args.quick:
        cases += [(100_000, "3drimr-2snap"), (100_000, "3drimr-sar")]
    bench_if(cases, args.direct_antennas)
    bench_cube()
    if args.big:
        bench_big()


if __name__ == "__main__":
    main()
