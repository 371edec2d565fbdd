"""Joining the parts of a split generate run (`--num-shards K`) into one dataset."""
from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any, Sequence

from rimr.simulator.errors import RimrError
from rimr.simulator.files import atomic_file, sha256_file

from ..shards import read_manifest, write_manifest
from .plan import check_output_folder


def merge_datasets(inputs: Sequence[str | Path], out: str | Path) -> dict[str, Any]:
    """Join the parts of a split run (`--num-shards K`) into one dataset with `manifest.json`.

    `inputs` are folders holding part manifests (and their shards); `out` may be one of them. Shards
    are checked against their sha256 and copied (hard-linked where possible) into `out`, which must
    be one of them, new, empty or a dataset (`plan.check_output_folder`). Returns the merged
    manifest; it lists which planned shards are still missing, if any.
    """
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
    if not any(out.resolve() == folder.resolve() for folder, _ in parts):
        check_output_folder(out)
    # every shard is checked before the first is copied, so a bad part leaves `out` as it was
    entries: dict[int, dict] = {}
    sources: dict[int, Path] = {}
    for folder, data in parts:
        for entry in data["shards"]:
            j = int(entry["index"])
            if j in entries:
                if entries[j]["sha256"] != entry["sha256"]:
                    raise RimrError(f"{folder / entry['file']}: differs from another copy of shard {j}")
                continue
            src = folder / entry["file"]
            if not src.is_file() or sha256_file(src) != entry["sha256"]:
                raise RimrError(f"{src}: missing or does not match its manifest sha256")
            entries[j], sources[j] = dict(entry), src
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    try:
        for j, src in sources.items():
            dst = out / entries[j]["file"]
            if src.resolve() != dst.resolve():
                with atomic_file(dst) as tmp:
                    try:
                        os.link(src, tmp)
                    except OSError:
                        shutil.copyfile(src, tmp)
    except BaseException:
        if created:
            shutil.rmtree(out, ignore_errors=True)
        raise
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
