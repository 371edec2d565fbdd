"""Running a plan: make the shards still to do, write each one atomically, keep the manifest current.

The manifest is rewritten (atomically) after every shard, so an interrupted run loses at most the
shards in flight, and rerunning the same command skips the finished ones. One lock file per part
refuses a second run on the same part of a folder; it goes when the run ends. A run that fails
before its first shard leaves the folder as it found it (a folder it made is removed).
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from rimr.simulator.errors import RimrError
from rimr.simulator.files import exclusive_lock

from ..shards import is_static, write_shard
from .config import GenerateConfig
from .plan import Plan, generator_info, lock_name, manifest_name, shard_file, write_plan_manifest
from .sample import make_sample_fn
from .workers import SampleFn, sample_results

log = logging.getLogger(__name__)


def shard_attrs(config: GenerateConfig, scene: dict) -> dict[str, Any]:
    attrs = {"rig": config.rig_json, "scene": scene, "generator": generator_info(config)}
    if config.sar_rig_json is not None:
        attrs["rig_sar"] = config.sar_rig_json
    return attrs


def stack_samples(samples: Sequence[dict]) -> dict[str, np.ndarray]:
    """Per-sample dicts (keys without the sample axis) -> shard arrays; static keys (antenna positions,
    intrinsics: `shards.is_static`) are stored once, without a sample axis; "scene" is dropped."""
    out: dict[str, np.ndarray] = {}
    for key in samples[0]:
        if key == "scene":
            continue
        if is_static(key):
            out[key] = np.asarray(samples[0][key])
        else:
            out[key] = np.stack([np.asarray(s[key]) for s in samples])
    return out


def run_plan(plan: Plan, *, workers: int = 1, factory: Callable[[GenerateConfig], SampleFn] | None = None,
             progress: Callable[[int], None] | None = None) -> list[Path]:
    """Make the shards still to do. `factory(config)` returns the per-sample function g -> arrays
    (default: `sample.make_sample_fn`); `progress(n)` is called after each finished sample."""
    factory = factory or make_sample_fn
    if not isinstance(workers, int) or workers < 1:
        raise RimrError(f"generate: --workers must be a positive integer, got {workers!r}")
    created = not plan.out.exists()
    plan.out.mkdir(parents=True, exist_ok=True)
    undone = False
    try:
        with _part_lock(plan):
            try:
                return _run_locked(plan, workers, factory, progress)
            except BaseException:
                if not plan.done:  # nothing to resume from: this part's manifest goes
                    (plan.out / manifest_name(plan.num_shards, plan.shard_index)).unlink(missing_ok=True)
                    undone = True
                raise
    finally:
        if undone and created and not any(plan.out.iterdir()):
            plan.out.rmdir()


def _part_lock(plan: Plan):
    """Refuse a second run on the same part of the same folder (the lock file goes with the run)."""
    return exclusive_lock(plan.out / lock_name(plan.num_shards, plan.shard_index),
                          f"{plan.out}: another generate run is writing this part of the dataset")


def _run_locked(plan: Plan, workers: int, factory: Callable[[GenerateConfig], SampleFn],
                progress: Callable[[int], None] | None) -> list[Path]:
    cfg = plan.config
    # Temporaries of this part (shards and its manifest) left by a killed run. We hold the part's
    # lock, so no live process writes them; other parts may be running and keep theirs.
    names = [shard_file(j) for j in plan.shards] + [manifest_name(plan.num_shards, plan.shard_index)]
    for name in names:
        for stale in plan.out.glob(f"{name}.*.tmp"):
            stale.unlink(missing_ok=True)
    write_plan_manifest(plan)
    todo = plan.todo
    samples = [g for j in todo for g in cfg.shard_range(j)]
    written: list[Path] = []
    if not samples:
        return written
    by_shard = {j: list(cfg.shard_range(j)) for j in todo}
    pending: list[dict] = []
    current = 0
    for g, arrays in sample_results(cfg, samples, workers, factory):
        j = todo[current]
        if g != by_shard[j][len(pending)]:
            raise RuntimeError(f"generation out of order: got sample {g}")
        pending.append(arrays)
        if progress is not None:
            progress(1)
        if len(pending) == len(by_shard[j]):
            path = plan.out / shard_file(j)
            digest = write_shard(path, stack_samples(pending), shard_attrs(cfg, pending[0].get("scene", {})))
            plan.done[j] = {"file": path.name, "index": j, "first_index": by_shard[j][0],
                            "num_samples": len(pending), "sha256": digest}
            write_plan_manifest(plan)
            written.append(path)
            log.info("wrote %s (%d samples)", path, len(pending))
            pending = []
            current += 1
    return written
