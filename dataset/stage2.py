"""Stage-2 dataset: four depth views -> one coarse cloud, with the GT cloud, both object-centred.

One item per sample. Each view's depth image (ground truth from a generated dataset, or Stage-1
predictions from a prediction folder in the same shard format) is back-projected with the camera
intrinsics and that view's sensor-to-world pose, the views are unioned in the world frame, and the
union is resampled to `n_points` (farthest-point or random, seeded). Both clouds are shifted by the
same `center` (by default the mean of the coarse cloud, so no ground truth enters the input, as at
inference on real captures), so the metric scale is kept.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from rimr.simulator.errors import RimrError
from rimr.simulator.geometry import yaw_pose

from .backproject import depth_to_points
from .shards import open_dataset

#: farthest-point sampling runs on a seeded random subset of at most this many times n points,
#: which keeps it O(n^2) per item instead of O(n K) for K back-projected pixels
FPS_POOL_FACTOR = 8
#: the arrays a Stage-2 item is made of
REQUIRED = ("camera/depth", "camera/intrinsics", "pose/sensor_to_world", "object/points", "object/box")


def item_rng(seed: int, index: int, epoch: int = 0) -> np.random.Generator:
    """A generator that depends on (seed, sample index, epoch) only, whatever the worker."""
    digest = hashlib.sha256(f"stage2:{seed}:{index}:{epoch}".encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "little"))


def farthest_point_sample(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Indices [n] of a greedy farthest-point subset of points [K, 3] (K >= n), seeded start.

    Each step adds the point farthest (Euclidean) from those chosen so far. Coordinates are kept as
    three rows and updated in place, so no [K, 3] temporary is made per step.
    """
    x, y, z = np.ascontiguousarray(np.asarray(points, np.float64).T)  # 3 K
    k = len(x)
    if n > k:
        raise ValueError(f"farthest_point_sample: n = {n} > {k} points")
    chosen = np.empty(n, np.int64)
    dist = np.full(k, np.inf)  # squared distance to the nearest chosen point
    d, e = np.empty(k), np.empty(k)
    c = int(rng.integers(k))
    for i in range(n):
        if i:
            c = int(np.argmax(dist))
        chosen[i] = c
        np.subtract(x, x[c], out=d)
        d *= d
        np.subtract(y, y[c], out=e)
        e *= e
        d += e
        np.subtract(z, z[c], out=e)
        e *= e
        d += e
        np.minimum(dist, d, out=dist)
    return chosen


def resample(points: np.ndarray, n: int, method: str, rng: np.random.Generator) -> np.ndarray:
    """points [K, 3] -> [n, 3]. method "fps" or "random". With K < n every point is kept once and
    the rest are random repeats; with K = 0 the result is n zeros."""
    p = np.asarray(points, np.float32)
    k = len(p)
    if method not in ("fps", "random"):
        raise RimrError(f"stage2: sampling must be 'fps' or 'random', got {method!r}")
    if k == 0:
        return np.zeros((n, 3), np.float32)
    if k <= n:
        extra = rng.integers(k, size=n - k)
        return p[np.concatenate([rng.permutation(k), extra])]
    if method == "random":
        return p[rng.choice(k, n, replace=False)]
    pool = p
    if k > FPS_POOL_FACTOR * n:
        pool = p[np.sort(rng.choice(k, FPS_POOL_FACTOR * n, replace=False))]
    return pool[farthest_point_sample(pool, n, rng)]


def coarse_points(depth: np.ndarray, intrinsics: np.ndarray, poses: np.ndarray,
                  min_depth_m: float = 0.0) -> np.ndarray:
    """Union of the back-projected views: depth [V, H, W], intrinsics [3, 3], poses [V, 4, 4] ->
    world points [K, 3] float32."""
    pts = [depth_to_points(d, intrinsics, pose, min_depth_m) for d, pose in zip(depth, poses)]
    return np.concatenate(pts).astype(np.float32) if pts else np.zeros((0, 3), np.float32)


