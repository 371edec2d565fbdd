"""Split a radar cube by how its paths scattered: single-bounce, multipath and edge diffraction.

IF synthesis is linear in the paths, so the IF of a view is the sum of the IF of any partition of its
paths; the cube of each part shows what that part alone would draw. `PARTS` is such a partition
(every path in exactly one part): edge-diffraction terms, then paths with one scattering point, then
the rest. Diffuse returns are counted within their part; `diffuse_mask` picks them out.
"""
from __future__ import annotations

import numpy as np

from rimr.simulator.radar.paths import KIND_DIFFUSE, KIND_EDGE, PathSet
from rimr.simulator.radar.rig import Rig
from rimr.simulator.radar.signal import synthesize_if

from . import processing

#: the parts, in the order pictures and tables show them
PARTS = ("single", "multi", "diffraction")


def part_masks(paths: PathSet) -> dict[str, np.ndarray]:
    """{part: [P] bool}, a partition of the paths (see the module docstring)."""
    edge = (paths.kind & KIND_EDGE) != 0
    single = ~edge & (paths.bounces == 1)
    return {"single": single, "multi": ~edge & ~single, "diffraction": edge}


def diffuse_mask(paths: PathSet) -> np.ndarray:
    return (paths.kind & KIND_DIFFUSE) != 0


def part_if(paths: PathSet, rig: Rig, nthreads: int | None = None) -> dict[str, np.ndarray]:
    """{"total" and each part: IF [A, N] complex64}, noise-free; the parts sum to the total."""
    out = {name: synthesize_if(paths.select(m), rig, nthreads=nthreads) for name, m in part_masks(paths).items()}
    out["total"] = sum(out[name] for name in PARTS)
    return out


def part_cubes(paths: PathSet, rig: Rig, nthreads: int | None = None) -> dict[str, np.ndarray]:
    """{"total" and each part: radar cube, float64} of `part_if`."""
    return {k: processing.radar_cube(x, rig).astype(np.float64) for k, x in part_if(paths, rig, nthreads).items()}


def energy_shares(paths: PathSet, rig: Rig, nthreads: int | None = None) -> dict[str, float]:
    """Share of the total cube energy (sum of squared cell magnitudes) that each part's cube holds
    alone; the shares need not sum to 1 (parts interfere within the total), each is in [0, inf)."""
    cubes = part_cubes(paths, rig, nthreads)
    total = float(np.sum(cubes["total"] ** 2))
    return {name: float(np.sum(cubes[name] ** 2)) / total if total > 0 else 0.0 for name in PARTS}
