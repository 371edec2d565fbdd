"""Stage-1 prediction folders: a dataset in the shard format whose depth images are predictions.

The folder mirrors its source dataset shard by shard: `camera/depth` holds the predicted depth at the
camera's resolution, the pose, intrinsics, object and sample groups are copied, the radar groups are
left out, the split is the source's, and a `stage1_prediction` attribute records what predicted it.
Stage 2 reads such a folder like a generated one (docs/contract.md).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable

import h5py
import numpy as np

from .shards import ShardDataset, write_manifest, write_shard


def _copied_arrays(path: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The arrays of a source shard that a prediction folder keeps, and its root attributes."""
    arrays: dict[str, np.ndarray] = {}
    with h5py.File(path, "r") as f:
        def copy(name, obj):
            if isinstance(obj, h5py.Dataset) and not name.startswith("radar") and name != "camera/depth":
                value = obj[()]
                if h5py.check_string_dtype(obj.dtype) is not None:
                    value = np.array([v.decode() if isinstance(v, bytes) else v for v in value.reshape(-1)],
                                     dtype=object).reshape(obj.shape)
                arrays[name] = value
        f.visititems(copy)
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items() if k != "schema_version"}
    return arrays, attrs


def write_depth_predictions(source: ShardDataset, out: Path, depth_of_shard: Callable[[int], np.ndarray],
                            note: dict[str, Any]) -> list[dict[str, Any]]:
    """Write one prediction shard per source shard into the folder `out` (a fresh temporary folder
    the caller renames when all went well) and its manifest; returns the manifest's shard entries.

    depth_of_shard(s): float32 [S, V, H, W] predicted depth of every sample and view of shard s.
    note: what made the predictions (checkpoint, step, ...), stored in the shards and the manifest."""
    manifest = source.manifest
    entries = []
    for s, path in enumerate(source.shard_files):
        arrays, attrs = _copied_arrays(path)
        arrays["camera/depth"] = np.asarray(depth_of_shard(s), np.float32)
        attrs["stage1_prediction"] = json.dumps(note, sort_keys=True)
        entry = next(e for e in manifest["shards"] if e["file"] == path.name)
        digest = write_shard(out / path.name, arrays, attrs)
        entries.append({"file": path.name, "num_samples": int(arrays["camera/depth"].shape[0]), "sha256": digest,
                        "index": int(entry.get("index", s)), "first_index": int(entry["first_index"])})
    extra = {k: manifest[k] for k in ("rig", "scene", "total_samples") if k in manifest}
    if "expected_shards" in manifest:
        extra["expected_shards"] = [e["index"] for e in entries]
    extra["stage1_prediction"] = {k: v for k, v in note.items() if k != "config"}
    write_manifest(out, entries, config_hash=f"{manifest.get('config_hash', '')}+stage1-step{note['step']}",
                   split=manifest.get("split"), extra=extra)
    return entries
