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
from __future__ import annotations

import hashlib
import json
import logging
import math
import multiprocessing as mp
import os
import shutil
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np

from .errors import RimrError

log = logging.getLogger(__name__)

#: quality presets: name -> trace settings overrides (ray spacing, bounces), see sample.quality_settings
QUALITIES = ("draft", "default", "high")
#: split presets: name -> (train orientations, test orientations) per mesh
SPLIT_PRESETS = {"paper": (300, 200)}


@dataclass(frozen=True)
class MeshEntry:
    """One mesh of the plan: a display name, its file, its category and a content hash."""

    name: str
    path: str
    category: str
    sha256: str  #: of the file bytes plus its import hints, so an edited mesh changes the config
    hints: dict = field(default_factory=dict)  #: meshio import hints (scale, up, forward, materials)


@dataclass(frozen=True)
class GenerateConfig:
    """Everything the bytes of a dataset depend on (and nothing they do not, such as workers)."""

    meshes: tuple[MeshEntry, ...]
    orientations: int
    rig_json: str  #: `Rig.to_json()` of the input rig (views already set)
    scenario: dict  #: resolved scenario settings (name + parameters), JSON-able
    quality: str
    seed: int
    shard_size: int
    test_orientations: tuple[int, ...]  #: orientation indices that go to the test split
    trace: dict = field(default_factory=dict)  #: TraceSettings of the quality preset (asdict)
    gt_points: int = 4096
    cache_cubes: bool = False
    sar_rig_json: str | None = None  #: full-scale reference rig, or None

    def __post_init__(self) -> None:
        if not self.meshes:
            raise RimrError("generate: no meshes given")
        for name, value in (("orientations", self.orientations), ("shard_size", self.shard_size),
                            ("gt_points", self.gt_points)):
            if not isinstance(value, int) or value < 1:
                raise RimrError(f"generate: --{name.replace('_', '-')} must be a positive integer, got {value!r}")
        if self.quality not in QUALITIES:
            raise RimrError(f"generate: --quality must be one of {', '.join(QUALITIES)}, got {self.quality!r}")
        if any(not 0 <= o < self.orientations for o in self.test_orientations):
            raise RimrError("generate: test orientations outside 0..orientations-1")

    # -- derived ---------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "meshes": [{"name": m.name, "file": Path(m.path).name, "category": m.category, "sha256": m.sha256}
                       for m in self.meshes],
            "orientations": self.orientations,
            "rig": json.loads(self.rig_json),
            "scenario": self.scenario,
            "quality": self.quality,
            "trace": self.trace,
            "seed": self.seed,
            "shard_size": self.shard_size,
            "test_orientations": list(self.test_orientations),
            "gt_points": self.gt_points,
            "cache_cubes": self.cache_cubes,
            "sar_rig": None if self.sar_rig_json is None else json.loads(self.sar_rig_json),
        }

    @property
    def config_hash(self) -> str:
        """sha256 of the canonical JSON of `to_dict()` (mesh contents included, paths not)."""
        blob = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(blob.encode()).hexdigest()

    @property
    def rig(self):
        from .rig import Rig
        return Rig.from_json(self.rig_json)

    @property
    def sar_rig(self):
        from .rig import Rig
        return None if self.sar_rig_json is None else Rig.from_json(self.sar_rig_json)

    @property
    def num_samples(self) -> int:
        return len(self.meshes) * self.orientations

    @property
    def num_shards(self) -> int:
        return math.ceil(self.num_samples / self.shard_size)

    def sample(self, g: int) -> tuple[int, int]:
        """(mesh index, orientation index) of global sample g."""
        return g % len(self.meshes), g // len(self.meshes)

    def shard_range(self, j: int) -> range:
        return range(j * self.shard_size, min(self.num_samples, (j + 1) * self.shard_size))

    def split_labels(self) -> list[str]:
        test = set(self.test_orientations)
        return ["test" if self.sample(g)[1] in test else "train" for g in range(self.num_samples)]


