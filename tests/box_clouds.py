"""A synthetic stand-in for Stage-2 data (test fixture): noisy partial box surfaces -> full box surfaces,
in the item layout of `dataset/stage2.py`, deterministic per (seed, index)."""
import math
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset


def box_surface(rng: np.random.Generator, dims: np.ndarray, count: int, faces: np.ndarray | None = None) -> np.ndarray:
    """`count` points uniform on the surface of an axis-aligned box of size dims [3] centred at 0 (area-weighted)."""
    areas = np.array([dims[1] * dims[2], dims[1] * dims[2], dims[0] * dims[2], dims[0] * dims[2],
                      dims[0] * dims[1], dims[0] * dims[1]])
    if faces is not None:
        areas = areas * faces
    face = rng.choice(6, size=count, p=areas / areas.sum())
    p = (rng.random((count, 3)) - 0.5) * dims
    axis, sign = face // 2, np.where(face % 2 == 0, -0.5, 0.5)
    p[np.arange(count), axis] = sign * dims[axis]
    return p


class BoxCloudDataset(Dataset):
    """Synthetic Stage-2 items: coarse = noisy points on 3 random faces of a yawed box plus outliers;
    gt = the whole surface. Item dict as `dataset/stage2.py`; deterministic per (seed, index)."""

    def __init__(self, count: int, n_points: int = 1024, gt_points: int = 1024, seed: int = 0,
                 noise_m: float = 0.03, outlier_share: float = 0.05):
        self.count, self.n, self.p, self.seed = count, n_points, gt_points, seed
        self.noise_m, self.outlier_share = noise_m, outlier_share

    def __len__(self) -> int:
        return self.count

    def __getitem__(self, index: int) -> dict[str, Any]:
        rng = np.random.default_rng([self.seed, index])
        dims = rng.uniform([3.5, 1.5, 1.2], [5.0, 2.0, 1.8])  # car-sized, metres
        yaw = rng.uniform(-math.pi, math.pi)
        c, s = math.cos(yaw), math.sin(yaw)
        rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        gt = box_surface(rng, dims, self.p) @ rot.T
        faces = np.zeros(6)
        faces[rng.choice(6, size=3, replace=False)] = 1
        n_out = int(round(self.outlier_share * self.n))
        coarse = box_surface(rng, dims, self.n - n_out, faces) + rng.normal(0, self.noise_m, (self.n - n_out, 3))
        coarse = np.concatenate([coarse, rng.uniform(-0.6, 0.6, (n_out, 3)) * dims]) @ rot.T
        return {"coarse": torch.from_numpy(coarse.astype(np.float32)), "gt": torch.from_numpy(gt.astype(np.float32)),
                "center": torch.zeros(3), "box": torch.tensor([0, 0, 0, *dims, yaw], dtype=torch.float32),
                "index": index}
