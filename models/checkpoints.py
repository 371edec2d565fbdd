"""The checkpoint file: what a trainer checkpoint holds, and reading it without running its pickles.

A checkpoint is a dict saved with `torch.save`, made of tensors and plain data only (dict, list,
tuple, str, int, float, bool, None): the networks' and optimisers' state dicts, the AMP scaler, the
step and epoch, the config (`Config.to_dict()`), the rig JSON of the training data, a data
description, the RNG states (numpy's as plain data) and the task's extra state. It is read with
`torch.load(weights_only=True)`, whose unpickler builds nothing else: a file that holds any other
object (a crafted checkpoint, or one written by rimr before CHECKPOINT_VERSION 2, whose numpy RNG
state was a pickled array) is refused before anything in it runs. Every entry's CRC-32 is checked
first, so a damaged file is refused rather than loaded with changed weights.
"""
from __future__ import annotations

import pickle
import random
import re
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rimr.simulator.errors import RimrError
from rimr.simulator.files import atomic_file

CHECKPOINT_FORMAT = "rimr-checkpoint"
#: 2: plain data only (weights_only); 1 held numpy arrays (pickled), which this version refuses
CHECKPOINT_VERSION = 2


def rng_state() -> dict[str, Any]:
    """The torch, numpy, Python and CUDA generator states, as tensors and plain data."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return {"torch": torch.get_rng_state(),
            "numpy": {"kind": str(kind), "keys": torch.from_numpy(np.asarray(keys, np.int64)), "pos": int(pos),
                      "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
            "python": random.getstate(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None}


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what `rng_state` returned (CUDA only where a GPU is present)."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    python = state["python"]
    random.setstate((python[0], tuple(python[1]), python[2]))
    if state.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(state: dict[str, Any], path: str | Path) -> Path:
    """Write `state` (with the format and version added) atomically."""
    path = Path(path)
    with atomic_file(path) as tmp:
        torch.save({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, **state}, tmp)
    return path


def _check_crc(path: Path) -> None:
    """A torch.save file is a zip archive with a CRC-32 per entry, which torch.load does not check:
    a flipped byte in a tensor would load as a silently changed weight. Check every entry."""
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except zipfile.BadZipFile:
        raise RimrError(f"{path}: not a readable checkpoint (not a torch.save file)") from None
    except (OSError, EOFError) as exc:
        raise RimrError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {exc})") from None
    if bad is not None:
        raise RimrError(f"{path}: damaged: {bad} fails its CRC check (a copy went wrong, or the file was changed)")


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load a trainer checkpoint with `weights_only=True`; a one-line RimrError if it is not one."""
    path = Path(path)
    if not path.is_file():
        raise RimrError(f"{path}: checkpoint not found")
    _check_crc(path)
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        found = re.search(r"GLOBAL (\S+)", str(exc))
        if found is None:
            raise RimrError(f"{path}: not a readable checkpoint (not a torch.save file)") from None
        raise RimrError(f"{path}: holds {found.group(1)}, not only tensors and plain data; refused "
                        "without running it (a checkpoint from elsewhere, or from rimr before checkpoint "
                        f"version {CHECKPOINT_VERSION})") from None
    except Exception as exc:  # torch raises many types for a damaged file
        first = (str(exc).splitlines() or [""])[0]
        raise RimrError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {first})") \
            from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise RimrError(f"{path}: not a rimr checkpoint")
    if ckpt.get("version") != CHECKPOINT_VERSION:
        raise RimrError(f"{path}: checkpoint version {ckpt.get('version')} is not supported "
                        f"(this code reads {CHECKPOINT_VERSION})")
    return ckpt
