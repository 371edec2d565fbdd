"""Stage 1 of 3DRIMR, the task: losses, prediction and snapshots of G_r2i for the trainer (paper section III-B).

Depth is handled normalised, d / max_depth_m in [0, 1], 0 = no surface (the sigmoid output). Losses:
D = LSGAN, mean of MSE(D(cube, real), 1) and MSE(D(cube, fake), 0); G = gan_weight * MSE(D(cube,
fake), 1) + l1_weight * |fake - real| + perceptual_weight * L_p(fake, real) (paper: 1, 1000, 20).

Foreground head (our option `task.foreground_head`, off in the paper preset). With one sigmoid
channel, "no surface" is depth 0, so wherever G is unsure whether a pixel is object or background
(every silhouette, every faint part) the L1 optimum is a blend between 0 and the object's depth: a
point floating in front of the object. Such points decide closest-point ranging and land in Stage 2's
coarse cloud. With the head, layer 9 gives two channels: depth d in [0, 1] (sigmoid) and a foreground
logit f. Losses: l1_weight * mean(|d - real| over true-surface pixels, 0 elsewhere) (the paper's L1 on
the pixels where depth is defined) + foreground_weight * BCE(f, real > 0) + the GAN and perceptual
terms on the composite d * sigmoid(f), which D and VGG see as the depth image. A prediction is d where
f > 0 (probability 1/2), else no surface: depth and the decision to draw a surface no longer mix.

Mirror augmentation (our option `task.mirror_augment`, off in the paper preset). The scene mirrored
about the sensor's x = 0 plane is another valid scene, and for a mirror-symmetric rig its cube is the
cube mirrored in azimuth (`processing.azimuth_mirror_index`) and its depth image the left-right flip
(`processing.mirror_asymmetry` says when that holds and checks the rig). Each training item is
replaced by its mirror with probability 1/2, at the data's resolution, before pooling and resizing
(mirroring does not commute with either); the draws come from the trainer's per-step generator, so a
resumed run repeats them. Learning curves and inference see the data as it is; the training snapshots
(`images/`) show the batch as trained on, mirrored items included.

Test-time mirror (our option `task.test_time_mirror`, an inference setting of predict and evaluate, off
in the paper preset). Under the same rig condition, G sees the view twice: the cube, and its azimuth
mirror (the mirrored scene), whose output is flipped back left-right. Two estimates of one view
whose errors are not the same (G is not mirror-equivariant) are combined: without the foreground head
the two depth outputs are averaged; with it, the foreground probability is the mean of the two
sigmoid(f), a pixel is surface where that mean exceeds 1/2, and its depth is the mean of the two depths
weighted by their probabilities (a depth whose own branch says "no surface" is untrained there and
pulls the result only as much as its probability). Without the head, a branch at 0 ("no surface")
and one at the object's depth average to a point in between, the blend the head exists to avoid; no
plan uses the mirror without the head. The learning curves during training use the single pass.
Exact at the output's resolution up to the output resize: G's target is the camera image resized with
the pixel at each output pixel's centre, which maps to its mirror only when that resize is symmetric
(an integer ratio k that is odd; for an even k the sampled column is 1/k of an output pixel off the
mirror's, e.g. a quarter for 256 -> 64).

Test-time range shift (our option `task.test_time_range_shift` = k, an inference setting, 0 = off as
in the paper). G also sees the cube with every return moved k range bins of the data nearer and k
farther (the bins that come in repeat the edge bin: `shift_range`), and the depth of each of those
outputs is moved back by k bins' range (k * c fs / (2 slope N), the rig's bin, so the rig is needed).
With the mirror, each of the three cubes is also seen mirrored: 2 or 6 passes. All passes are
combined as the mirror's two are (`combined`). A pure radial move of every return is what the cube
shift is; the depth image holds z-depth, which a radial move of D changes by D cos(theta) at a pixel
theta off the optical axis: treating it as D errs by D (1 - cos theta), of opposite signs for the
nearer and farther pass, so their mean cancels it to first order (up to unequal foreground weights).
The shifted cubes are scenes the training set holds only approximately (a car moved radially keeps
its angular size here): the setting is chosen on a val split, not derived.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from matplotlib import colormaps
from torch import nn

from rimr.dataset.processing import azimuth_mirror_index, mirror_asymmetry, range_axis_m
from rimr.dataset.processing_torch import radar_cube
from rimr.dataset.stage1 import Stage1Dataset, normalize_cube
from rimr.simulator.radar.rig import Rig

from .config import Config, ConfigError
from .depth_filter import drop_flying_pixels
from .perceptual import PerceptualLoss
from .task import GanTask
from .stage1_networks import (FOREGROUND_BIAS_INIT, OUTPUT_BIAS_INIT, DiscriminatorR2I, GeneratorR2I, Stage1Config,
                              init_weights, orient_cube)


def resize_depth(depth: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """[B, H, W] metric depth -> [B, h, w], each output pixel the input pixel at its centre (0 stays 0)."""
    if tuple(depth.shape[-2:]) == tuple(size):
        return depth
    return F.interpolate(depth[:, None], size=size, mode="nearest-exact")[:, 0]


def combined(outputs: list[torch.Tensor]) -> torch.Tensor:
    """Several outputs [B, 1 or 2, H, W] of G for one view -> one (see "Test-time mirror"): the mean of
    depth-only outputs; for the foreground head, [depth weighted by foreground probability, logit of
    the mean probability]."""
    if outputs[0].shape[1] == 1:
        return sum(outputs) / len(outputs)
    probs = [torch.sigmoid(o[:, 1:]) for o in outputs]
    depth = sum(p * o[:, :1] for p, o in zip(probs, outputs)) / sum(probs).clamp_min(1e-12)
    return torch.cat([depth, torch.logit(sum(probs) / len(probs), eps=1e-7)], 1)


def shift_range(cube: torch.Tensor, bins: int) -> torch.Tensor:
    """[..., R] cubes with every return moved `bins` range bins farther (nearer where negative); the
    bins that come in repeat the edge bin they come in at."""
    n = cube.shape[-1]
    if not -n < bins < n:
        raise ValueError(f"a range shift of {bins} bins needs more than {abs(bins)} range bins, got {n}")
    if bins > 0:
        return torch.cat([cube[..., :1].expand(*cube.shape[:-1], bins), cube[..., :-bins]], -1)
    if bins < 0:
        return torch.cat([cube[..., -bins:], cube[..., -1:].expand(*cube.shape[:-1], -bins)], -1)
    return cube


class Stage1Task(GanTask):
    """The Stage-1 GAN task for `models.trainer.Trainer`.

    data_info: {"cube_shape": [Az, El, R], "image_size": [H, W]} of the dataset (`data_info`).
    rig: the data's rig, needed only for batches of IF samples (cube_maker = "device").
    losses: False for inference (no VGG weights are read).
    """

    def __init__(self, config: Config, data_info: dict[str, Any], rig: Rig | None = None,
                 losses: bool = True) -> None:
        self.config = config
        self.cfg: Stage1Config = config.task
        self.rig = rig
        self.data_cube = tuple(int(v) for v in data_info["cube_shape"])
        self.image_size = tuple(int(v) for v in data_info["image_size"])
        self.net_cube = self.cfg.network_cube_shape(self.data_cube)
        self.out_size = self.image_size if self.cfg.output_size == (0, 0) else tuple(self.cfg.output_size)
        self.perceptual = PerceptualLoss(self.cfg.perceptual_backbone, self.cfg.perceptual_layers) \
            if losses and self.cfg.perceptual_weight > 0 else PerceptualLoss("off")
        for key, needed in (("mirror_augment", losses and self.cfg.mirror_augment),  # training only
                            ("test_time_mirror", self.cfg.test_time_mirror)):
            problem = needed and ("the task was built without the data's rig" if rig is None
                                  else mirror_asymmetry(rig))
            if problem:  # the rig must map a mirrored scene to a mirrored cube
                name = "" if rig is None else f" of rig {rig.name!r}"
                raise ConfigError(f"task.{key} needs a mirror-symmetric rig, but {problem}{name}")
        if self.cfg.test_time_range_shift and rig is None:
            raise ConfigError("task.test_time_range_shift needs the data's rig (the size of its range bins)")

    def build_networks(self) -> dict[str, nn.Module]:
        G = GeneratorR2I(self.cfg, self.net_cube, self.out_size)
        D = DiscriminatorR2I(self.cfg, self.net_cube, self.out_size)
        init_weights(G)
        init_weights(D)
        # Most pixels are background (depth 0): start the output near 0 instead of sigmoid(0) = 0.5,
        # i.e. half the maximum depth everywhere, which the first hundreds of steps would spend undoing.
        if G.outputs == 1:
            nn.init.constant_(G.last.bias, OUTPUT_BIAS_INIT)
        else:
            with torch.no_grad():
                G.last.bias.copy_(torch.tensor(FOREGROUND_BIAS_INIT))
        return {"G": G, "D": D}

    def build_generator(self) -> GeneratorR2I:
        return GeneratorR2I(self.cfg, self.net_cube, self.out_size)

    def prepare_cube(self, cube: torch.Tensor) -> torch.Tensor:
        return orient_cube(cube.float(), self.cfg.cube_pool)

    def cube_of_batch(self, batch: dict[str, Any], device: torch.device) -> torch.Tensor:
        """The batch's normalised cubes [B, Az, El, R] on `device`: as given, or made there from "if"."""
        if "if" not in batch:
            return batch["cube"].to(device, non_blocking=True)
        if self.rig is None:
            raise ValueError("a batch of IF samples needs the task built with the data's rig")
        return normalize_cube(radar_cube(batch["if"].to(device, non_blocking=True), self.rig))

    def set_input(self, batch: dict[str, Any], device: torch.device) -> None:
        self.perceptual.to(device)
        self.input_cube = self.cube_of_batch(batch, device)  # B Az El R, the data's bins
        self.input_depth = batch["depth"].to(device, non_blocking=True).float()  # B H W, the camera's
        self._networks_view()

    def _networks_view(self) -> None:
        """The pooled network input and normalised target at the output size, from the data's."""
        self.cube = self.prepare_cube(self.input_cube)  # B 1 El Az R
        depth = resize_depth(self.input_depth, self.out_size)
        self.real = (depth / self.cfg.max_depth_m).clamp(0, 1)[:, None]  # B 1 H W

    def augment(self, generator: torch.Generator) -> None:
        """Mirror each item with probability 1/2 (see "Mirror augmentation" in the module docstring)."""
        if not self.cfg.mirror_augment:
            return
        flip = torch.rand(self.input_cube.shape[0], generator=generator) < 0.5  # a CPU generator: any device
        if not flip.any():
            return
        flip = flip.to(self.input_cube.device)
        index = torch.as_tensor(azimuth_mirror_index(self.input_cube.shape[1]), device=self.input_cube.device)
        self.input_cube = torch.where(flip[:, None, None, None], self.input_cube[:, index], self.input_cube)
        self.input_depth = torch.where(flip[:, None, None], self.input_depth.flip(-1), self.input_depth)
        self._networks_view()

    def forward(self, G: nn.Module) -> None:
        out = G(self.cube)
        if out.shape[1] == 1:
            self.fake, self.fake_depth, self.fake_logit = out, out, None  # B 1 H W
        else:  # foreground head: the composite depth image is what D and VGG see
            self.fake_depth, self.fake_logit = out[:, :1], out[:, 1:]
            self.fake = self.fake_depth * torch.sigmoid(self.fake_logit)

    def _judge(self, D: nn.Module, fake: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # Real and fake go through D as one batch: D's last layers work on 1 x 1 maps, where BatchNorm
        # over an all-real or all-fake batch would remove exactly the batch-level difference D must see.
        n = self.real.shape[0]
        p = D(self.cube, torch.cat([self.real, fake.to(self.real.dtype)], 0)).float()  # 2B
        return p[:n], p[n:]

    def d_losses(self, D: nn.Module) -> dict[str, torch.Tensor]:
        p_real, p_fake = self._judge(D, self.fake.detach())
        loss = 0.5 * (F.mse_loss(p_real, torch.ones_like(p_real)) + F.mse_loss(p_fake, torch.zeros_like(p_fake)))
        return {"D_lsgan": loss}

    def g_losses(self, D: nn.Module | None) -> dict[str, torch.Tensor]:
        c, fake, real = self.cfg, self.fake.float(), self.real
        if self.fake_logit is None:
            out = {"G_l1": c.l1_weight * F.l1_loss(fake, real)}
        else:
            surface = (real > 0).to(real.dtype)
            out = {"G_l1": c.l1_weight * ((self.fake_depth.float() - real).abs() * surface).mean(),
                   "G_foreground": c.foreground_weight * F.binary_cross_entropy_with_logits(
                       self.fake_logit.float(), surface)}
        if D is not None and c.gan_weight > 0:
            _, p = self._judge(D, self.fake)
            out["G_gan"] = c.gan_weight * F.mse_loss(p, torch.ones_like(p))
        if c.perceptual_weight > 0 and self.perceptual.net is not None:
            out["G_perceptual"] = c.perceptual_weight * self.perceptual(fake, real)
        return out

    @torch.no_grad()
    def predict(self, G: nn.Module, cube: torch.Tensor) -> torch.Tensor:
        """[B, Az, El, R] dataset cubes -> [B, H, W] metric depth at the model's output size, 0 = none;
        one pass of G, or the test-time mirror's and range shift's passes combined."""
        outputs = self.passes(G, cube)
        return self._depth(outputs[0] if len(outputs) == 1 else combined(outputs))

    @torch.no_grad()
    def passes(self, G: nn.Module, cube: torch.Tensor) -> list[torch.Tensor]:
        """G's outputs [B, 1 or 2, H, W] for the cubes, one per test-time pass, each brought back to the
        view's own frame (mirrored ones flipped back, shifted ones' depth moved back); the first is the
        plain pass."""
        k = self.cfg.test_time_range_shift
        mirror = (torch.as_tensor(azimuth_mirror_index(cube.shape[1]), device=cube.device)
                  if self.cfg.test_time_mirror else None)
        outputs = []
        for bins in ((0, -k, k) if k else (0,)):
            shifted = shift_range(cube, bins)
            passes = [G(self.prepare_cube(shifted)).float()]
            if mirror is not None:
                passes.append(G(self.prepare_cube(shifted[:, mirror])).float().flip(-1))
            if bins:  # back to the view's own range: the depth channel less the shift (normalised)
                back = bins * float(range_axis_m(self.rig)[1]) / self.cfg.max_depth_m
                passes = [torch.cat([o[:, :1] - back, o[:, 1:]], 1) for o in passes]
            outputs += passes
        return outputs

    @torch.no_grad()
    def errors(self, G: nn.Module) -> dict[str, torch.Tensor]:
        """Per view: depth_l1_m, the mean |predicted - true| depth over all pixels in metres (no
        surface = 0, the paper's L1 in metres), and silhouette_iou of predicted and true foreground."""
        pred = self._depth(G(self.cube).float())
        true = self.real[:, 0].float() * self.cfg.max_depth_m
        has_pred, has_true = pred > 0, true > 0
        union = (has_pred | has_true).flatten(1).sum(1)
        iou = (has_pred & has_true).flatten(1).sum(1) / union.clamp_min(1)
        return {"depth_l1_m": (pred - true).abs().flatten(1).mean(1),
                "silhouette_iou": torch.where(union > 0, iou, torch.ones_like(iou))}

    def _depth(self, out: torch.Tensor) -> torch.Tensor:
        """G's output [B, 1 or 2, H, W] -> metric depth [B, H, W], 0 = none (the prediction rule)."""
        d = out[:, 0] * self.cfg.max_depth_m
        keep = d >= self.cfg.foreground_min_m
        if out.shape[1] == 2:
            keep &= out[:, 1] > 0
        d = torch.where(keep, d, torch.zeros_like(d))
        return drop_flying_pixels(d, self.cfg.flying_pixel_jump_m, self.cfg.flying_pixel_iterations)

    def snapshot(self, rows: int = 4) -> np.ndarray:
        """RGB grid, one row per item: cube max over range | prediction | ground truth."""
        cmap = colormaps["viridis"]
        h, w = self.out_size
        out = []
        for i in range(min(rows, self.cube.shape[0])):
            proj = self.cube[i, 0].amax(-1)[None, None].float()
            proj = F.interpolate(proj, size=(h, w), mode="nearest")[0, 0]
            proj = proj / proj.max().clamp_min(1e-12)
            tiles = [np.repeat(proj.cpu().numpy()[..., None], 3, -1)]
            shown = self.fake if self.fake_logit is None else self.fake_depth * (self.fake_logit > 0)
            for d in (shown[i, 0], self.real[i, 0]):
                d = d.detach().float().cpu().numpy()
                rgb = cmap(np.clip(d, 0, 1))[..., :3]
                rgb[d <= 0] = 0.0
                tiles.append(rgb)
            out.append(np.concatenate(tiles, 1))
        return (np.concatenate(out, 0) * 255).round().astype(np.uint8)


def open_data(root: str | Path, split: str | None, config: Config | None, training: bool,
              verify: str = "quick") -> Stage1Dataset:
    """The Stage-1 items of a dataset: IF samples for cubes made on the training device
    (task.cube_maker = "device", training only), else cubes made by the loader (inference needs no
    config). `verify`: how the folder is checked (`shards.open_dataset`)."""
    device_cubes = training and config is not None and config.task.cube_maker == "device"
    return Stage1Dataset(root, split=split, return_if=device_cubes, verify=verify)


def data_info(ds: Stage1Dataset) -> dict[str, Any]:
    """What the task needs to size its networks: the cube shape and camera size of the data's rig."""
    rig = ds.rig
    return {"cube_shape": [rig.cube.azimuth_bins, rig.cube.elevation_bins, rig.cube.range_bins],
            "image_size": [rig.camera.height, rig.camera.width], "items": len(ds)}
