"""Dataset generation: the sample plan, sharding, worker processes, resume and determinism.

The plan is a fixed list of samples: orientation-major over the meshes, so global sample g is
orientation `g // M` of mesh `g % M` (every shard mixes the models). Shard j holds samples
[j * shard_size, (j + 1) * shard_size). A run with `num_shards=K, shard_index=I` makes the shards
j with j % K == I and writes `manifest.part-I-of-K.json`; `merge_datasets` joins the parts.

Every sample's seed is a hash of (config hash, g), and every random draw inside a sample comes from
that seed, so the bytes of a shard depend on the configuration only: not on the worker count, the
shard split, or what ran before. Shards are written under a temporary name and renamed; the manifest
is rewritten (atomically) after every shard, so an interrupted run loses at most the shards in flight,
and rerunning the same command skips the finished ones. A folder made with another configuration is
refused.
"""

import contextlib
import fcntl
import itertools
import json
import logging
import multiprocessing as mp
import os
import shutil
import subprocess
from collections import deque
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np

from .errors import RimrError
from .generate_config import (  # noqa: F401 - re-exported: the generation API in one place
    DEFAULT_ORIENTATIONS, QUALITIES, SPLIT_PRESETS, GenerateConfig, MeshEntry, build_config, resolve_meshes,
    sample_seed, split_orientations)

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------------
def _code_revision() -> str:
    env = os.environ.get("RIMR_CODE_REVISION")
    if env:
        return env
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True,
                             text=True, timeout=5)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _package_version() -> str:
    try:
        from importlib.metadata import version
        return version("rimr")
    except Exception:  # noqa: BLE001 - not installed as a distribution
        return "unknown"


def manifest_name(num_shards: int, shard_index: int) -> str:
    return "manifest.json" if num_shards == 1 else f"manifest.part-{shard_index}-of-{num_shards}.json"


def shard_file(j: int) -> str:
    return f"shard-{j:05d}.h5"


@dataclass
class Plan:
    """What one run will make: the shards of this part and which of them are already done."""

    config: GenerateConfig
    out: Path
    num_shards: int
    shard_index: int
    shards: list[int]
    done: dict[int, dict]

    @property
    def todo(self) -> list[int]:
        return [j for j in self.shards if j not in self.done]

    @property
    def samples_todo(self) -> int:
        return sum(len(self.config.shard_range(j)) for j in self.todo)


def _shard_generator(path: Path) -> dict:
    """The `generator` attribute of a shard (config hash, package version, code revision), or {}."""
    import h5py
    try:
        with h5py.File(path, "r") as f:
            return dict(json.loads(f.attrs["generator"]))
    except (OSError, KeyError, ValueError, TypeError):
        return {}


def _shard_config_hash(path: Path) -> str | None:
    return _shard_generator(path).get("config_hash")


def older_shards(plan: Plan) -> dict[str, list[int]]:
    """Kept shards written by another code revision than this one: {revision: [shard index]}.

    Their config is this run's (plan_run checks the hash), but a code change since may have changed
    what that config gives, so a resumed dataset can mix revisions; the caller should say so."""
    here, out = _code_revision(), {}
    for j, entry in sorted(plan.done.items()):
        rev = _shard_generator(plan.out / entry["file"]).get("revision", "unknown")
        if rev != here:
            out.setdefault(rev, []).append(j)
    return out


