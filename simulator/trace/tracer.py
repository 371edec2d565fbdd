"""Radar ray tracing: rays from the radar phase centre, specular bounces, shadow rays -> `PathSet`.

Model (shooting and bouncing rays, power per ray tube, all vectorised over rays):
- Rays leave the sensor origin on a (stratified-jittered) grid over the field of view; ray i stands
  for the solid angle dOmega_i of its grid cell, so the beam cross-section at unfolded path length L
  is dOmega L^2 and the surface element it covers is A = dOmega L^2 / cos(theta_i).
- At every hit a return toward the receiver is evaluated through a shadow ray. The surface element
  scatters with a bistatic cross-section
      sigma = dOmega L^2 [ 4 pi (1 - k_d) R(theta_i) f(psi) + 4 k_d R(theta_i) cos(theta_s) ]
  where R is the polarisation-averaged Fresnel power reflectance, k_d the diffuse fraction, psi the
  angle between the mirror direction and the direction to the receiver, f a unit-integral Gaussian
  lobe (von Mises-Fisher, ~Gaussian in psi) of the material's width, and the second term a
  Lambertian part. Metal bodies therefore return
  only where they face the radar (or via multipath).
- Radar equation with per-leg spreading: P = Pt Gt(d0) Gr(dl) lambda^2 Gamma sigma /
  ((4 pi)^3 L^2 R_out^2), Gamma the product of earlier specular reflectances. L^2 cancels, so the
  power of every return is proportional to dOmega and the total (incoherent) returned power does not
  depend on the ray density.
- The ray then continues along the mirror direction with Gamma *= (1 - k_d) R, up to max_bounces.
- Diffuse returns carry a deterministic pseudo-random phase per surface point: a hash of the speckle
  seed, object id, object-local triangle id and the point quantised to `speckle_cell_m` in the world
  frame, so it is the same for every antenna and view of a sample. Specular returns carry no extra phase.
Returns beyond the radar's unambiguous range are dropped (the IF anti-alias filter), and returns
weaker than `power_floor_db` (re the per-sample noise power, per square degree of rays, so the cut
does not depend on the ray density) are dropped to keep path sets small.

Implementation: the fan is cut into chunks that the tracer's threads run through all bounces; per
bounce the Embree backend casts float32 rays on the calling thread (embreex releases the GIL) and
the per-hit model runs in the compiled kernels of `simulator/trace/shading.py` (numba, GIL released);
the returns are counted per chunk and written straight into the output arrays. Every ray is
traced on its own and every stage keeps ray order, so the bytes do not depend on the threads or
the chunks. `simulator/trace/tracer_numpy.py` is the same model in numpy (the tests' reference; numba is
required, its absence is an ImportError). Casters say in `capabilities` whether they take float32
primitive queries on the tracer's threads; the others get all the rays of a block per call.
"""
from __future__ import annotations

import logging
import math
import os
import weakref
from dataclasses import dataclass, replace
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache

import numpy as np
from numpy.lib.stride_tricks import as_strided

from .backends import RayCaster, default_threads, resolve_caster
from ..errors import RimrError
from ..geometry import invert_pose, transform_points
from ..radar.paths import PathSet
from ..radar.rig import Rig
from ..scene.materials import fresnel_reflectance
from ..scene.scene import Scene
from . import fan, tracer_numpy
from .tracer_numpy import _LUT_SIZE, SQ_DEG_SR, speckle_phase  # noqa: F401 (speckle_phase: public)

try:
    from . import shading as _shading
except ImportError as _exc:  # a silent numpy fallback would hide broken kernels behind a slower tracer
    raise ImportError(f"rimr.simulator.trace: the tracer's compiled kernels cannot be imported ({_exc}); "
                      "install numba (pip install numba)") from _exc

log = logging.getLogger(__name__)

FOUR_PI = 4.0 * math.pi
#: the compiled path splits the fan into about this many chunks per thread (load balance) ...
CHUNKS_PER_THREAD = 4
#: ... of at least this many rays (per-call overhead)
MIN_CHUNK_RAYS = 8192
#: True: always take the numpy reference path (tests compare the two)
_FORCE_NUMPY = False


