"""The one place that picks the compute device for training and inference."""
from __future__ import annotations

import torch

from rimr.simulator.errors import RimrError

DEVICES = ("auto", "cpu", "cuda")


def choose_device(setting: str = "auto", local_rank: int = 0) -> torch.device:
    """"auto": CUDA when present, else CPU; "cuda" without a GPU is a one-line error. `local_rank` is
    the GPU of this process under torchrun."""
    if setting not in DEVICES:
        raise RimrError(f"device must be one of {', '.join(DEVICES)}, got {setting!r}")
    if setting == "cuda" or (setting == "auto" and torch.cuda.is_available()):
        if not torch.cuda.is_available():
            raise RimrError("device 'cuda' was asked for, but no CUDA device is available")
        torch.cuda.set_device(local_rank)
        torch.backends.cudnn.benchmark = True  # fixed input sizes: let cuDNN pick the fastest 3D convs
        return torch.device("cuda", local_rank)
    return torch.device("cpu")
