"""Stage-1 dataset: one item per (sample, view): radar cube (or raw IF) and the depth target.

The cube is made from the canonical IF samples on the fly with `dataset.processing` (numpy, in the
loader workers), read from the float16 cache (`radar/cube`, written with `--cache-cubes`), or left
to the trainer: with `return_if=True` the item carries the IF samples and the Stage-1 task builds a
batch of cubes on its device (`models.stage1_task.Stage1Task.cube_of_batch`: `processing_torch.radar_cube`,
then `normalize_cube` below, in torch; task.cube_maker = "device").
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from rimr.simulator.errors import RimrError

from .shards import open_dataset

CUBE_SOURCES = ("auto", "if", "cache")
CUBE_FRAMES = ("polar", "cartesian")
#: the arrays a Stage-1 item is made of
REQUIRED = ("radar/if", "camera/depth", "camera/intrinsics", "pose/sensor_to_world", "object/box")


def normalize_cube(cube):
    """Magnitude cube [..., a, b, c] / its per-item max, in [0, 1] (numpy or torch; 0 stays 0)."""
    if isinstance(cube, torch.Tensor):
        peak = cube.flatten(start_dim=-3).amax(dim=-1)[..., None, None, None]
        return cube / torch.clamp(peak, min=torch.finfo(cube.dtype).tiny)
    peak = np.max(cube, axis=(-3, -2, -1), keepdims=True)
    return cube / np.maximum(peak, np.finfo(np.float32).tiny)


class Stage1Dataset(Dataset):
    """Items {"cube": float32 [Az, El, R] (or [X, H, D] with frame="cartesian") in [0, 1],
    "depth": float32 [H, W] metres (0 = none), "intrinsics": [3, 3], "sensor_to_world": [4, 4],
    "box": [7], "index": int (sample), "view": int}; with return_if=True "if": complex64 [A, N]
    replaces "cube".

    root: a generated dataset folder. split: "train", "test" or None / "all".
    cube_source: "if" (compute from IF), "cache" (read `radar/cube`), "auto" (cache when present).
    frame: "polar" (azimuth, elevation, range) or "cartesian" (`processing.cartesian_cube`).
    """

    def __init__(self, root: str | Path, split: str | None = "train", cube_source: str = "auto",
                 frame: str = "polar", return_if: bool = False, normalize: bool = True,
                 verify: str = "quick"):
        if cube_source not in CUBE_SOURCES:
            raise RimrError(f"stage1: cube_source must be one of {', '.join(CUBE_SOURCES)}, got {cube_source!r}")
        if frame not in CUBE_FRAMES:
            raise RimrError(f"stage1: frame must be one of {', '.join(CUBE_FRAMES)}, got {frame!r}")
        self.data = open_dataset(root, verify=verify, require=REQUIRED, reader="Stage 1")
        has_cache = self.data.has("radar/cube")
        if cube_source == "cache" and not has_cache:
            raise RimrError(f"{self.data.root}: no cached cubes (radar/cube); generate with --cache-cubes "
                            "or use cube_source='if'")
        self.use_cache = cube_source == "cache" or (cube_source == "auto" and has_cache)
        self.frame, self.return_if, self.normalize = frame, return_if, normalize
        self.rig = self.data.rig
        n_views = self.data.read(0, ["pose/sensor_to_world"])["pose/sensor_to_world"].shape[0]
        self.items = [(int(i), v) for i in self.data.indices(split) for v in range(n_views)]
        self.intrinsics = torch.from_numpy(np.asarray(self.data.static("camera/intrinsics"), np.float32))

    def __len__(self) -> int:
        return len(self.items)

    def cube_of(self, i: int, view: int) -> np.ndarray:
        """The magnitude cube of one view, float32, polar or Cartesian, not normalised."""
        from . import processing

        if self.use_cache:
            cached = self.data.read(i, ["radar/cube", "radar/cube_peak"], view=view)
            cube = cached["radar/cube"].astype(np.float32) * np.float32(cached["radar/cube_peak"])
        else:
            sig = self.data.read(i, ["radar/if"], view=view)["radar/if"]
            cube = np.asarray(processing.radar_cube(sig, self.rig), np.float32)
        if self.frame == "cartesian":
            cube = np.asarray(processing.cartesian_cube(cube, self.rig), np.float32)
        return cube

    def __getitem__(self, item: int) -> dict:
        i, view = self.items[item]
        d = self.data.read(i, ["camera/depth", "pose/sensor_to_world", "object/box"], view=view)
        out = {"depth": torch.from_numpy(np.asarray(d["camera/depth"], np.float32)),
               "intrinsics": self.intrinsics.clone(),
               "sensor_to_world": torch.from_numpy(np.asarray(d["pose/sensor_to_world"], np.float32)),
               "box": torch.from_numpy(np.asarray(d["object/box"], np.float32)),
               "index": i, "view": view}
        if self.return_if:
            sig = self.data.read(i, ["radar/if"], view=view)["radar/if"]
            out["if"] = torch.from_numpy(np.ascontiguousarray(sig))
        else:
            cube = self.cube_of(i, view)
            out["cube"] = torch.from_numpy(np.ascontiguousarray(normalize_cube(cube) if self.normalize else cube,
                                                               np.float32))
        return out