@dataclass(frozen=True)
class TraceSettings:
    """Ray density, field of view, bounces and pruning of the radar tracer."""

    angular_step_deg: float = 0.25  #: ray grid pitch in azimuth and elevation [deg]
    rays_per_square_degree: float | None = None  #: if set, overrides angular_step_deg (1/sqrt)
    az_fov_deg: tuple[float, float] = (-60.0, 60.0)  #: azimuth limits of the ray fan [deg]
    el_fov_deg: tuple[float, float] = (-40.0, 40.0)  #: elevation limits [deg]
    max_bounces: int = 3  #: scattering points per path (1 = direct returns only)
    diffuse_fraction: float | None = None  #: None = per material; a number overrides every material
    jitter: bool = True  #: stratified jitter of the ray grid (seeded); False = cell centres
    seed: int = 0  #: ray jitter seed
    power_floor_db: float | None = -60.0  #: drop returns below this, re noise power / sample, per deg^2
    max_range_m: float | None = None  #: None = the chirp's unambiguous range
    speckle_cell_m: float = 0.005  #: surface cell that shares one speckle phase [m]
    offset_m: float = 1e-4  #: ray origins leave surfaces by this along the normal [m]

    def __post_init__(self) -> None:
        object.__setattr__(self, "az_fov_deg", tuple(float(v) for v in self.az_fov_deg))
        object.__setattr__(self, "el_fov_deg", tuple(float(v) for v in self.el_fov_deg))
        if not self.step_deg > 0 or not math.isfinite(self.step_deg):
            raise RimrError(f"trace: angular step must be positive, got {self.step_deg!r} deg")
        lo, hi = self.az_fov_deg
        if not -180 <= lo < hi <= 180:
            raise RimrError(f"trace.az_fov_deg {self.az_fov_deg} must be increasing within [-180, 180]")
        lo, hi = self.el_fov_deg
        if not -90 <= lo < hi <= 90:
            raise RimrError(f"trace.el_fov_deg {self.el_fov_deg} must be increasing within [-90, 90]")
        if not isinstance(self.max_bounces, int) or not 1 <= self.max_bounces <= 10:
            raise RimrError(f"trace.max_bounces must be an integer in 1..10, got {self.max_bounces!r}")
        if self.diffuse_fraction is not None and not 0 <= self.diffuse_fraction <= 1:
            raise RimrError(f"trace.diffuse_fraction must be in [0, 1], got {self.diffuse_fraction!r}")
        if self.speckle_cell_m <= 0 or self.offset_m <= 0:
            raise RimrError("trace.speckle_cell_m and trace.offset_m must be positive")

    @property
    def step_deg(self) -> float:
        if self.rays_per_square_degree is not None:
            if not self.rays_per_square_degree > 0:
                raise RimrError(f"trace.rays_per_square_degree must be > 0, got {self.rays_per_square_degree}")
            return 1.0 / math.sqrt(self.rays_per_square_degree)
        return float(self.angular_step_deg)


#: presets: draft for quick looks and tests, default for datasets, high for reference runs
TRACE_PRESETS = {
    "draft": TraceSettings(angular_step_deg=0.5, max_bounces=2),
    "default": TraceSettings(),
    "high": TraceSettings(angular_step_deg=0.1, max_bounces=4),
}


def trace_settings(preset: str = "default", **overrides) -> TraceSettings:
    """A preset (KeyError listing them if unknown) with field overrides."""
    if preset not in TRACE_PRESETS:
        raise KeyError(f"unknown trace preset {preset!r}; presets: {', '.join(TRACE_PRESETS)}")
    try:
        return replace(TRACE_PRESETS[preset], **overrides)
    except TypeError as exc:
        raise RimrError(f"trace settings: {exc}") from None


def ray_fan(settings: TraceSettings) -> tuple[np.ndarray, np.ndarray]:
    """Sensor-frame unit directions [N, 3] and the solid angle of each ray's cell [N] (sum = FOV).

    Cells are equal steps in azimuth and elevation; a ray sits at a uniform (seeded) place in its
    cell by solid angle. Cached (`simulator/trace/fan.py`); the arrays are read-only.
    """
    return fan.ray_fan_and_gain(settings, None)[:2]