def sample_seed(config_hash: str, g: int) -> int:
    """The seed of global sample g: a function of the configuration and g only (63 bits)."""
    digest = hashlib.sha256(f"{config_hash}:{g}".encode()).digest()
    return int.from_bytes(digest[:8], "little") & (2 ** 63 - 1)


def test_orientations(orientations: int, *, split: str | None, test_fraction: float | None,
                      seed: int) -> tuple[int, tuple[int, ...]]:
    """(orientations, test orientation indices) for a split preset or a test fraction.

    "paper": 300 training + 200 test orientations per mesh (the first 300 are training; orientations
    are drawn at random per sample, so that is a random partition). A fraction picks a seeded random
    subset of the orientation indices, the same for every mesh, so every model is split alike.
    """
    if split is not None:
        if split not in SPLIT_PRESETS:
            raise RimrError(f"generate: unknown split preset {split!r} (presets: {', '.join(SPLIT_PRESETS)})")
        n_train, n_test = SPLIT_PRESETS[split]
        if orientations not in (None, n_train + n_test):
            raise RimrError(f"generate: --split {split} needs {n_train + n_test} orientations "
                            f"({n_train} train + {n_test} test), got --orientations {orientations}")
        return n_train + n_test, tuple(range(n_train, n_train + n_test))
    fraction = 0.0 if test_fraction is None else float(test_fraction)
    if not 0.0 <= fraction < 1.0:
        raise RimrError(f"generate: --test-fraction must be in [0, 1), got {test_fraction!r}")
    n_test = int(round(fraction * orientations))
    rng = np.random.default_rng([seed, 0x5E17])
    return orientations, tuple(sorted(int(o) for o in rng.choice(orientations, n_test, replace=False)))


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


def _shard_config_hash(path: Path) -> str | None:
    import h5py
    try:
        with h5py.File(path, "r") as f:
            return json.loads(f.attrs["generator"]).get("config_hash")
    except (OSError, KeyError, ValueError):
        return None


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
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    _WORKER["fn"] = factory(config)


def _worker_run(g: int) -> tuple[int, dict]:
    return g, _WORKER["fn"](g)


def _results(config: GenerateConfig, samples: list[int], workers: int,
             factory: Callable[[GenerateConfig], SampleFn]) -> Iterator[tuple[int, dict]]:
    """(g, arrays) for every sample, in order; with workers > 1 from a spawn pool."""
    if workers <= 1:
        fn = factory(config)
        for g in samples:
            yield g, fn(g)
        return
    # spawn, not fork: the ray-tracing libraries keep thread pools that do not survive a fork
    ctx = mp.get_context("spawn")
    with ctx.Pool(workers, initializer=_worker_init, initargs=(config, factory)) as pool:
        try:
            yield from pool.imap(_worker_run, samples, chunksize=1)
        finally:
            pool.terminate()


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
    from rimr.dataset.shards import write_shard

    if factory is None:
        from .sample import make_sample_fn as factory
    if not isinstance(workers, int) or workers < 1:
        raise RimrError(f"generate: --workers must be a positive integer, got {workers!r}")
    cfg = plan.config
    plan.out.mkdir(parents=True, exist_ok=True)
    for stale in plan.out.glob("shard-*.h5.*.tmp"):  # left by a killed run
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