def plan_run(config: GenerateConfig, out: str | Path, *, num_shards: int = 1, shard_index: int = 0) -> Plan:
    """Check the output folder against the config and find the shards still to make.

    A folder whose manifest has another config hash is refused. Finished shards listed in the
    manifest are kept when their sha256 matches; a shard file that exists but is not listed (a crash
    between rename and manifest update) is adopted when its own config hash matches.
    """
    from rimr.dataset.shards import sha256_file

    out = Path(out)
    if not isinstance(num_shards, int) or num_shards < 1:
        raise RimrError(f"generate: --num-shards must be a positive integer, got {num_shards!r}")
    if not isinstance(shard_index, int) or not 0 <= shard_index < num_shards:
        raise RimrError(f"generate: --shard-index must be in 0..{num_shards - 1}, got {shard_index!r}")
    if out.exists() and not out.is_dir():
        raise RimrError(f"{out}: output exists and is not a folder")
    chash = config.config_hash
    shards = [j for j in range(config.num_shards) if j % num_shards == shard_index]
    done: dict[int, dict] = {}
    manifests = sorted(out.glob("manifest*.json")) if out.is_dir() else []
    for mpath in manifests:
        try:
            data = json.loads(mpath.read_text())
        except (OSError, json.JSONDecodeError):
            raise RimrError(f"{mpath}: unreadable manifest; move it away or choose another --out") from None
        if data.get("config_hash") != chash:
            raise RimrError(f"{out}: holds a dataset made with another configuration (config hash "
                            f"{str(data.get('config_hash'))[:12]}, this run {chash[:12]}); use another "
                            "--out or delete the folder")
        if mpath.name != manifest_name(num_shards, shard_index):
            continue
        for entry in data.get("shards", []):
            j = int(entry["index"])
            path = out / entry["file"]
            if j in shards and path.is_file() and sha256_file(path) == entry["sha256"]:
                done[j] = entry
    for j in shards:
        path = out / shard_file(j)
        if j not in done and path.is_file():
            if _shard_config_hash(path) != chash:
                raise RimrError(f"{path}: shard from another configuration; use another --out or delete it")
            done[j] = {"file": path.name, "index": j, "first_index": config.shard_range(j).start,
                       "num_samples": len(config.shard_range(j)), "sha256": sha256_file(path)}
    return Plan(config, out, num_shards, shard_index, shards, done)


def _write_plan_manifest(plan: Plan) -> None:
    from rimr.dataset.shards import write_manifest

    cfg = plan.config
    entries = [plan.done[j] for j in sorted(plan.done)]
    write_manifest(plan.out, entries, config_hash=cfg.config_hash, split=cfg.split_labels(),
                   name=manifest_name(plan.num_shards, plan.shard_index),
                   extra={"expected_shards": plan.shards, "total_shards": cfg.num_shards,
                          "total_samples": cfg.num_samples, "part": [plan.shard_index, plan.num_shards],
                          "config": cfg.to_dict(), "generator": generator_info(cfg)})


def generator_info(cfg: GenerateConfig) -> dict[str, Any]:
    return {"package": "rimr", "version": _package_version(), "revision": _code_revision(),
            "config_hash": cfg.config_hash}


# ---------------------------------------------------------------------------------------------
SampleFn = Callable[[int], dict]
_WORKER: dict[str, Any] = {}


def _worker_init(config: GenerateConfig, factory: Callable[[GenerateConfig], SampleFn]) -> None:
    _WORKER["fn"] = factory(config)


def _worker_run(g: int) -> tuple[int, dict]:
    return g, _WORKER["fn"](g)


