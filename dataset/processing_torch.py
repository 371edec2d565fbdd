"""Radar DSP in torch: the functions of `processing` (same names, same conventions) for tensors.

Any device, float32 / complex64; the trainer builds cubes from IF samples on the fly, on the GPU
where there is one. Results agree with the numpy versions within float32 tolerance. Axis helpers
return float32 tensors on `device`.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np
import torch
import torch.nn.functional as F

from rimr.simulator.radar.rig import Rig

from . import processing as _np


def _tensor(a: np.ndarray, device=None, dtype=torch.float32) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a), dtype=dtype, device=device)


def make_window(name: str, n: int, device=None) -> torch.Tensor:
    """Symmetric window [n] float32, unit sum (identical to `processing.make_window`)."""
    return _tensor(_np.make_window(name, n), device)


def range_fft(if_samples: torch.Tensor, window: str = "hann", n_fft: int | None = None,
              axis: int = -1) -> torch.Tensor:
    """Windowed range FFT along `axis`: complex [..., N, ...] -> complex64 [..., n_fft, ...]."""
    x = torch.as_tensor(if_samples).to(torch.complex64)
    n = x.shape[axis]
    shape = [1] * x.ndim
    shape[axis] = n
    w = make_window(window, n, x.device).reshape(shape)
    return torch.fft.fft(x * w, n=n_fft, dim=axis)


def range_axis_m(rig: Rig, n_fft: int | None = None, device=None) -> torch.Tensor:
    return _tensor(_np.range_axis_m(rig, n_fft), device)


def azimuth_sines(rig: Rig, device=None) -> torch.Tensor:
    return _tensor(_np.azimuth_sines(rig), device)


def elevation_sines(rig: Rig, device=None) -> torch.Tensor:
    return _tensor(_np.elevation_sines(rig), device)


def radar_cube(if_samples: torch.Tensor, rig: Rig) -> torch.Tensor:
    """IF samples [..., A, N] -> magnitude cube float32 [..., az_bins, el_bins, range_bins]."""
    x = torch.as_tensor(if_samples)
    spec = rig.cube
    if x.shape[-2] != rig.num_antennas:
        raise ValueError(f"IF has {x.shape[-2]} antennas, rig {rig.name!r} has {rig.num_antennas}")
    lead = tuple(x.shape[:-2])
    dev = x.device
    r = range_fft(x, spec.window, spec.range_bins, axis=-1)  # ... A R
    cells, inverse, counts = _np.grid_cells(rig)
    r = r.reshape((-1,) + tuple(r.shape[-2:]))  # B A R
    acc = torch.zeros((r.shape[0], len(cells), spec.range_bins), dtype=r.dtype, device=dev)  # B C R
    acc.index_add_(1, torch.as_tensor(inverse, device=dev), r)
    acc = acc * _tensor(_np.angle_weights(rig) / counts, dev).reshape(1, -1, 1)
    span_az, span_el = (int(v) + 1 for v in cells.max(axis=0))
    grid = torch.zeros((r.shape[0], span_az * span_el, spec.range_bins), dtype=r.dtype, device=dev)
    grid[:, torch.as_tensor(cells[:, 0] * span_el + cells[:, 1], device=dev), :] = acc
    e_az = _tensor(_np.angle_steering(spec.azimuth_bins, span_az), dev, torch.complex64)
    e_el = _tensor(_np.angle_steering(spec.elevation_bins, span_el), dev, torch.complex64)
    t = e_az @ grid.reshape(-1, span_az, span_el * spec.range_bins)  # B Az (Me R)
    cube = e_el @ t.reshape(-1, spec.azimuth_bins, span_el, spec.range_bins)  # B Az El R
    parts = torch.view_as_real(cube)  # hypot: the magnitudes of complex abs, without its complex temporaries
    return torch.hypot(parts[..., 0], parts[..., 1]).reshape(lead + tuple(cube.shape[-3:]))


@lru_cache(maxsize=8)
def _cartesian_grid(rig: Rig, size: tuple[int, int, int], device: str) -> torch.Tensor:
    """grid_sample grid [1, X, H, D, 3] of the Cartesian voxel centres for a cube of `size`."""
    idx = _np.cartesian_sample_indices(rig)  # 3 X H D: (az, el, range) fractional indices
    # grid_sample with align_corners=True maps -1 / +1 to the first / last sample; its last grid axis
    # is (W, H, D) of the input = (range, el, az) here
    norm = [2.0 * idx[k] / max(size[k] - 1, 1) - 1.0 for k in range(3)]
    return _tensor(np.stack([norm[2], norm[1], norm[0]], axis=-1)[None], device)


def cartesian_cube(cube: torch.Tensor, rig: Rig) -> torch.Tensor:
    """Spherical cube [..., Az, El, R] -> Cartesian cube float32 [..., X, H, D] (trilinear)."""
    c = torch.as_tensor(cube, dtype=torch.float32)
    lead = tuple(c.shape[:-3])
    size = c.shape[-3:]
    _np._check_cube_shape(tuple(size), rig)
    grid = _cartesian_grid(rig, tuple(size), str(c.device))  # 1 X H D 3
    inp = c.reshape((1, -1) + tuple(size))  # 1 B Az El R: the batch shares one grid as channels
    out = F.grid_sample(inp, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return out.reshape(lead + tuple(out.shape[-3:]))


def _box_sum(a: torch.Tensor, size: tuple[int, int, int]) -> torch.Tensor:
    pad = tuple(s // 2 for s in size)
    s = F.avg_pool3d(a[None, None], kernel_size=size, stride=1, padding=pad, count_include_pad=True)
    return s[0, 0] * float(np.prod(size))


def cfar_points(cube: torch.Tensor, rig: Rig, *, guard: tuple[int, int, int] = (1, 1, 2),
                train: tuple[int, int, int] = (2, 2, 4), pfa: float = 1e-4, peaks_only: bool = True,
                min_range_m: float = 0.2, threshold_db: float | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """CA-CFAR / threshold points of one cube [Az, El, R] (see `processing.cfar_points`).

    Returns sensor-frame points float32 [K, 3] and magnitudes float32 [K] on the cube's device.
    """
    mag = torch.as_tensor(cube, dtype=torch.float32)
    if mag.ndim != 3:
        raise ValueError(f"cfar_points takes one cube [Az, El, R], got shape {tuple(mag.shape)}")
    power = mag * mag
    if threshold_db is None:
        outer = tuple(2 * (g + t) + 1 for g, t in zip(guard, train))
        inner = tuple(2 * g + 1 for g in guard)
        ones = torch.ones_like(power)
        n = _box_sum(ones, outer) - _box_sum(ones, inner)
        noise = (_box_sum(power, outer) - _box_sum(power, inner)) / n.clamp_min(1.0)
        n_nominal = float(np.prod(outer) - np.prod(inner))
        alpha = n_nominal * (pfa ** (-1.0 / n_nominal) - 1.0)
        hit = power > alpha * noise
    else:
        hit = power > power.max() * 10.0 ** (-threshold_db / 10.0)
    if peaks_only:
        pooled = F.max_pool3d(mag[None, None], kernel_size=3, stride=1, padding=1)[0, 0]
        hit &= mag >= pooled
    rng_m = range_axis_m(rig, mag.shape[-1], mag.device)
    hit &= (rng_m >= min_range_m)[None, None, :]
    i_az, i_el, i_r = torch.nonzero(hit, as_tuple=True)
    u = azimuth_sines(rig, mag.device)[i_az]
    v = elevation_sines(rig, mag.device)[i_el]
    r = rng_m[i_r]
    w2 = 1.0 - u * u - v * v
    ok = w2 >= 0
    w = torch.sqrt(w2.clamp_min(0.0))
    pts = torch.stack([r * u, -r * v, r * w], dim=-1)
    return pts[ok], mag[i_az, i_el, i_r][ok]
