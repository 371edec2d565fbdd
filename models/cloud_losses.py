"""Differentiable point-cloud losses in pure torch (CPU or GPU, no compiled extensions).

- `nearest_distances` / `chamfer_distance`: Euclidean nearest-neighbour distances found with a chunked
  `torch.cdist`, so the full N x M matrix never has to live in memory (16k x 16k points would be 1 GiB).
  The search runs without autograd; the distances are then recomputed from the gathered nearest
  points, which gives the same gradient as differentiating the min and keeps the graph O(N + M).
- `soft_voxel_iou`: points splatted trilinearly into a world-aligned voxel grid (voxel centres at
  (i + 1/2) * voxel), occupancy 1 - exp(-k * mass), IoU with the product t-norm. With `sharpness`
  gamma -> infinity the per-axis splat weights tend to nearest-voxel assignment and with `mass_gain`
  k -> infinity occupancies tend to 0/1, so the soft IoU tends to the hard IoU of `cloud_metrics`.
"""
from __future__ import annotations

import torch

#: elements per chunk of the distance matrix (float32: 16 MiB)
DEFAULT_CHUNK_ELEMENTS = 1 << 22

#: voxel indices are clamped to +-2**19 so the packed 3 x 20-bit key of a voxel fits in int64
_INDEX_LIMIT = (1 << 19) - 1


def _check_cloud(name: str, x: torch.Tensor) -> None:
    if x.ndim != 3 or x.shape[-1] != 3 or x.shape[1] == 0:
        raise ValueError(f"{name} must be a batch of clouds [B, N>0, 3], got shape {tuple(x.shape)}")


