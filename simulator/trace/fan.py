"""The radar tracer's ray fan: sensor-frame directions, solid angles and transmit gains, cached.

Cells are equal steps in azimuth and elevation over the field of view; a ray sits at a uniform
(seeded, stratified-jitter) place in its cell by solid angle, or at the cell centre without jitter.

Caching: the cell grid and solid angles depend on the pitch and field of view only, so one copy
serves every seed. The jittered directions depend on the seed; a new seed (each view of a dataset
sample has its own) costs one pass of compiled code over the fan, run on the tracer's threads, not
the numpy passes it used to. Without jitter the seed plays no part and is not in the cache key.
"""
from __future__ import annotations

import logging
import math
from functools import lru_cache

import numpy as np

log = logging.getLogger(__name__)

try:
    from . import shading as _shading
except ImportError as _exc:  # as in tracer.py: no silent numpy fallback
    raise ImportError(f"rimr.simulator.trace: the ray fan's compiled kernels cannot be imported ({_exc}); "
                      "install numba (pip install numba)") from _exc

#: rows of the fan per compiled task when a new fan is built on the tracer's threads
ROWS_PER_TASK = 64


@lru_cache(maxsize=8)
def fan_grid(step_deg: float, az_fov_deg: tuple, el_fov_deg: tuple) -> tuple:
    """Azimuth edges [A + 1] rad, sin(elevation) edges [E + 1], solid angle per cell [E * A] sr
    (row-major, elevation rows); read-only."""
    step = math.radians(step_deg)
    az0, az1 = (math.radians(v) for v in az_fov_deg)
    el0, el1 = (math.radians(v) for v in el_fov_deg)
    n_az = max(1, int(math.ceil((az1 - az0) / step - 1e-9)))
    n_el = max(1, int(math.ceil((el1 - el0) / step - 1e-9)))
    az_edges = np.linspace(az0, az1, n_az + 1)
    s_edges = np.sin(np.linspace(el0, el1, n_el + 1))  # cells equal in el, sampled uniformly in sin(el)
    omega = (np.diff(s_edges)[:, None] * np.diff(az_edges)[None, :]).reshape(-1)
    for a in (az_edges, s_edges, omega):
        a.setflags(write=False)
    return az_edges, s_edges, omega


def fan_key(settings) -> tuple:
    """What the fan depends on: pitch, field of view, jitter, and the seed only with jitter."""
    return (settings.step_deg, settings.az_fov_deg, settings.el_fov_deg, settings.jitter,
            settings.seed if settings.jitter else None)


@lru_cache(maxsize=16)
def compiled_gain(antenna) -> tuple | None:
    """(q_az, q_el, floor) for the compiled fan gain if `antenna` is the rig's separable cos^q
    pattern and the compiled formula reproduces its `relative_gain` (checked on probe directions),
    else None (the tracer then calls `antenna.relative_gain`)."""
    from ..radar.rig import AntennaPattern
    if _shading is None or type(antenna) is not AntennaPattern:
        return None
    params = (antenna._exponent(antenna.az_half_power_beamwidth_deg),
              antenna._exponent(antenna.el_half_power_beamwidth_deg), 10.0 ** (antenna.floor_db / 10.0))
    rng = np.random.default_rng(0)
    az, s = rng.uniform(-math.pi, math.pi, 4096), rng.uniform(-0.999, 0.999, 4096)
    c = np.sqrt(1.0 - s * s)
    dirs = np.stack([c * np.sin(az), -s, c * np.cos(az)], axis=-1)
    got = np.array([_shading.fan_gain_one(math.cos(a), ci, *params) for a, ci in zip(az, c)])
    points = dirs * rng.uniform(0.5, 20.0, (len(dirs), 1))  # receive gain toward points, any distance
    got_rx = np.array([_shading.rx_gain(*p, *params) for p in points])
    ref = antenna.relative_gain(dirs)
    if not (np.allclose(got, ref, rtol=1e-9, atol=0.0) and np.allclose(got_rx, ref, rtol=1e-9, atol=0.0)):
        log.warning("compiled antenna gain disagrees with AntennaPattern.relative_gain: using numpy")
        return None
    return params


@lru_cache(maxsize=4)
def _fan(key: tuple, antenna, threads: int) -> tuple:
    step, az_fov, el_fov, jitter, seed = key
    az_edges, s_edges, omega = fan_grid(step, az_fov, el_fov)
    n_el, n_az = len(s_edges) - 1, len(az_edges) - 1
    if jitter:
        rng = np.random.default_rng(seed)
        fa, fs = rng.random((n_el, n_az)), rng.random((n_el, n_az))
    else:
        fa = fs = np.full((n_el, n_az), 0.5)
    params = compiled_gain(antenna) if antenna is not None else None
    if _shading is not None:
        dirs, gain = np.empty((n_el * n_az, 3)), np.empty(n_el * n_az if params else 0)
        q_az, q_el, floor = params or (0.0, 0.0, 0.0)

        def rows(r0):
            _shading.fan_rows(az_edges, s_edges, fa, fs, r0, min(n_el, r0 + ROWS_PER_TASK), dirs, gain, q_az, q_el,
                              floor, params is not None)
        starts = range(0, n_el, ROWS_PER_TASK)
        if threads > 1 and n_el > ROWS_PER_TASK:
            from .tracer import _pool
            list(_pool(threads).map(rows, starts))
        else:
            for r0 in starts:
                rows(r0)
    else:
        az = az_edges[None, :-1] + fa * np.diff(az_edges)[None, :]  # El Az
        s = s_edges[:-1, None] + fs * np.diff(s_edges)[:, None]
        c = np.sqrt(1.0 - s ** 2)
        dirs = np.stack([c * np.sin(az), -s, c * np.cos(az)], axis=-1).reshape(-1, 3)
    if antenna is not None and (params is None or _shading is None):
        gain = antenna.relative_gain(dirs)
    dirs.setflags(write=False)
    if antenna is None:
        return dirs, omega, None
    gain.setflags(write=False)
    return dirs, omega, gain


def ray_fan_and_gain(settings, antenna, threads: int = 1) -> tuple:
    """(directions [N, 3], solid angles [N], relative transmit gain [N] or None without `antenna`),
    read-only, cached per (fan_key, antenna)."""
    return _fan(fan_key(settings), antenna, threads)