# ---------------------------------------------------------------------------------------------
def resolve_meshes(paths: Sequence[str | Path], overrides: dict[str, Any] | None = None,
                   check: bool = True) -> tuple[MeshEntry, ...]:
    """Mesh files (folders expand to the meshes their sidecar lists) -> plan entries.

    With `check`, every mesh is loaded once here, so a bad file, wrong units (the loader's size check)
    or an unknown material stops the run before anything is written.
    """
    from . import meshio

    overrides = {k: v for k, v in (overrides or {}).items() if v is not None}
    files: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = meshio.list_meshes(p)
            if not found:
                raise RimrError(f"{p}: no mesh files in the folder")
            files += found
        elif p.is_file():
            files.append(p)
        else:
            raise RimrError(f"{p}: mesh file or folder not found")
    entries: list[MeshEntry] = []
    seen: set[str] = set()
    for f in files:
        if not f.is_file():
            raise RimrError(f"{f}: mesh file not found (listed in {f.parent / meshio.SIDECAR_NAME})")
        table, side = meshio.sidecar_entry(f)
        hints = {k: v for k, v in side.items() if k != "file"}
        hints.update(overrides)
        name = table or f.stem
        if name in seen:
            raise RimrError(f"{f}: mesh name {name!r} given twice")
        seen.add(name)
        if check:
            asset = meshio.load_mesh(f, name=name, **{k: v for k, v in hints.items() if k != "file"})
            category = asset.category
        else:
            category = str(hints.get("category", "generic"))
        h = hashlib.sha256(f.read_bytes())
        h.update(json.dumps(hints, sort_keys=True).encode())
        entries.append(MeshEntry(name, str(f.resolve()), category, h.hexdigest(), hints))
    return tuple(entries)


def _views_override(rig, views: int | None):
    """The rig with `views` radar+camera pairs (a square layout becomes the equivalent ring)."""
    from .rig import Rig

    if views is None or views == rig.views.count:
        return rig
    if not isinstance(views, int) or views < 1:
        raise RimrError(f"generate: --views must be a positive integer, got {views!r}")
    d = rig.to_dict()
    v = d["views"]
    if v["layout"] == "square":  # edge midpoints of the square = a ring of radius side / 2 from 0 deg
        v.update(layout="ring", radius_m=v["square_side_m"] / 2.0, start_deg=0.0)
    elif v["layout"] == "explicit":
        raise RimrError(f"generate: --views {views} cannot change the explicit view list of rig {rig.name!r}")
    v["count"] = views
    return Rig.from_dict(d, source=f"rig {rig.name} with --views {views}")


def sar_reference_rig(rig):
    """The full-scale 24 x 64 SAR array of the 3drimr-sar preset on the input rig's chirp, camera,
    views and receiver: the reference beside the 2-snapshot input."""
    from .rig import Rig, load_rig

    sar = load_rig("3drimr-sar").to_dict()
    d = rig.to_dict()
    d.update(name="3drimr-sar", array=sar["array"], sar=sar["sar"])
    return Rig.from_dict(d, source="3drimr-sar reference rig")


def build_config(meshes: Sequence[str | Path], *, orientations: int | None = None, views: int | None = None,
                 rig: str | Path = "3drimr-2snap", scenario: str | Path = "cars", seed: int = 0,
                 quality: str = "default", shard_size: int = 32, split: str | None = None,
                 test_fraction: float | None = 0.2, cache_cubes: bool = False, sar_reference: bool = False,
                 gt_points: int = 4096, mesh_overrides: dict[str, Any] | None = None,
                 check_meshes: bool = True) -> GenerateConfig:
    """Resolve and check every input of a generate run (meshes, rig, scenario, quality, split)."""
    import dataclasses

    from .rig import load_rig
    from .scenarios import load_scenario
    from .tracer import trace_settings

    if quality not in QUALITIES:
        raise RimrError(f"generate: --quality must be one of {', '.join(QUALITIES)}, got {quality!r}")
    if not isinstance(seed, int) or seed < 0:
        raise RimrError(f"generate: --seed must be a non-negative integer, got {seed!r}")
    the_rig = _views_override(load_rig(rig), views)
    scen = load_scenario(scenario)
    trace = dataclasses.asdict(trace_settings(quality))
    n_orient, test = test_orientations(8 if orientations is None and split is None else orientations,
                                       split=split, test_fraction=test_fraction, seed=seed)
    entries = resolve_meshes(meshes, mesh_overrides, check=check_meshes)
    return GenerateConfig(
        meshes=entries, orientations=n_orient, rig_json=the_rig.to_json(), scenario=scen.to_dict(),
        quality=quality, seed=seed, shard_size=shard_size, test_orientations=test, trace=trace,
        gt_points=gt_points, cache_cubes=cache_cubes,
        sar_rig_json=sar_reference_rig(the_rig).to_json() if sar_reference else None)
