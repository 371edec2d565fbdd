"""Worker processes of a generate run: samples in plan order, from a bounded process pool.

A worker builds the per-sample function once (`factory(config)`, e.g. `sample.make_sample_fn`) and
then simulates the samples it is handed; results come back in the order they were asked for.

Workers die with the parent: on Linux the kernel kills a worker whose parent dies (prctl
PR_SET_PDEATHSIG); everywhere a thread in each worker ends it once its parent is gone. So a
kill -9 of `rimr-sim generate` (what an out-of-memory kill does) leaves no worker computing or
blocked on a pipe, and the multiprocessing resource tracker, whose pipe they held, exits too.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import itertools
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from collections import deque
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable, Iterator

from rimr.simulator.errors import RimrError

from .config import GenerateConfig

SampleFn = Callable[[int], dict]
_WORKER: dict[str, Any] = {}


#: how often a worker looks whether its parent is still there [s]
PARENT_POLL_S = 0.5
_PR_SET_PDEATHSIG = 1


def die_with_parent(parent_pid: int) -> None:
    """End this process when `parent_pid`, its parent, dies (see the module docstring)."""
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):
            pass  # the watcher below still ends us

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    if os.getppid() != parent_pid:  # the parent died before the signal was armed
        os._exit(1)
    threading.Thread(target=watch, name="rimr-parent-watch", daemon=True).start()


def _worker_init(config: GenerateConfig, factory: Callable[[GenerateConfig], SampleFn], parent_pid: int) -> None:
    die_with_parent(parent_pid)
    _WORKER["fn"] = factory(config)


def _worker_run(g: int) -> tuple[int, dict]:
    return g, _WORKER["fn"](g)


def sample_results(config: GenerateConfig, samples: list[int], workers: int,
             factory: Callable[[GenerateConfig], SampleFn]) -> Iterator[tuple[int, dict]]:
    """(g, arrays) for every sample, in order; with workers > 1 from a process pool.

    At most 2 x workers samples are in flight, so finished results never pile up. A worker that dies
    (killed, out of memory) stops the run with a RimrError instead of hanging it; finished shards stay.
    """
    if workers <= 1:
        fn = factory(config)
        for g in samples:
            yield g, fn(g)
        return
    # spawn, not fork: the ray-tracing libraries keep thread pools that do not survive a fork. The
    # workers share the cores, so each runs OpenMP / BLAS on one thread (spawned children inherit
    # the environment, which is restored when the pool is done).
    saved = os.environ.get("OMP_NUM_THREADS")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_worker_init,
                               initargs=(config, factory, os.getpid()))
    window: deque = deque()
    todo = iter(samples)
    try:
        for g in itertools.islice(todo, 2 * workers):
            window.append(pool.submit(_worker_run, g))
        while window:
            try:
                result = window.popleft().result()
            except BrokenProcessPool:
                raise RimrError("generate: a worker process died (killed or out of memory?); finished "
                                "shards are kept, rerun the same command to resume") from None
            nxt = next(todo, None)
            if nxt is not None:
                window.append(pool.submit(_worker_run, nxt))
            yield result
    finally:
        for fut in window:
            fut.cancel()
        pool.shutdown(wait=True, cancel_futures=True)
        if saved is None:
            os.environ.pop("OMP_NUM_THREADS", None)
