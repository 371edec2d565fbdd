"""Worker processes of a generate run: samples in plan order, from a bounded process pool.

A worker builds the per-sample function once (`factory(config)`, e.g. `sample.make_sample_fn`) and
then simulates the samples it is handed; results come back in the order they were asked for.
"""
from __future__ import annotations

import itertools
import multiprocessing as mp
import os
from collections import deque
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable, Iterator

from rimr.simulator.errors import RimrError

from .config import GenerateConfig

SampleFn = Callable[[int], dict]
_WORKER: dict[str, Any] = {}


def _worker_init(config: GenerateConfig, factory: Callable[[GenerateConfig], SampleFn]) -> None:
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
                               initargs=(config, factory))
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