@torch.no_grad()
def nearest_indices(a: torch.Tensor, b: torch.Tensor, chunk_elements: int = DEFAULT_CHUNK_ELEMENTS
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices of nearest neighbours both ways: a [B, N, 3], b [B, M, 3] -> (idx_ab [B, N], idx_ba [B, M]).

    idx_ab[b, i] indexes the point of `b` nearest to a[b, i]; idx_ba likewise into `a`. One pass over
    chunks of `a`, keeping a running minimum for the b -> a direction.
    """
    _check_cloud("a", a)
    _check_cloud("b", b)
    bsz, n, _ = a.shape
    m = b.shape[1]
    rows = max(1, chunk_elements // max(1, bsz * m))
    idx_ab = torch.empty(bsz, n, dtype=torch.long, device=a.device)
    best_ba = torch.full((bsz, m), float("inf"), dtype=a.dtype, device=a.device)
    idx_ba = torch.zeros(bsz, m, dtype=torch.long, device=a.device)
    for start in range(0, n, rows):
        stop = min(n, start + rows)
        # squared distances by direct differences would be exact but 3x the memory; cdist's matrix
        # product form loses a little precision, which only matters for ties (distances are recomputed)
        d = torch.cdist(a[:, start:stop], b)  # B c M
        idx_ab[:, start:stop] = d.argmin(dim=2)
        dmin, arg = d.min(dim=1)  # B M
        better = dmin < best_ba
        best_ba = torch.where(better, dmin, best_ba)
        idx_ba = torch.where(better, arg + start, idx_ba)
    return idx_ab, idx_ba


def _safe_norm(v: torch.Tensor) -> torch.Tensor:
    """Euclidean norm over the last axis with a zero (not NaN) gradient at the origin."""
    sq = (v * v).sum(-1)
    # sqrt's derivative is infinite at 0; take it on a clamped copy and pick exact zeros where sq == 0
    return torch.where(sq > 0, torch.sqrt(sq.clamp_min(1e-30)), torch.zeros_like(sq))


def nearest_distances(a: torch.Tensor, b: torch.Tensor, chunk_elements: int = DEFAULT_CHUNK_ELEMENTS
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest-neighbour Euclidean distances both ways: (d_ab [B, N], d_ba [B, M]), differentiable."""
    idx_ab, idx_ba = nearest_indices(a.detach(), b.detach(), chunk_elements)
    near_b = torch.gather(b, 1, idx_ab.unsqueeze(-1).expand(-1, -1, 3))  # B N 3
    near_a = torch.gather(a, 1, idx_ba.unsqueeze(-1).expand(-1, -1, 3))  # B M 3
    return _safe_norm(a - near_b), _safe_norm(b - near_a)


def chamfer_distance(pred: torch.Tensor, gt: torch.Tensor, chunk_elements: int = DEFAULT_CHUNK_ELEMENTS
                     ) -> torch.Tensor:
    """Chamfer distance of the paper per cloud: mean NN distance pred->gt plus gt->pred. [B] (units of input)."""
    d_pg, d_gp = nearest_distances(pred, gt, chunk_elements)
    return d_pg.mean(dim=1) + d_gp.mean(dim=1)


def _splat_weights(frac: torch.Tensor, sharpness: float) -> torch.Tensor:
    """Weight of the upper neighbour per axis from the fractional position frac in [0, 1).

    sharpness 1 is trilinear; larger values push the weight to the nearer voxel centre.
    """
    if sharpness == 1.0:
        return frac
    # f**g / (f**g + (1-f)**g) written as a sigmoid of a scaled log-odds, stable at f = 0 or 1
    logit = torch.log(frac.clamp_min(1e-12)) - torch.log((1.0 - frac).clamp_min(1e-12))
    return torch.sigmoid(sharpness * logit)


def _splat(points: torch.Tensor, voxel_m: float, sharpness: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Corner voxel keys [N*8] (int64) and weights [N*8] of the splat of points [N, 3]."""
    u = points / voxel_m - 0.5  # voxel centres on the integer lattice
    base = torch.floor(u.detach())
    w_hi = _splat_weights(u - base, sharpness)  # N 3
    base = base.long().clamp(-_INDEX_LIMIT, _INDEX_LIMIT - 1)
    keys, weights = [], []
    for corner in range(8):
        offs = torch.tensor([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1], device=points.device)
        w = torch.where(offs.bool(), w_hi, 1.0 - w_hi).prod(dim=1)  # N
        idx = base + offs + (1 << 19)  # N 3, non-negative, < 2**20
        keys.append((idx[:, 0] << 40) | (idx[:, 1] << 20) | idx[:, 2])
        weights.append(w)
    return torch.cat(keys), torch.cat(weights)


def soft_voxel_iou(pred: torch.Tensor, gt: torch.Tensor, voxel_m: float, *, sharpness: float = 1.0,
                   mass_gain: float = 1.0, eps: float = 1e-6) -> torch.Tensor:
    """Differentiable voxel IoU per cloud pair: pred [B, N, 3], gt [B, M, 3] -> [B] in [0, 1].

    Each point puts unit mass on the 8 voxel centres around it (trilinear weights, sharpened by
    `sharpness`); a voxel's occupancy is 1 - exp(-mass_gain * mass). IoU = sum(o_p o_g) /
    (sum(o_p + o_g - o_p o_g) + eps). Only occupied voxels are stored (sorted unique keys), so the
    cost is O((N + M) log(N + M)) whatever the extent of the clouds. Gradients flow to both clouds.
    """
    _check_cloud("pred", pred)
    _check_cloud("gt", gt)
    if pred.shape[0] != gt.shape[0]:
        raise ValueError(f"batch sizes differ: pred {pred.shape[0]}, gt {gt.shape[0]}")
    if not voxel_m > 0 or not sharpness >= 1.0 or not mass_gain > 0:
        raise ValueError(f"need voxel_m > 0, sharpness >= 1, mass_gain > 0; got {voxel_m}, {sharpness}, {mass_gain}")
    out = []
    for b in range(pred.shape[0]):
        kp, wp = _splat(pred[b], voxel_m, sharpness)
        kg, wg = _splat(gt[b], voxel_m, sharpness)
        uniq, inv = torch.unique(torch.cat([kp, kg]), return_inverse=True)
        mass_p = torch.zeros(uniq.numel(), dtype=pred.dtype, device=pred.device).index_add(0, inv[:kp.numel()], wp)
        mass_g = torch.zeros(uniq.numel(), dtype=gt.dtype, device=gt.device).index_add(0, inv[kp.numel():], wg)
        occ_p = -torch.expm1(-mass_gain * mass_p)
        occ_g = -torch.expm1(-mass_gain * mass_g)
        inter = (occ_p * occ_g).sum()
        union = (occ_p + occ_g - occ_p * occ_g).sum()
        out.append(inter / (union + eps))
    return torch.stack(out)


def lsgan_loss(score: torch.Tensor, real: bool) -> torch.Tensor:
    """Least-squares GAN loss: mean (score - target)^2 with target 1 for real, 0 for fake."""
    target = torch.ones_like(score) if real else torch.zeros_like(score)
    return torch.mean((score - target) ** 2)
