"""The generation plan's configuration: meshes, rig, scenario, quality, split, and its hash.

`build_config` resolves and checks every user input of `rimr-sim generate` (mesh files and their
sidecars, rig and scenario presets or files, quality, split) before anything is written. The
`GenerateConfig` it returns is everything the dataset bytes depend on; its `config_hash` names the
dataset (resume refuses a folder with another hash), and its `sample_hash` (the same without the
settings that only group, label or add to samples) seeds every sample (`sample_seed`).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from rimr.simulator.errors import RimrError
from rimr.simulator.radar.rig import Rig, load_rig
from rimr.simulator.scene import meshio
from rimr.simulator.scene.scenarios import load_scenario
from rimr.simulator.trace.backends import BACKENDS, get_backend
from rimr.simulator.trace.tracer import trace_settings


#: quality names = trace presets (ray spacing, bounces) in simulator.trace.tracer.TRACE_PRESETS
QUALITIES = ("draft", "default", "high")
#: the ray-cast backend when none is named
DEFAULT_BACKEND = "embree"
#: split presets: name -> (train orientations, test orientations) per mesh
SPLIT_PRESETS = {"paper": (300, 200)}
#: config entries that do not change a sample: how samples are grouped into shards, which split
#: they are labelled, and the derived arrays added beside them (cached cubes from the IF samples;
#: the SAR reference draws its noise from its own stream)
SAMPLE_NEUTRAL = ("shard_size", "test_orientations", "cache_cubes", "sar_rig")
#: orientations per mesh when neither --orientations nor --split is given: a small first dataset
#: (8 cars x 4 orientations x 4 views) that finishes in a few minutes on 2 cores
DEFAULT_ORIENTATIONS = 4
#: how an orientation index becomes a yaw (`GenerateConfig.yaws`):
#: "spread": orientation o of N is the scenario's yaw step o * steps // N (N < steps; o mod steps
#:   otherwise), the same yaws for every mesh, so a small dataset sees each side;
#: "random": every sample draws its yaw step from its own seed, so the meshes' poses differ and fill
#:   the turn (with a rig's four views 90 degrees apart, N = 4 spread orientations show one mesh
#:   the same four aspects four times; random yaws show it sixteen). The step plus the scenario's
#:   jitter is uniform over the turn when twice the jitter is a multiple of the step (the shipped
#:   scenarios: 5 degree steps, +-5 degrees)
YAWS = ("spread", "random")
DEFAULT_YAWS = "spread"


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
    #: ray-cast backend of the radar tracer and the depth camera (its hits, hence the bytes, differ)
    backend: str = DEFAULT_BACKEND
    yaws: str = DEFAULT_YAWS  #: one of YAWS: how orientation indices become yaws

    def __post_init__(self) -> None:
        if not self.meshes:
            raise RimrError("generate: no meshes given")
        for name, value in (("orientations", self.orientations), ("shard_size", self.shard_size),
                            ("gt_points", self.gt_points)):
            if not isinstance(value, int) or value < 1:
                raise RimrError(f"generate: --{name.replace('_', '-')} must be a positive integer, got {value!r}")
        if self.quality not in QUALITIES:
            raise RimrError(f"generate: --quality must be one of {', '.join(QUALITIES)}, got {self.quality!r}")
        if self.backend not in BACKENDS:
            raise RimrError(f"generate: --backend must be one of {', '.join(BACKENDS)}, got {self.backend!r}")
        if self.yaws not in YAWS:
            raise RimrError(f"generate: --yaws must be one of {', '.join(YAWS)}, got {self.yaws!r}")
        if any(not 0 <= o < self.orientations for o in self.test_orientations):
            raise RimrError("generate: test orientations outside 0..orientations-1")

    # -- derived ---------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        out = {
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
        # The default backend is left out, so the hash (and the sample seeds) of an Embree dataset is
        # what it was before the backend was configurable; any other backend names another dataset.
        if self.backend != DEFAULT_BACKEND:
            out["backend"] = self.backend
        if self.yaws != DEFAULT_YAWS:  # likewise: spread-yaw datasets keep their hash
            out["yaws"] = self.yaws
        return out

    @property
    def config_hash(self) -> str:
        """sha256 of the canonical JSON of `to_dict()` (mesh contents included, paths not): the
        dataset's name; a folder holds one config hash."""
        return _hash(self.to_dict())

    @property
    def sample_hash(self) -> str:
        """What the samples' seeds derive from: the config hash without the settings that only group,
        label or add to samples (SAMPLE_NEUTRAL). So --shard-size, the split, --cache-cubes and
        --sar-reference leave every pose, IF sample, depth image and GT point as it is."""
        return _hash({k: v for k, v in self.to_dict().items() if k not in SAMPLE_NEUTRAL})

    @property
    def rig(self) -> Rig:
        return Rig.from_json(self.rig_json)

    @property
    def sar_rig(self) -> Rig | None:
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


