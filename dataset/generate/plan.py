"""The plan of a generate run: which shards this part makes, and which of them are already done.

The plan is a fixed list of samples: orientation-major over the meshes, so global sample g is
orientation `g // M` of mesh `g % M` (every shard mixes the models). Shard j holds samples
[j * shard_size, (j + 1) * shard_size). A run with `num_shards=K, shard_index=I` makes the shards
j with j % K == I and writes `manifest.part-I-of-K.json`; `merge.merge_datasets` joins the parts.

Output: a file, a folder below a file, or a non-empty folder without a manifest (the user's own
files) is refused. Resume: a folder whose manifest has another config hash is refused; finished
shards are kept when their sha256 matches the manifest, and a shard file that is complete but not
listed yet (a crash between its rename and the manifest update) is adopted when its own config hash
matches.
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py

from rimr.simulator.errors import RimrError
from rimr.simulator.files import check_folder_path, sha256_file
from rimr.simulator.provenance import BACKEND_LIBRARIES, SHARD_LIBRARIES, code_revision, generator

from ..shards import write_manifest
from .config import GenerateConfig


def manifest_name(num_shards: int, shard_index: int) -> str:
    return "manifest.json" if num_shards == 1 else f"manifest.part-{shard_index}-of-{num_shards}.json"


def shard_file(j: int) -> str:
    return f"shard-{j:05d}.h5"


def lock_name(num_shards: int, shard_index: int) -> str:
    return f".lock-{shard_index}-of-{num_shards}"


#: what a generate run itself leaves in a folder besides shards and manifests: a killed run's lock
#: and temporaries (`files.atomic_file`)
_OWN_LEFTOVERS = re.compile(r"(\.lock-\d+-of-\d+|(shard-\d{5}\.h5|manifest(\.part-\d+-of-\d+)?\.json)\.\d+\.tmp)")


def check_output_folder(out: Path) -> None:
    """Refuse an --out that cannot become a dataset: a file, a folder below a file, or a non-empty
    folder with no manifest (the user's files, not a dataset to resume)."""
    check_folder_path(out)
    if not out.is_dir() or any(out.glob("manifest*.json")):
        return
    foreign = sorted(p.name for p in out.iterdir() if not _OWN_LEFTOVERS.fullmatch(p.name))
    if foreign:
        raise RimrError(f"{out}: not empty and not a rimr dataset (no manifest.json; holds "
                        f"{', '.join(foreign[:3])}{' ...' if len(foreign) > 3 else ''}); choose an empty or new --out")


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
    here, out = code_revision(), {}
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
    out = Path(out)
    if not isinstance(num_shards, int) or num_shards < 1:
        raise RimrError(f"generate: --num-shards must be a positive integer, got {num_shards!r}")
    if not isinstance(shard_index, int) or not 0 <= shard_index < num_shards:
        raise RimrError(f"generate: --shard-index must be in 0..{num_shards - 1}, got {shard_index!r}")
    check_output_folder(out)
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


def write_plan_manifest(plan: Plan) -> None:
    """Write this part's manifest: the finished shards, the plan, the config and the generator."""
    cfg = plan.config
    entries = [plan.done[j] for j in sorted(plan.done)]
    write_manifest(plan.out, entries, config_hash=cfg.config_hash, split=cfg.split_labels(),
                   name=manifest_name(plan.num_shards, plan.shard_index),
                   extra={"expected_shards": plan.shards, "total_shards": cfg.num_shards,
                          "total_samples": cfg.num_samples, "part": [plan.shard_index, plan.num_shards],
                          "config": cfg.to_dict(), "generator": generator_info(cfg)})


def generator_info(cfg: GenerateConfig) -> dict[str, Any]:
    """The shards' and manifest's `generator` record, with the versions of the libraries (the
    backend's included) that the bytes depend on."""
    return generator(cfg.config_hash, SHARD_LIBRARIES + BACKEND_LIBRARIES[cfg.backend])