#: per caster (built for one scene, so its triangles are fixed): {(frequency, diffuse override): tables};
#: an entry goes with its caster
_TABLES: "weakref.WeakKeyDictionary[RayCaster, dict]" = weakref.WeakKeyDictionary()


def _triangle_tables(caster, scene: Scene, settings: TraceSettings, freq_hz: float) -> dict:
    """Per-triangle material parameters and per-material Fresnel tables, cached per caster."""
    cache = _TABLES.setdefault(caster, {})
    key = (freq_hz, settings.diffuse_fraction)
    if key not in cache:
        soup = scene.soup
        mats = soup.materials
        cos = np.linspace(0.0, 1.0, _LUT_SIZE)
        lut = np.concatenate([fresnel_reflectance(cos, m.complex_permittivity(freq_hz)) for m in mats])
        kd = np.array([m.diffuse_fraction if settings.diffuse_fraction is None else settings.diffuse_fraction
                       for m in mats])
        kappa = np.array([1.0 / m.lobe_width_rad ** 2 for m in mats])
        # von Mises-Fisher lobe f = kappa exp(kappa (cos psi - 1)) / (2 pi (1 - exp(-2 kappa))): unit
        # integral over the sphere, ~ a Gaussian of std 1/sqrt(kappa) in the angle psi
        vmf = kappa / (2.0 * math.pi * (1.0 - np.exp(-2.0 * kappa)))
        m = soup.material_index
        cache[key] = {"lut_row": (m * _LUT_SIZE).astype(np.int64), "kd": kd[m], "kappa": kappa[m],
                      "spec_norm": FOUR_PI * (1.0 - kd[m]) * vmf[m], "diff_norm": 4.0 * kd[m], "lut": lut,
                      # contiguous copies for the compiled kernels
                      "v0": np.ascontiguousarray(soup.triangles[:, 0], np.float64),
                      "normals": np.ascontiguousarray(soup.normals, np.float64),
                      "object_id": np.ascontiguousarray(soup.object_id, np.int32),
                      "local_triangle": np.ascontiguousarray(soup.local_triangle, np.int64)}
    return cache[key]


@dataclass(frozen=True)
class _Context:
    caster: object
    scene: Scene
    settings: TraceSettings
    tab: dict
    eye: np.ndarray
    rot: np.ndarray
    world_to_sensor: np.ndarray
    max_len: float
    floor_w: float
    antenna: object
    eye32: np.ndarray | None = None
    scale: float = 1.0
    gain_params: tuple | None = None  #: (q_az, q_el, floor) of the compiled receive gain, or None


@lru_cache(maxsize=4)
def _pool_for(threads: int, pid: int) -> ThreadPoolExecutor:
    return ThreadPoolExecutor(threads, thread_name_prefix="rimr-trace")


def _pool(threads: int) -> ThreadPoolExecutor:
    # keyed by process id: a pool inherited through fork() has no threads in the child
    return _pool_for(threads, os.getpid())


def _read_only(*arrays) -> list:
    """Read-only views: the kernels then see one array type at every bounce (one compilation each)."""
    out = []
    for a in arrays:
        v = a.view()
        v.setflags(write=False)
        out.append(v)
    return out