def _results(config: GenerateConfig, samples: list[int], workers: int,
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


def shard_attrs(config: GenerateConfig, scene: dict) -> dict[str, Any]:
    attrs = {"rig": config.rig_json, "scene": scene, "generator": generator_info(config)}
    if config.sar_rig_json is not None:
        attrs["rig_sar"] = config.sar_rig_json
    return attrs


def stack_samples(samples: Sequence[dict]) -> dict[str, np.ndarray]:
    """Per-sample dicts (keys without the sample axis) -> shard arrays; "static/..." keys are
    stored once under their name without the prefix, "scene" is dropped."""
    from rimr.dataset.shards import is_static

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
    if factory is None:
        from .sample import make_sample_fn as factory
    if not isinstance(workers, int) or workers < 1:
        raise RimrError(f"generate: --workers must be a positive integer, got {workers!r}")
    plan.out.mkdir(parents=True, exist_ok=True)
    with _part_lock(plan):
        return _run_locked(plan, workers, factory, progress)


@contextlib.contextmanager
def _part_lock(plan: Plan) -> Iterator[None]:
    """Refuse a second run on the same part of the same folder; the OS drops the lock if we die."""
    path = plan.out / f".lock-{plan.shard_index}-of-{plan.num_shards}"
    fd = os.open(path, os.O_CREAT | os.O_RDWR, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise RimrError(f"{plan.out}: another generate run is writing this part of the dataset") from None
        yield
    finally:
        os.close(fd)


def _run_locked(plan: Plan, workers: int, factory: Callable[[GenerateConfig], SampleFn],
                progress: Callable[[int], None] | None) -> list[Path]:
    from rimr.dataset.shards import write_shard

    cfg = plan.config
    # Temporaries of this part (shards and its manifest) left by a killed run. We hold the part's
    # lock, so no live process writes them; other parts may be running and keep theirs.
    names = [shard_file(j) for j in plan.shards] + [manifest_name(plan.num_shards, plan.shard_index)]
    for name in names:
        for stale in plan.out.glob(f"{name}.*.tmp"):
            stale.unlink(missing_ok=True)
    _write_plan_manifest(plan)
    todo = plan.todo
    samples = [g for j in todo for g in cfg.shard_range(j)]
    written: list[Path] = []
    if not samples:
        return written
    by_shard = {j: list(cfg.shard_range(j)) for j in todo}
    pending: list[dict] = []
    current = 0
    for g, arrays in _results(cfg, samples, workers, factory):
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
            _write_plan_manifest(plan)
            written.append(path)
            log.info("wrote %s (%d samples)", path, len(pending))
            pending = []
            current += 1
    return written


# ---------------------------------------------------------------------------------------------
def merge_datasets(inputs: Sequence[str | Path], out: str | Path) -> dict[str, Any]:
    """Join the parts of a split run (`--num-shards K`) into one dataset with `manifest.json`.

    `inputs` are folders holding part manifests (and their shards); `out` may be one of them. Shards
    are checked against their sha256 and copied (hard-linked where possible) into `out`. Returns the
    merged manifest; it lists which planned shards are still missing, if any.
    """
    from rimr.dataset.shards import read_manifest, sha256_file, write_manifest

    out = Path(out)
    parts: list[tuple[Path, dict]] = []
    for folder in map(Path, inputs):
        if not folder.is_dir():
            raise RimrError(f"{folder}: dataset folder not found")
        names = sorted(p.name for p in folder.glob("manifest*.json"))
        if not names:
            raise RimrError(f"{folder}: no manifest*.json to merge")
        parts += [(folder, read_manifest(folder, name)) for name in names]
    chash = parts[0][1]["config_hash"]
    for folder, data in parts:
        if data["config_hash"] != chash:
            raise RimrError(f"{folder}: config hash {data['config_hash'][:12]} differs from "
                            f"{chash[:12]}: these parts come from different configurations")
    out.mkdir(parents=True, exist_ok=True)
    entries: dict[int, dict] = {}
    for folder, data in parts:
        for entry in data["shards"]:
            j = int(entry["index"])
            if j in entries:
                if entries[j]["sha256"] != entry["sha256"]:
                    raise RimrError(f"{folder / entry['file']}: differs from another copy of shard {j}")
                continue
            src, dst = folder / entry["file"], out / entry["file"]
            if not src.is_file() or sha256_file(src) != entry["sha256"]:
                raise RimrError(f"{src}: missing or does not match its manifest sha256")
            if src.resolve() != dst.resolve():
                tmp = dst.with_name(f"{dst.name}.{os.getpid()}.tmp")
                try:
                    os.link(src, tmp)
                except OSError:
                    shutil.copyfile(src, tmp)
                os.replace(tmp, dst)
            entries[j] = dict(entry)
    first = parts[0][1]
    total = int(first.get("total_shards", len(entries)))
    extra = {k: v for k, v in first.items()
             if k not in ("shards", "split", "config_hash", "num_samples", "format", "schema_version")}
    extra.update({"expected_shards": list(range(total)), "part": [0, 1]})
    write_manifest(out, [entries[j] for j in sorted(entries)], config_hash=chash, split=first.get("split"),
                   extra=extra)
    for stale in out.glob("manifest.part-*.json"):
        stale.unlink()
    return read_manifest(out)
