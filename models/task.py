"""The contract between a stage and the generic trainer: `GanTask`.

One training step of `models/trainer.py` is

    task.set_input(batch, device)            # move / reshape the batch, keep what the losses need
    task.augment(generator)                  # training steps only: random changes of that batch
    task.forward(G)                          # generator forward, keep the prediction
    if "D" in networks:                      # discriminator step (skipped for a task without D)
        terms = task.d_losses(D)             # dict of already-weighted loss terms; their sum is minimised
        (sum of terms).backward(); Adam step on D
    terms = task.g_losses(D_bare or None)    # D is passed unwrapped, with requires_grad off
    (sum of terms).backward(); Adam step on G

`build_networks()` returns `{"G": module}` or `{"G": module, "D": module}` with their initial weights
(the trainer seeds the RNGs first, so this order of construction is part of a run's result);
`build_generator()` builds G alone for inference, where the weights come from a checkpoint.
`predict(G, inputs)` is the inference of a trained G (eval mode, no gradients). Loss dicts are named
terms, e.g. `{"G_gan": .., "G_l1": ..}`, logged as they are plus `G_total` / `D_total`.

Optional: `errors(G)` (per-item errors of G, in eval mode, on the batch given to `set_input`:
{name: [B] tensor}, for the learning curves), `snapshot()` (an RGB uint8 image [H, W, 3] of the last
batch for the PNG grid, or None), `augment(generator)` (change the batch given to `set_input` at
random for a training step, drawing only from `generator`, which the trainer seeds from (seed, step):
`trainer.step_generator`; the learning curves and inference never call it) and `extra_state()` / `load_extra_state(state)`
(more state for the checkpoint, plain data only; None means there is none).
"""
from __future__ import annotations

import abc
from typing import Any

import numpy as np
import torch
from torch import nn


class GanTask(abc.ABC):
    """What a stage provides to the trainer and to inference (see the module docstring)."""

    @abc.abstractmethod
    def build_networks(self) -> dict[str, nn.Module]: ...

    @abc.abstractmethod
    def build_generator(self) -> nn.Module: ...

    @abc.abstractmethod
    def set_input(self, batch: dict[str, Any], device: torch.device) -> None: ...

    @abc.abstractmethod
    def forward(self, G: nn.Module) -> None: ...

    @abc.abstractmethod
    def d_losses(self, D: nn.Module) -> dict[str, torch.Tensor]: ...

    @abc.abstractmethod
    def g_losses(self, D: nn.Module | None) -> dict[str, torch.Tensor]: ...

    @abc.abstractmethod
    def predict(self, G: nn.Module, inputs: torch.Tensor) -> torch.Tensor: ...

    def errors(self, G: nn.Module) -> dict[str, torch.Tensor]:
        raise NotImplementedError(f"{type(self).__name__} has no learning-curve errors")

    def augment(self, generator: torch.Generator) -> None:
        return None

    def snapshot(self) -> np.ndarray | None:
        return None

    def extra_state(self) -> dict[str, Any] | None:
        return None

    def load_extra_state(self, state: dict[str, Any]) -> None:
        raise ValueError(f"{type(self).__name__} keeps no extra state, but the checkpoint has some")
