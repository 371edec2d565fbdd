"""Stage-2 networks of 3DRIMR: G_p2p (coarse cloud -> dense cloud), D_p2p (two-stream critic), variants.

G_p2p (paper section III-C, after PCN): two stacked PointNet blocks - a shared MLP 3-128-256 and a
max-pool give a global feature that is concatenated to every point feature; a second shared MLP
512-1024 and a max-pool give the final global feature g_f [B, 1024] - then a decoder of three fully
connected layers expands g_f to m x 3 points. D_p2p runs the coarse input and a real or generated cloud
through two encoders of the same architecture, concatenates the two global features and scores them
with two fully connected layers (no sigmoid: the loss is LSGAN's mean squared error).

Variants (`VARIANTS`, `get_variant`) are trained and evaluated by the same task code and differ only in
the decoder and in which loss terms are on.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from .config import ConfigError


@dataclass(frozen=True)
class Stage2Config:
    """The `[task]` table of a Stage-2 config: variant, network sizes, loss weights.

    Defaults are the paper's (n = m = 1024*, PCN widths, G = GAN + 100 Chamfer + 10 (1 - IoU)); starred
    values are not stated in the paper and were chosen here.
    """

    #: which method (see VARIANTS); the CLI's --variant sets it
    variant: str = "3drimr"
    #: points fed to the encoder (the coarse cloud is resampled to this many)
    n_points: int = 1024
    #: points produced by the generator
    m_points: int = 1024
    #: ground-truth points per training item (random subset of the sample's GT cloud; 0 = all)
    gt_points: int = 2048
    #: where clouds are centred: "coarse" (the mean of the coarse input: no ground truth enters the
    #: input, as at inference on real captures) or "box" (the true object box centre, which leaks the
    #: object's position into the input); metrics do not depend on it (the same shift for all clouds)
    center: str = "coarse"
    #: our option: train on randomly turned (yaw) and mirrored items (dataset.stage2.augment_item);
    #: off in the paper preset
    augment: bool = False
    #: our option: G turns each coarse cloud into its own ground-plane frame (principal axis of the
    #: points' x, y; see `canonical_yaw`), runs there, and turns its output back; off = the paper
    canonical_yaw: bool = False
    #: first shared MLP (ends in the point-feature width)
    mlp1: tuple[int, ...] = (128, 256)
    #: second shared MLP on [point feature, global feature] (ends in the global-feature width)
    mlp2: tuple[int, ...] = (512, 1024)
    #: hidden widths of the fully connected decoder (three FC layers in all)
    fc_hidden: tuple[int, ...] = (1024, 1024)
    #: normalisation between decoder FC layers*: "batch", "layer" or "none" (LayerNorm: its statistics
    #: do not depend on the batch of 4-8 clouds; the measurements behind it are in docs/results)
    norm: str = "layer"
    #: hidden width of D_p2p's scoring head (two FC layers in all)
    d_hidden: int = 512
    #: folding decoder: an FC decoder gives fold_coarse_points, each unfolded into a fold_grid x fold_grid
    #: patch, so it outputs fold_coarse_points * fold_grid**2 points (m_points is for the FC decoder)
    fold_coarse_points: int = 256
    fold_grid: int = 4
    #: half-width in metres of the 2-D patch folded around each coarse point
    fold_scale_m: float = 0.2
    #: hidden widths of the folding MLP
    fold_hidden: tuple[int, ...] = (512, 512)
    #: loss weights (paper: 1, 100, 10); a variant switches the GAN or IoU term off
    gan_weight: float = 1.0
    chamfer_weight: float = 100.0
    iou_weight: float = 10.0
    #: folding decoder only: weight of the coarse cloud's Chamfer term relative to chamfer_weight (PCN)
    coarse_chamfer_weight: float = 1.0
    #: soft-IoU voxel edge in metres*, splat sharpness (1 = trilinear) and occupancy gain k in 1 - exp(-k m)
    iou_voxel_m: float = 0.1
    iou_sharpness: float = 1.0
    iou_mass_gain: float = 1.0
    #: samples drawn in each PNG snapshot
    snapshot_samples: int = 2

    def __post_init__(self):
        if self.variant not in VARIANTS:
            raise ConfigError(f"task.variant {self.variant!r} is unknown; known: {', '.join(VARIANTS)}")
        for name in ("n_points", "m_points", "d_hidden", "fold_coarse_points", "fold_grid",
                     "snapshot_samples"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"task.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("mlp1", "mlp2", "fc_hidden", "fold_hidden"):
            v = tuple(int(x) for x in getattr(self, name))
            if not v or min(v) < 1:
                raise ConfigError(f"task.{name} must be a non-empty list of positive widths, got {getattr(self, name)}")
            object.__setattr__(self, name, v)
        if self.norm not in ("batch", "layer", "none"):
            raise ConfigError(f"task.norm must be 'batch', 'layer' or 'none', got {self.norm!r}")
        for name in ("fold_scale_m", "iou_voxel_m", "iou_mass_gain"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"task.{name} must be > 0, got {getattr(self, name)}")
        for name in ("gan_weight", "chamfer_weight", "iou_weight", "coarse_chamfer_weight"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"task.{name} must be >= 0, got {getattr(self, name)}")
        if self.center not in ("coarse", "box"):
            raise ConfigError(f"task.center must be 'coarse' or 'box', got {self.center!r}")
        if self.gt_points < 0:
            raise ConfigError(f"task.gt_points must be >= 0 (0 = all), got {self.gt_points}")
        if not self.iou_sharpness >= 1:
            raise ConfigError(f"task.iou_sharpness must be >= 1, got {self.iou_sharpness}")


def _shared_mlp(widths: tuple[int, ...], c_in: int) -> nn.Sequential:
    """1x1 convolutions over points with ReLU between (none after the last, as in PCN)."""
    layers: list[nn.Module] = []
    for i, w in enumerate(widths):
        layers.append(nn.Conv1d(c_in, w, 1))
        if i < len(widths) - 1:
            layers.append(nn.ReLU(inplace=True))
        c_in = w
    return nn.Sequential(*layers)


class PointNetEncoder(nn.Module):
    """Two stacked PointNet blocks: [B, N, 3] -> global feature [B, mlp2[-1]]."""

    def __init__(self, cfg: Stage2Config):
        super().__init__()
        self.block1 = _shared_mlp(cfg.mlp1, 3)
        self.block2 = _shared_mlp(cfg.mlp2, 2 * cfg.mlp1[-1])
        self.out_features = cfg.mlp2[-1]

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        f = self.block1(points.transpose(1, 2))  # B C1 N
        g = f.max(dim=2, keepdim=True)[0]  # B C1 1
        f = torch.cat([f, g.expand_as(f)], dim=1)  # B 2C1 N
        return self.block2(f).max(dim=2)[0]  # B C2


def _norm(kind: str, width: int) -> nn.Module:
    return {"batch": lambda: nn.BatchNorm1d(width), "layer": lambda: nn.LayerNorm(width),
            "none": nn.Identity}[kind]()


def _fc_stack(c_in: int, hidden: tuple[int, ...], c_out: int, norm: str) -> nn.Sequential:
    layers: list[nn.Module] = []
    for w in hidden:
        layers += [nn.Linear(c_in, w), _norm(norm, w), nn.ReLU(inplace=True)]
        c_in = w
    layers.append(nn.Linear(c_in, c_out))
    return nn.Sequential(*layers)


class FCDecoder(nn.Module):
    """Three fully connected layers: global feature [B, C] -> points [B, m, 3]."""

    def __init__(self, c_in: int, m_points: int, cfg: Stage2Config):
        super().__init__()
        self.m = m_points
        self.fc = _fc_stack(c_in, cfg.fc_hidden, 3 * m_points, cfg.norm)

    def forward(self, g: torch.Tensor) -> torch.Tensor:
        return self.fc(g).view(-1, self.m, 3)  # B m 3


class FoldingDecoder(nn.Module):
    """Coarse-to-fine decoder (PCN-style): FC coarse points, then a g x g patch folded around each.

    Returns (fine [B, c g^2, 3], coarse [B, c, 3]) for c = fold_coarse_points; the coarse cloud gets its
    own Chamfer term.
    """

    def __init__(self, c_in: int, cfg: Stage2Config):
        super().__init__()
        g = cfg.fold_grid
        self.coarse = FCDecoder(c_in, cfg.fold_coarse_points, cfg)
        lin = torch.linspace(-cfg.fold_scale_m, cfg.fold_scale_m, g)
        grid = torch.stack(torch.meshgrid(lin, lin, indexing="ij"), dim=-1).reshape(1, g * g, 2)  # 1 g^2 2
        self.register_buffer("grid", grid, persistent=False)
        self.fold = _shared_mlp(cfg.fold_hidden + (3,), c_in + 2 + 3)
        self.g2 = g * g

    def forward(self, gfeat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        coarse = self.coarse(gfeat)  # B mc 3
        b, mc, _ = coarse.shape
        centres = coarse.unsqueeze(2).expand(b, mc, self.g2, 3).reshape(b, mc * self.g2, 3)  # B m 3
        grid = self.grid.expand(b * mc, -1, -1).reshape(b, mc * self.g2, 2)  # B m 2
        feat = gfeat.unsqueeze(1).expand(b, mc * self.g2, gfeat.shape[1])  # B m C
        x = torch.cat([feat, grid, centres], dim=2).transpose(1, 2)  # B C+5 m
        fine = centres + self.fold(x).transpose(1, 2)  # B m 3
        return fine, coarse


def canonical_yaw(coarse: torch.Tensor) -> torch.Tensor:
    """Rotations R [B, 3, 3] about z that put each cloud [B, n, 3] into its own ground-plane frame:
    `coarse @ R` has the principal axis of its (x, y) along +x, signed so that the third moment along
    it is >= 0 (a deterministic choice between the two ends); `p @ R.T` turns points back.

    The axis of the 2 x 2 covariance is at 1/2 atan2(2 c_xy, c_xx - c_yy). A car's footprint is long,
    so the axis is its length direction even with outliers; a cloud without a direction (a disc, a
    point) gets some fixed rotation, which is harmless: the network sees it either way.
    """
    xy = coarse[..., :2].float()
    xy = xy - xy.mean(dim=1, keepdim=True)
    cxx, cyy, cxy = (xy[..., 0] ** 2).mean(1), (xy[..., 1] ** 2).mean(1), (xy[..., 0] * xy[..., 1]).mean(1)
    a = 0.5 * torch.atan2(2 * cxy, cxx - cyy)  # B
    t = xy[..., 0] * torch.cos(a)[:, None] + xy[..., 1] * torch.sin(a)[:, None]
    a = torch.where((t ** 3).sum(1) < 0, a + math.pi, a)
    c, s = torch.cos(a), torch.sin(a)
    zero, one = torch.zeros_like(a), torch.ones_like(a)
    rot = torch.stack([torch.stack([c, -s, zero], -1), torch.stack([s, c, zero], -1),
                       torch.stack([zero, zero, one], -1)], 1)  # B 3 3, columns = the frame's axes
    return rot.to(coarse.dtype)


class GeneratorP2P(nn.Module):
    """G_p2p: coarse cloud [B, n, 3] -> {"points": [B, m, 3]} (+ "coarse" [B, m', 3] for folding).

    With `cfg.canonical_yaw` the networks work in each input's own frame (`canonical_yaw`); inputs and
    outputs stay in the caller's frame."""

    def __init__(self, cfg: Stage2Config, decoder: str = "fc"):
        super().__init__()
        self.canonical = cfg.canonical_yaw
        self.encoder = PointNetEncoder(cfg)
        if decoder == "fc":
            self.decoder = FCDecoder(self.encoder.out_features, cfg.m_points, cfg)
        elif decoder == "folding":
            self.decoder = FoldingDecoder(self.encoder.out_features, cfg)
        else:
            raise ValueError(f"unknown decoder {decoder!r}; known: fc, folding")
        self.decoder_kind = decoder

    def forward(self, coarse: torch.Tensor) -> dict[str, torch.Tensor]:
        rot = canonical_yaw(coarse).detach() if self.canonical else None
        out = self.decoder(self.encoder(coarse if rot is None else coarse @ rot))
        out = {"points": out[0], "coarse": out[1]} if self.decoder_kind == "folding" else {"points": out}
        if rot is not None:
            out = {k: v @ rot.transpose(1, 2).to(v.dtype) for k, v in out.items()}
        return out


class DiscriminatorP2P(nn.Module):
    """D_p2p: (coarse [B, n, 3], cloud [B, m, 3]) -> score [B] (LSGAN: real -> 1, fake -> 0)."""

    def __init__(self, cfg: Stage2Config):
        super().__init__()
        self.enc_input = PointNetEncoder(cfg)
        self.enc_cloud = PointNetEncoder(cfg)
        c = self.enc_input.out_features + self.enc_cloud.out_features
        self.head = nn.Sequential(nn.Linear(c, cfg.d_hidden), nn.LeakyReLU(0.2, inplace=True),
                                  nn.Linear(cfg.d_hidden, 1))

    def forward(self, coarse: torch.Tensor, cloud: torch.Tensor) -> torch.Tensor:
        f = torch.cat([self.enc_input(coarse), self.enc_cloud(cloud)], dim=1)  # B 2C
        return self.head(f).squeeze(1)  # B


@dataclass(frozen=True)
class Variant:
    """One Stage-2 method: which decoder, and which loss terms are on (weights come from the config)."""

    name: str
    decoder: str
    adversarial: bool
    iou_loss: bool
    summary: str


VARIANTS: dict[str, Variant] = {v.name: v for v in (
    Variant("3drimr", "fc", True, True, "the paper: GAN + 100 Chamfer + 10 (1 - IoU), FC decoder"),
    Variant("dpn", "fc", False, True, "Double-PointNet baseline: no discriminator"),
    Variant("cln", "fc", True, False, "Chamfer-loss baseline: no IoU term"),
    Variant("fold", "folding", False, True,
            "ours: no discriminator (as in the authors' R2P) and a PCN-style coarse-to-fine folding decoder "
            "(fold_coarse_points x fold_grid**2 output points)"),
)}


def get_variant(name: str) -> Variant:
    """Look up a variant by name; KeyError lists the known ones."""
    try:
        return VARIANTS[name]
    except KeyError:
        raise KeyError(f"unknown Stage-2 variant {name!r}; known: {', '.join(VARIANTS)}") from None


def build_networks(variant: Variant, cfg: Stage2Config) -> tuple[GeneratorP2P, DiscriminatorP2P | None]:
    """The generator and, for adversarial variants, the discriminator."""
    return GeneratorP2P(cfg, variant.decoder), (DiscriminatorP2P(cfg) if variant.adversarial else None)