def _trace_chunk(ctx: _Context, fan_arrays: tuple, lo: int, hi: int) -> list:
    """Rays lo:hi of the fan through all bounces with the compiled kernels; per bounce None or
    (number of returns, the first arguments of `shading.emit_returns`), which writes them later."""
    dirs_s, omega, gain0, _ = fan_arrays
    caster, settings, tab, eye = ctx.caster, ctx.settings, ctx.tab, ctx.eye
    fast = caster.capabilities.prim_queries  # e.g. Embree: float32 rays in, primID out, on this thread
    out: list = [None] * settings.max_bounces
    n = hi - lo
    # ray state, world frame: origin, direction (float64, and the float32 copies the caster takes),
    # tmax, unfolded length so far, weight = Pt Gt Gr lambda^2 dOmega Gamma / (4 pi)^3, and the
    # primary ray it continues; per primary ray: solid angle, gain, first scattering point and length
    dirw = dirs_s[lo:hi]  # sensor frame: the kernels turn the primary rays to the world themselves
    d32, tmax = _shading.primary_rays(dirw, ctx.rot, ctx.max_len)
    o32 = as_strided(ctx.eye32, shape=(n, 3), strides=(0, 4), writeable=True)  # read, never written
    org, length, weight, ray = dirw, np.zeros(n), gain0[lo:hi], np.empty(0, np.int32)
    om, g0 = omega[lo:hi], gain0[lo:hi]
    first, first_len = np.empty((n, 3)), np.empty(n)  # filled by the first bounce
    w2s = ctx.world_to_sensor
    for bounce in range(1, settings.max_bounces + 1):
        if len(o32) == 0:
            break
        if fast:
            prim, t_in = caster.intersect_prim(o32, d32, tmax), length
        else:
            hits = caster.intersect(o32, d32, tmax)
            prim, t_in = hits.triangle.astype(np.int32), hits.t
        primary = bounce == 1
        prim, t_in, org, dirw, length, weight, ray = _read_only(prim, t_in, org, dirw, length, weight, ray)
        state, cand = _shading.shade_hits(
            prim, t_in, fast, primary, bounce == settings.max_bounces, eye, org, dirw, ctx.rot, length, weight,
            ctx.scale, ray, first, first_len, om, tab["v0"], tab["normals"], tab["lut_row"], tab["lut"], tab["kd"],
            tab["kappa"], tab["spec_norm"], tab["diff_norm"], ctx.max_len, ctx.floor_w, settings.offset_m)
        c_o32, c_d32, c_tmax, c_p, c_ps, c_pd, c_len, c_ray, c_tri = cand
        if len(c_o32):
            blocked = caster.occluded_prim(c_o32, c_d32, c_tmax) if fast else \
                np.asarray(caster.occluded(c_o32, c_d32, c_tmax), bool)
            if primary:  # a direct return comes back along its own ray: the fan's gain
                gain = g0
            else:
                if ctx.gain_params is not None:
                    gain = _shading.rx_gains(blocked, c_p, w2s, *ctx.gain_params)
                else:
                    free = ~blocked
                    gain = np.ones(len(c_o32))
                    gain[free] = ctx.antenna.relative_gain(transform_points(w2s, c_p[free]))
            gain = _read_only(gain)[0]
            count = _shading.count_returns(blocked, gain, primary, c_ps, c_pd, c_ray, om, ctx.floor_w)
            if count:
                out[bounce - 1] = (count, (blocked, gain, primary, c_p, c_ps, c_pd, c_len, c_ray, c_tri, first,
                                           first_len, om))
        org, dirw, o32, d32, tmax, length, weight, ray = state
    return out


def _emit(ctx: _Context, pending: list, threads: int) -> PathSet:
    """All returns, bounce-major then ray order, written by the kernels straight into the output."""
    total = sum(p[1][0] for p in pending)
    first, last, interior = np.empty((total, 3)), np.empty((total, 3)), np.empty(total)
    amp, obj, local, bounces = (np.empty(total, np.complex128), np.empty(total, np.int32),
                                np.empty(total, np.int64), np.empty(total, np.int8))
    at = np.cumsum([0] + [p[1][0] for p in pending])
    tab, cell_inv = ctx.tab, 1.0 / ctx.settings.speckle_cell_m
    seed = np.uint64(ctx.scene.speckle_seed & 0xFFFFFFFFFFFFFFFF)

    def job(i):
        bounce, (count, args) = pending[i]
        bounces[at[i]:at[i] + count] = bounce
        done = _shading.emit_returns(*args, ctx.world_to_sensor, ctx.floor_w, cell_inv, seed, tab["object_id"],
                                     tab["local_triangle"], first, last, interior, amp, obj, local, int(at[i]))
        assert done == count
    if threads > 1 and len(pending) > 1:
        list(_pool(threads).map(job, range(len(pending))))
    else:
        for i in range(len(pending)):
            job(i)
    return PathSet(first, last, interior, amp, obj, local, bounces)


