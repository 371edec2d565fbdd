"""Flying-pixel removal for predicted depth images.

A generator that regresses depth with 0 = "no surface" blends background and surface at silhouettes:
the pixels of the blend get depths between 0 and the object's, which are real-looking points floating
in front of the object (ToF depth cameras know the artefact as flying pixels). They ruin closest-point
ranging and put ghost points into Stage 2's coarse cloud. The filter peels them off from the outside
in: a pixel is dropped when it touches background and some neighbour lies more than `jump_m` behind it.
A real object rim touches background too, but its neighbours lie at about its own depth, so it stays;
a depth step inside the object (no background neighbour) stays as well.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F


def drop_flying_pixels(depth: torch.Tensor, jump_m: float, iterations: int = 4) -> torch.Tensor:
    """depth [B, H, W] metres (0 = no surface) -> the same with flying pixels set to 0.

    Each iteration removes one layer (3 x 3 neighbourhoods); it stops early when nothing changes.
    `jump_m` <= 0 returns the input unchanged.
    """
    if jump_m <= 0 or iterations <= 0:
        return depth
    d = depth
    for _ in range(iterations):
        fg = (d > 0).to(d.dtype)[:, None]  # B 1 H W
        # min of fg over the neighbourhood (image borders do not count as background)
        touches_bg = -F.max_pool2d(-fg, 3, stride=1, padding=1) < 0.5
        deepest = F.max_pool2d(d[:, None], 3, stride=1, padding=1)
        flying = (fg > 0) & touches_bg & (deepest - d[:, None] > jump_m)
        if not bool(flying.any()):
            break
        d = torch.where(flying[:, 0], torch.zeros_like(d), d)
    return d