def augment_item(coarse: np.ndarray, gt: np.ndarray, box: np.ndarray, center: np.ndarray,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A random yaw (uniform) and, with probability 1/2, a mirror x -> -x, applied to centred clouds
    [K, 3] and to the world box [cx, cy, cz, l, w, h, yaw] about the vertical axis through `center`."""
    theta = rng.uniform(0.0, 2.0 * np.pi)
    mirror = rng.random() < 0.5
    m = yaw_pose(theta)[:3, :3]
    if mirror:
        m = m @ np.diag([-1.0, 1.0, 1.0])
    box = np.asarray(box, np.float64).copy()
    box[:3] = center + m @ (box[:3] - center)
    yaw = np.pi - box[6] if mirror else box[6]
    box[6] = (yaw + theta + np.pi) % (2 * np.pi) - np.pi
    turn = m.T.astype(np.float32)
    return (coarse @ turn).astype(np.float32), (gt @ turn).astype(np.float32), box.astype(np.float32)


class Stage2Dataset(Dataset):
    """Items {"coarse": [n, 3], "gt": [P, 3], "center": [3], "box": [7], "index": int,
    "num_coarse": int (back-projected points before resampling)}; clouds are world minus center.

    root: a generated dataset (GT depth) or a Stage-1 prediction folder (predicted depth).
    split: "train", "test" or None/"all". sampling: "fps" or "random". center: "coarse" (the mean of
    the coarse cloud: the object position stays unknown, as at inference) or "box" (the true object box
    centre, which leaks the object's position into the input).
    gt_points: resample the GT cloud to this many points (random, seeded), or None to keep all.
    Call `set_epoch(e)` to draw fresh random subsets each epoch; items are reproducible from
    (seed, index, epoch).
    augment: for training, turn each item by a random yaw about the vertical axis through `center`
    and mirror it at a vertical plane with probability 1/2, coarse, GT and box alike. The network sees
    no world frame, so a turned or mirrored sample is what a turned or mirrored scene and rig would
    give: each epoch shows every car in a new pose.
    """

    def __init__(self, root: str | Path, split: str | None = "train", n_points: int = 1024,
                 sampling: str = "fps", seed: int = 0, center: str = "coarse", gt_points: int | None = None,
                 verify: str = "quick", min_depth_m: float = 0.0, augment: bool = False):
        if center not in ("box", "coarse"):
            raise RimrError(f"stage2: center must be 'box' or 'coarse', got {center!r}")
        if sampling not in ("fps", "random"):
            raise RimrError(f"stage2: sampling must be 'fps' or 'random', got {sampling!r}")
        if not isinstance(n_points, int) or n_points < 1:
            raise RimrError(f"stage2: n_points must be a positive integer, got {n_points!r}")
        self.data = open_dataset(root, verify=verify, require=REQUIRED, reader="Stage 2")
        self.indices = self.data.indices(split)
        self.intrinsics = np.asarray(self.data.static("camera/intrinsics"), np.float64)
        self.n_points, self.sampling, self.seed, self.center = n_points, sampling, seed, center
        self.gt_points, self.min_depth_m, self.augment = gt_points, min_depth_m, bool(augment)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, item: int) -> dict:
        i = int(self.indices[item])
        d = self.data.read(i, ["camera/depth", "pose/sensor_to_world", "object/points", "object/box"])
        rng = item_rng(self.seed, i, self.epoch)
        union = coarse_points(d["camera/depth"], self.intrinsics, d["pose/sensor_to_world"], self.min_depth_m)
        box = np.asarray(d["object/box"], np.float32)
        if self.center == "box" or len(union) == 0:
            center = box[:3].copy()
        else:
            center = union.mean(axis=0).astype(np.float32)
        coarse = resample(union - center, self.n_points, self.sampling, rng) if len(union) else \
            np.zeros((self.n_points, 3), np.float32)
        gt = np.asarray(d["object/points"], np.float32) - center
        if self.gt_points is not None:
            gt = resample(gt, self.gt_points, "random", rng)
        if self.augment:
            coarse, gt, box = augment_item(coarse, gt, box, center, rng)
        return {"coarse": torch.from_numpy(np.ascontiguousarray(coarse, np.float32)),
                "gt": torch.from_numpy(np.ascontiguousarray(gt, np.float32)),
                "center": torch.from_numpy(center.astype(np.float32)),
                "box": torch.from_numpy(box),
                "index": i, "num_coarse": len(union)}