def trace_paths(scene: Scene, rig: Rig, sensor_to_world: np.ndarray, settings: TraceSettings | None = None,
                backend: "str | RayCaster | None" = None) -> PathSet:
    """All returns the radar at `sensor_to_world` [4, 4] sees in `scene`, in its sensor frame.

    `backend`: a ray caster built for this scene (reuse it across views), a backend name, or None
    (Embree).
    """
    settings = settings or TraceSettings()
    caster = resolve_caster(scene, backend)
    pose = np.asarray(sensor_to_world, float)
    if pose.shape != (4, 4):
        raise RimrError(f"sensor_to_world must be 4x4, got {pose.shape}")
    world_to_sensor = invert_pose(pose)
    rot, eye = np.ascontiguousarray(pose[:3, :3]), np.ascontiguousarray(pose[:3, 3])
    lam = rig.chirp.wavelength_m
    max_len = 2.0 * (settings.max_range_m or rig.chirp.max_range_m)
    peak_t = 10.0 ** (rig.antenna.tx_gain_dbi / 10.0)
    peak_r = 10.0 ** (rig.antenna.rx_gain_dbi / 10.0)
    scale = rig.receiver.tx_power_w * peak_t * peak_r * lam ** 2 / FOUR_PI ** 3
    floor_w = -1.0
    if settings.power_floor_db is not None:
        floor_w = rig.receiver.noise_power_w(rig.chirp.sample_rate_hz) * 10.0 ** (settings.power_floor_db / 10.0)
    tab = _triangle_tables(caster, scene, settings, rig.chirp.start_freq_hz)

    threads = default_threads()
    dirs_s, omega, gain0 = fan.ray_fan_and_gain(settings, rig.antenna, threads)  # N 3, N, N
    ctx = _Context(caster, scene, settings, tab, eye, rot, world_to_sensor, max_len, floor_w, rig.antenna,
                   eye.astype(np.float32), scale, fan.compiled_gain(rig.antenna))
    n = len(omega)
    # every ray is traced on its own and each stage keeps ray order, so the output (bounce-major,
    # then ray order) and its bytes do not depend on how the rays are split into chunks and threads
    if _shading is not None and not _FORCE_NUMPY:
        if caster.capabilities.prim_queries:  # e.g. Embree: chunks on the threads
            size = min(caster.block_rays, max(MIN_CHUNK_RAYS, -(-n // (CHUNKS_PER_THREAD * threads))))
        else:  # e.g. Mitsuba: every call is a kernel launch over all its rays
            size = caster.block_rays
        fan_arrays = (dirs_s, omega, gain0, scale)
        edges = list(range(0, n, size)) + [n]
        jobs = list(zip(edges[:-1], edges[1:]))
        if threads > 1 and len(jobs) > 1:
            results = list(_pool(threads).map(lambda ab: _trace_chunk(ctx, fan_arrays, *ab), jobs))
        else:
            results = [_trace_chunk(ctx, fan_arrays, *ab) for ab in jobs]
        pending = [(b + 1, r[b]) for b in range(settings.max_bounces) for r in results if r[b] is not None]
        paths = _emit(ctx, pending, threads)
    else:
        weight0 = scale * gain0 * omega
        block = caster.block_rays
        jobs = [(dirs_s[i:i + block], omega[i:i + block], weight0[i:i + block], gain0[i:i + block])
                for i in range(0, n, block)]
        if threads > 1 and len(jobs) > 1:
            results = list(_pool(threads).map(lambda job: tracer_numpy.trace_block(ctx, *job), jobs))
        else:
            results = [tracer_numpy.trace_block(ctx, *job) for job in jobs]
        paths = PathSet.concat([r[b] for b in range(settings.max_bounces) for r in results if r[b] is not None])
    log.debug("traced %d rays -> %d paths", n, len(paths))
    return paths
