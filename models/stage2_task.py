"""The Stage-2 task for the generic GAN trainer (`models/trainer.py`), and inference helpers.

Losses (paper section III-C; `Stage2Config` holds the weights):
  D = 1/2 [(D(P_r, P_true) - 1)^2 + D(P_r, G(P_r))^2]                         (LSGAN)
  G = w_gan (D(P_r, G(P_r)) - 1)^2 + w_cd CD(G(P_r), P_true) + w_iou (1 - softIoU(G(P_r), P_true))
A variant without a discriminator drops the GAN terms, one without IoU drops the IoU term; the folding
variant adds w_cd * coarse_chamfer_weight * CD(coarse, P_true) for its coarse cloud (as PCN does).
Losses are computed in float32 even under autocast: nearest neighbours and voxel masses need it.

`BoxCloudDataset` is a synthetic stand-in with the Stage-2 item layout (noisy partial box surfaces ->
full box surfaces) for tests, benchmarks and smoke runs without generated data.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import Dataset

from .cloud_losses import chamfer_distance, lsgan_loss, soft_voxel_iou
from .config import Config
from .stage2 import Stage2Config, Variant, build_networks, get_variant


def generator_terms(out: dict[str, torch.Tensor], coarse: torch.Tensor, gt: torch.Tensor, cfg: Stage2Config,
                    variant: Variant, D: nn.Module | None) -> dict[str, torch.Tensor]:
    """Weighted generator loss terms (their sum is minimised): G_gan, G_chamfer, G_iou, G_chamfer_coarse."""
    pred = out["points"].float()  # B m 3
    gt = gt.float()
    terms = {"G_chamfer": cfg.chamfer_weight * chamfer_distance(pred, gt).mean()}
    if "coarse" in out:
        cd_coarse = chamfer_distance(out["coarse"].float(), gt).mean()
        terms["G_chamfer_coarse"] = cfg.chamfer_weight * cfg.coarse_chamfer_weight * cd_coarse
    if variant.iou_loss:
        iou = soft_voxel_iou(pred, gt, cfg.iou_voxel_m, sharpness=cfg.iou_sharpness, mass_gain=cfg.iou_mass_gain)
        terms["G_iou"] = cfg.iou_weight * (1.0 - iou).mean()
    if variant.adversarial:
        if D is None:
            raise ValueError(f"variant {variant.name!r} is adversarial but no discriminator was given")
        terms["G_gan"] = cfg.gan_weight * lsgan_loss(D(coarse, out["points"]).float(), real=True)
    return terms


def discriminator_terms(D: nn.Module, coarse: torch.Tensor, gt: torch.Tensor, fake: torch.Tensor
                        ) -> dict[str, torch.Tensor]:
    """LSGAN discriminator terms, each halved as in pix2pix: D_real, D_fake."""
    return {"D_real": 0.5 * lsgan_loss(D(coarse, gt).float(), real=True),
            "D_fake": 0.5 * lsgan_loss(D(coarse, fake.detach()).float(), real=False)}


class Stage2Task:
    """Trainer task: coarse union of back-projected views -> dense cloud (see the module docstring)."""

    def __init__(self, config: Config, data_info: dict[str, Any] | None = None):
        self.cfg: Stage2Config = config.task
        self.variant = get_variant(self.cfg.variant)
        self.data_info = dict(data_info or {})

    def build_networks(self) -> dict[str, nn.Module]:
        G, D = build_networks(self.variant, self.cfg)
        return {"G": G} if D is None else {"G": G, "D": D}

    def set_input(self, batch: dict[str, Any], device: torch.device) -> None:
        self.coarse = batch["coarse"].to(device, torch.float32, non_blocking=True)  # B n 3
        self.gt = batch["gt"].to(device, torch.float32, non_blocking=True)  # B P 3

    def forward(self, G: nn.Module) -> None:
        self.out = G(self.coarse)

    def d_losses(self, D: nn.Module) -> dict[str, torch.Tensor]:
        return discriminator_terms(D, self.coarse, self.gt, self.out["points"])

    def g_losses(self, D: nn.Module | None) -> dict[str, torch.Tensor]:
        return generator_terms(self.out, self.coarse, self.gt, self.cfg, self.variant, D)

    def snapshot(self) -> np.ndarray | None:
        from .cloud_figures import render_cloud_rows
        k = min(self.cfg.snapshot_samples, self.coarse.shape[0])
        rows = [{"input": self.coarse[i].detach().cpu().numpy(),
                 "output": self.out["points"][i].detach().float().cpu().numpy(),
                 "gt": self.gt[i].detach().cpu().numpy()} for i in range(k)]
        return render_cloud_rows(rows)


def make_task(config: Config, data_info: dict[str, Any]) -> Stage2Task:
    """The `task_factory` handed to `Trainer`."""
    return Stage2Task(config, data_info)


def generator_from_checkpoint(ckpt: dict[str, Any], device: torch.device | str = "cpu") -> tuple[nn.Module, Config]:
    """Rebuild G_p2p (eval mode) and the config from a loaded trainer checkpoint (`trainer.load_checkpoint`)."""
    from rimr.simulator.errors import RimrError
    if ckpt.get("stage") != "stage2":
        raise RimrError(f"checkpoint is for stage {ckpt.get('stage')!r}, not 'stage2'")
    config = Config.from_dict(ckpt["config"], "checkpoint")
    G, _ = build_networks(get_variant(config.task.variant), config.task)
    G.load_state_dict(ckpt["models"]["G"])
    return G.to(device).eval(), config


@torch.no_grad()
def predict_clouds(G: nn.Module, coarse: torch.Tensor) -> torch.Tensor:
    """Dense clouds [B, m, 3] for coarse clouds [B, n, 3] (G in eval mode, float32)."""
    return G(coarse.float())["points"].float()


# ----------------------------------------------------------------------------------- synthetic data
def _box_surface(rng: np.random.Generator, dims: np.ndarray, count: int, faces: np.ndarray | None = None) -> np.ndarray:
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
        gt = _box_surface(rng, dims, self.p) @ rot.T
        faces = np.zeros(6)
        faces[rng.choice(6, size=3, replace=False)] = 1
        n_out = int(round(self.outlier_share * self.n))
        coarse = _box_surface(rng, dims, self.n - n_out, faces) + rng.normal(0, self.noise_m, (self.n - n_out, 3))
        coarse = np.concatenate([coarse, rng.uniform(-0.6, 0.6, (n_out, 3)) * dims]) @ rot.T
        return {"coarse": torch.from_numpy(coarse.astype(np.float32)), "gt": torch.from_numpy(gt.astype(np.float32)),
                "center": torch.zeros(3), "box": torch.tensor([0, 0, 0, *dims, yaw], dtype=torch.float32),
                "index": index}