def _hash(data: dict[str, Any]) -> str:
    blob = json.dumps(data, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()


def sample_seed(sample_hash: str, g: int) -> int:
    """The seed of global sample g: a function of `GenerateConfig.sample_hash` and g only (63 bits)."""
    digest = hashlib.sha256(f"{sample_hash}:{g}".encode()).digest()
    return int.from_bytes(digest[:8], "little") & (2 ** 63 - 1)


def config_from_manifest(root: str | Path, manifest: dict, meshes: Sequence[str | Path]) -> GenerateConfig:
    """The configuration that wrote the dataset at `root` (its `manifest`), with its meshes found by
    content among `meshes` (files or folders); RimrError when a mesh is missing or the rebuilt
    configuration does not hash to the manifest's (another rimr version wrote it)."""
    c = manifest.get("config") or {}
    try:
        by_hash = {e.sha256: e for e in resolve_meshes(meshes, check=False)}
        entries = []
        for m in c["meshes"]:
            if m["sha256"] not in by_hash:
                raise RimrError(f"{root}: mesh {m['file']!r} of this dataset is not among "
                                f"{', '.join(str(p) for p in meshes)} (or its file or sidecar changed)")
            entries.append(dataclasses.replace(by_hash[m["sha256"]], name=m["name"], category=m["category"]))
        cfg = GenerateConfig(
            meshes=tuple(entries), orientations=c["orientations"], rig_json=json.dumps(c["rig"]),
            scenario=c["scenario"], quality=c["quality"], seed=c["seed"], shard_size=c["shard_size"],
            test_orientations=tuple(c["test_orientations"]), trace=c["trace"], gt_points=c["gt_points"],
            cache_cubes=c["cache_cubes"], backend=c.get("backend", DEFAULT_BACKEND),
            yaws=c.get("yaws", DEFAULT_YAWS),
            sar_rig_json=None if c.get("sar_rig") is None else json.dumps(c["sar_rig"]))
    except (KeyError, TypeError) as exc:
        raise RimrError(f"{root}: the manifest's config lacks {exc}; cannot rebuild its samples") from None
    if cfg.config_hash != manifest.get("config_hash"):
        raise RimrError(f"{root}: its configuration does not rebuild here (written by another rimr version?)")
    return cfg


def split_orientations(orientations: int, *, split: str | None, test_fraction: float | None,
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


def resolve_meshes(paths: Sequence[str | Path], overrides: dict[str, Any] | None = None,
                   check: bool = True) -> tuple[MeshEntry, ...]:
    """Mesh files (folders expand to the meshes their sidecar lists) -> plan entries.

    With `check`, every mesh is loaded once here, so a bad file, wrong units (the loader's size check)
    or an unknown material stops the run before anything is written. Every mesh is tried: the error
    names the first failure and how many more there are.
    """
    overrides = {k: v for k, v in (overrides or {}).items() if v is not None}
    entries: list[MeshEntry] = []
    seen: set[str] = set()
    failed: list[str] = []
    files = meshio.mesh_files(paths)
    for f in files:
        table, side = meshio.sidecar_entry(f)
        hints = {k: v for k, v in side.items() if k != "file"}
        hints.update(overrides)
        name = table or f.stem
        if name in seen:
            raise RimrError(f"{f}: mesh name {name!r} given twice")
        seen.add(name)
        category = str(hints.get("category", "generic"))
        if check:
            try:
                category = meshio.load_mesh(f, name=name, **{k: v for k, v in hints.items() if k != "file"}).category
            except RimrError as exc:
                failed.append(str(exc))
                continue
        with open(f, "rb") as fh:
            h = hashlib.file_digest(fh, "sha256")
        h.update(json.dumps(hints, sort_keys=True).encode())
        entries.append(MeshEntry(name, str(f.resolve()), category, h.hexdigest(), hints))
    if failed:
        more = f" (and {len(failed) - 1} more of {len(files)} meshes; `rimr-sim meshes` shows every check)" \
            if len(failed) > 1 else ""
        raise RimrError(failed[0] + more)
    return tuple(entries)


def _views_override(rig: Rig, views: int | None) -> Rig:
    """The rig with `views` radar+camera pairs (a square layout becomes the equivalent ring)."""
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


def sar_reference_rig(rig: Rig) -> Rig:
    """The full-scale 24 x 64 SAR array of the 3drimr-sar preset on the input rig's chirp, camera,
    views and receiver: the reference beside the 2-snapshot input."""
    sar = load_rig("3drimr-sar").to_dict()
    d = rig.to_dict()
    d.update(name="3drimr-sar", array=sar["array"], sar=sar["sar"])
    return Rig.from_dict(d, source="3drimr-sar reference rig")


def build_config(meshes: Sequence[str | Path], *, orientations: int | None = None, views: int | None = None,
                 rig: str | Path = "3drimr-2snap", scenario: str | Path = "cars", seed: int = 0,
                 quality: str = "default", shard_size: int = 16, split: str | None = None,
                 test_fraction: float | None = 0.2, cache_cubes: bool = False, sar_reference: bool = False,
                 gt_points: int = 4096, mesh_overrides: dict[str, Any] | None = None,
                 check_meshes: bool = True, backend: str = DEFAULT_BACKEND,
                 yaws: str = DEFAULT_YAWS) -> GenerateConfig:
    """Resolve and check every input of a generate run (meshes, rig, scenario, quality, split,
    backend: a backend that cannot run here is refused before anything is written)."""
    if quality not in QUALITIES:
        raise RimrError(f"generate: --quality must be one of {', '.join(QUALITIES)}, got {quality!r}")
    if not isinstance(seed, int) or seed < 0:
        raise RimrError(f"generate: --seed must be a non-negative integer, got {seed!r}")
    if backend not in BACKENDS:
        raise RimrError(f"generate: --backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    reason = get_backend(backend).unavailable_reason()
    if reason is not None:
        raise RimrError(f"generate: --backend {backend} cannot run here: {reason}")
    the_rig = _views_override(load_rig(rig), views)
    scen = load_scenario(scenario)
    trace = dataclasses.asdict(trace_settings(quality))
    if orientations is None and split is None:
        orientations = DEFAULT_ORIENTATIONS
    n_orient, test = split_orientations(orientations, split=split, test_fraction=test_fraction, seed=seed)
    entries = resolve_meshes(meshes, mesh_overrides, check=check_meshes)
    return GenerateConfig(
        meshes=entries, orientations=n_orient, rig_json=the_rig.to_json(), scenario=scen.to_dict(),
        quality=quality, seed=seed, shard_size=shard_size, test_orientations=test, trace=trace,
        gt_points=gt_points, cache_cubes=cache_cubes, backend=backend, yaws=yaws,
        sar_rig_json=sar_reference_rig(the_rig).to_json() if sar_reference else None)
