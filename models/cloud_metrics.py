"""Point-cloud evaluation metrics (no gradients), for one pair of clouds in metres.

Conventions (printed beside every table by `rimr evaluate stage2`):
- Chamfer distance as in the 3DRIMR paper: mean nearest-neighbour Euclidean distance pred -> gt plus
  gt -> pred (not squared, not halved), metres.
- Voxel IoU: a world-aligned grid of cubes of edge `voxel_m` (voxel i spans [i v, (i + 1) v)); a voxel is
  occupied when at least one point falls in it; IoU = |V_pred & V_gt| / (|V_pred | V_gt| + 1e-6).
- F-score at threshold t: precision = share of predicted points whose nearest true point is closer
  than t, recall = share of true points whose nearest predicted point is closer than t,
  F = 2 P R / (P + R) (0 when both are 0).
Inputs are numpy arrays or torch tensors [N, 3]; computation is in float64 on the CPU.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from .cloud_losses import nearest_distances

#: the paper's epsilon in the IoU denominator
IOU_EPS = 1e-6


def _as_cloud(name: str, x) -> torch.Tensor:
    t = torch.as_tensor(np.asarray(x.detach().cpu() if isinstance(x, torch.Tensor) else x), dtype=torch.float64)
    if t.ndim != 2 or t.shape[1] != 3 or t.shape[0] == 0:
        raise ValueError(f"{name} must be a non-empty cloud [N, 3], got shape {tuple(t.shape)}")
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} has non-finite coordinates")
    return t


def _distances(pred, gt) -> tuple[np.ndarray, np.ndarray]:
    p, g = _as_cloud("pred", pred), _as_cloud("gt", gt)
    with torch.no_grad():
        d_pg, d_gp = nearest_distances(p[None], g[None])
    return d_pg[0].numpy(), d_gp[0].numpy()


def chamfer_m(pred, gt) -> float:
    """Chamfer distance of the paper (mean NN distance both ways, summed), in the clouds' units."""
    d_pg, d_gp = _distances(pred, gt)
    return float(d_pg.mean() + d_gp.mean())


def _voxel_keys(cloud: np.ndarray, voxel_m: float) -> np.ndarray:
    idx = np.floor(cloud / voxel_m).astype(np.int64)  # N 3
    return np.unique(idx, axis=0)


def voxel_iou(pred, gt, voxel_m: float) -> float:
    """Hard voxel IoU at edge `voxel_m` (see the module docstring)."""
    if not voxel_m > 0:
        raise ValueError(f"voxel size must be > 0, got {voxel_m}")
    vp = _voxel_keys(_as_cloud("pred", pred).numpy(), voxel_m)
    vg = _voxel_keys(_as_cloud("gt", gt).numpy(), voxel_m)
    both = np.concatenate([vp, vg])
    _, counts = np.unique(both, axis=0, return_counts=True)
    inter = int((counts == 2).sum())  # each set is unique already, so 2 means "in both"
    return inter / (counts.size + IOU_EPS)


def fscore_from_distances(d_pg: np.ndarray, d_gp: np.ndarray, threshold_m: float) -> float:
    """F-score at `threshold_m` from the two nearest-neighbour distance arrays."""
    precision = float((d_pg < threshold_m).mean())
    recall = float((d_gp < threshold_m).mean())
    return 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)


def fscore(pred, gt, threshold_m: float) -> float:
    """F-score at `threshold_m` (see the module docstring)."""
    d_pg, d_gp = _distances(pred, gt)
    return fscore_from_distances(d_pg, d_gp, threshold_m)


@dataclass(frozen=True)
class CloudScores:
    """All metrics of one pair: chamfer (m), IoU per voxel size (m), F-score per threshold (m)."""

    chamfer_m: float
    iou: dict[float, float] = field(default_factory=dict)
    fscore: dict[float, float] = field(default_factory=dict)


def score_cloud(pred, gt, voxel_sizes_m=(0.05, 0.1, 0.2), thresholds_m=(0.02, 0.05, 0.1)) -> CloudScores:
    """Chamfer, IoU at each voxel size and F-score at each threshold, with one neighbour search."""
    d_pg, d_gp = _distances(pred, gt)
    return CloudScores(
        chamfer_m=float(d_pg.mean() + d_gp.mean()),
        iou={float(v): voxel_iou(pred, gt, v) for v in voxel_sizes_m},
        fscore={float(t): fscore_from_distances(d_pg, d_gp, t) for t in thresholds_m},
    )


def summarize(scores: list[CloudScores]) -> dict:
    """Over samples: chamfer_m {mean, std, median}; iou / fscore {size or threshold: mean};
    iou_std / fscore_std {size or threshold: std}; count. Plain JSON-ready floats, keys as "%g" strings."""
    if not scores:
        raise ValueError("no samples to summarize")
    cd = np.array([s.chamfer_m for s in scores])
    out = {"count": len(scores),
           "chamfer_m": {"mean": float(cd.mean()), "std": float(cd.std()), "median": float(np.median(cd))}}
    for key in ("iou", "fscore"):
        out[key], out[key + "_std"] = {}, {}
        for k in getattr(scores[0], key):
            vals = np.array([getattr(s, key)[k] for s in scores])
            out[key][f"{k:g}"] = float(vals.mean())
            out[key + "_std"][f"{k:g}"] = float(vals.std())
    return out
