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
"""
from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, replace
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache

import numpy as np

from .backends import RayCaster, resolve_caster
from .backends.embree import default_threads
from .errors import RimrError
from .geometry import invert_pose, transform_points
from .paths import PathSet
from .rig import Rig
from .materials import fresnel_reflectance
from .scene import Scene

log = logging.getLogger(__name__)

FOUR_PI = 4.0 * math.pi
SQ_DEG_SR = math.radians(1.0) ** 2  #: one square degree [sr]
#: rays per block; blocks run on threads (numpy and embreex release the GIL)
RAYS_PER_BLOCK = 32768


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


@lru_cache(maxsize=8)
def ray_fan(settings: TraceSettings) -> tuple[np.ndarray, np.ndarray]:
    """Sensor-frame unit directions [N, 3] and the solid angle of each ray's cell [N] (sum = FOV).

    Cells are equal steps in azimuth and elevation; a ray sits at a uniform (seeded) place in its
    cell by solid angle. Cached per settings; the arrays are read-only.
    """
    step = math.radians(settings.step_deg)
    az0, az1 = (math.radians(v) for v in settings.az_fov_deg)
    el0, el1 = (math.radians(v) for v in settings.el_fov_deg)
    n_az = max(1, int(math.ceil((az1 - az0) / step - 1e-9)))
    n_el = max(1, int(math.ceil((el1 - el0) / step - 1e-9)))
    az_edges = np.linspace(az0, az1, n_az + 1)
    s_edges = np.sin(np.linspace(el0, el1, n_el + 1))  # cells equal in el, sampled uniformly in sin(el)
    if settings.jitter:
        rng = np.random.default_rng(settings.seed)
        fa, fs = rng.random((n_el, n_az)), rng.random((n_el, n_az))
    else:
        fa = fs = np.full((n_el, n_az), 0.5)
    az = az_edges[None, :-1] + fa * np.diff(az_edges)[None, :]  # El Az
    s = s_edges[:-1, None] + fs * np.diff(s_edges)[:, None]
    c = np.sqrt(1.0 - s ** 2)
    dirs = np.stack([c * np.sin(az), -s, c * np.cos(az)], axis=-1).reshape(-1, 3)
    omega = (np.diff(s_edges)[:, None] * np.diff(az_edges)[None, :]).reshape(-1)
    dirs.setflags(write=False)
    omega.setflags(write=False)
    return dirs, omega


@lru_cache(maxsize=8)
def _fan_gain(settings: TraceSettings, antenna) -> np.ndarray:
    g = antenna.relative_gain(ray_fan(settings)[0])
    g.setflags(write=False)
    return g


_M1, _M2 = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)
_PRIMES = tuple(np.uint64(v) for v in (0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9,
                                       0x27D4EB2F165667C5, 0xFD7046C5EF9AB54B))


def _mix(x: np.ndarray) -> np.ndarray:
    """splitmix64 finaliser; uint64 arithmetic wraps by design."""
    x = (x ^ (x >> np.uint64(30))) * _M1
    x = (x ^ (x >> np.uint64(27))) * _M2
    return x ^ (x >> np.uint64(31))


def speckle_phase(seed: int, object_id: np.ndarray, triangle: np.ndarray, cell: np.ndarray) -> np.ndarray:
    """Deterministic phase [rad] in [0, 2 pi) per (seed, object, triangle, integer cell [N, 3])."""
    with np.errstate(over="ignore"):
        key = np.uint64(seed & 0xFFFFFFFFFFFFFFFF) ^ (np.asarray(object_id).astype(np.uint64) * _PRIMES[0])
        key ^= np.asarray(triangle).astype(np.int64).astype(np.uint64) * _PRIMES[1]
        key = _mix(key)
        for k in range(3):
            key ^= cell[:, k].astype(np.int64).astype(np.uint64) * _PRIMES[2 + k]
        h = _mix(_mix(key))
    return (h >> np.uint64(11)).astype(np.float64) * (2.0 * math.pi / 2.0 ** 53)


#: samples of the Fresnel look-up table over cos(theta_i) in [0, 1] (interpolation error < 1e-5)
_LUT_SIZE = 2049


def _triangle_tables(caster, scene: Scene, settings: TraceSettings, freq_hz: float) -> dict:
    """Per-triangle material parameters and per-material Fresnel tables, cached on the caster."""
    cache = caster.__dict__.setdefault("_rimr_tables", {})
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
                      "spec_norm": FOUR_PI * (1.0 - kd[m]) * vmf[m], "diff_norm": 4.0 * kd[m], "lut": lut}
    return cache[key]


def _rowdot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", a, b)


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


@lru_cache(maxsize=4)
def _pool_for(threads: int, pid: int) -> ThreadPoolExecutor:
    return ThreadPoolExecutor(threads, thread_name_prefix="rimr-trace")


def _pool(threads: int) -> ThreadPoolExecutor:
    # keyed by process id: a pool inherited through fork() has no threads in the child
    return _pool_for(threads, os.getpid())


def _trace_block(ctx: _Context, dirs_s: np.ndarray, omega: np.ndarray, weight: np.ndarray,
                 gain0: np.ndarray) -> list:
    """Trace one block of rays through all bounces; [max_bounces] PathSet or None per bounce."""
    caster, scene, settings, tab, eye = ctx.caster, ctx.scene, ctx.settings, ctx.tab, ctx.eye
    world_to_sensor, max_len, floor_w = ctx.world_to_sensor, ctx.max_len, ctx.floor_w
    soup = scene.soup
    off = settings.offset_m
    out: list = [None] * settings.max_bounces
    # ray state, world frame: origin, direction, weight = Pt Gt Gr lambda^2 dOmega Gamma / (4 pi)^3,
    # unfolded length so far, first scattering point and its length, the ray's solid angle
    org = np.broadcast_to(eye, dirs_s.shape)
    dirw = dirs_s @ ctx.rot.T
    length = np.zeros(len(omega))
    first = first_len = None
    ray_omega = np.asarray(omega)
    for bounce in range(1, settings.max_bounces + 1):
        if len(dirw) == 0:
            break
        hits = caster.intersect(org, dirw, max_len - length)
        sel = np.nonzero(hits.hit)[0]
        if len(sel) == 0:
            break
        tri = hits.triangle[sel]
        t = hits.t[sel]
        org, dirw, weight, length, ray_omega = org[sel], dirw[sel], weight[sel], length[sel], ray_omega[sel]
        if bounce == 1:
            gain0 = gain0[sel]
        n = soup.normals[tri]
        p = org + t[:, None] * dirw  # N 3
        cos_i = -_rowdot(dirw, n)
        flip = cos_i < 0  # faces are two-sided: make the normal face the incoming ray
        n[flip] *= -1.0
        cos_i = np.abs(cos_i)
        length = length + t
        if bounce == 1:
            first, first_len = p, length
        else:
            first, first_len = first[sel], first_len[sel]
        x = np.minimum(cos_i, 1.0) * (_LUT_SIZE - 1)
        i0 = np.minimum(x.astype(np.int64), _LUT_SIZE - 2)
        frac = x - i0
        lut_i = tab["lut_row"][tri] + i0
        refl = tab["lut"][lut_i] * (1.0 - frac) + tab["lut"][lut_i + 1] * frac
        mirror = dirw + (2.0 * cos_i)[:, None] * n

        # -- return toward the receiver through a shadow ray
        to_rx = eye - p
        r_out = np.sqrt(_rowdot(to_rx, to_rx))
        w = to_rx / r_out[:, None]
        cos_s = _rowdot(w, n)
        ti = tri
        cos_psi = _rowdot(mirror, w)
        base = weight * refl / r_out ** 2
        p_spec = base * tab["spec_norm"][ti] * np.exp(tab["kappa"][ti] * (cos_psi - 1.0))
        p_diff = base * tab["diff_norm"][ti] * np.maximum(cos_s, 0.0)
        # the receive gain is <= 1: returns under the floor even at full gain need no shadow ray
        cand = (cos_s > 0) & ((length + r_out) <= max_len) & ((p_spec + p_diff) * (SQ_DEG_SR / ray_omega)
                                                               >= floor_w)
        idx = np.nonzero(cand)[0]
        if len(idx):
            blocked = caster.occluded(p[idx] + off * n[idx], w[idx], r_out[idx] - 2.0 * off)
            idx = idx[~blocked]
        if len(idx):
            p_sensor = transform_points(world_to_sensor, p[idx])
            # a direct return comes back along its own ray: the receive gain is the fan's gain there
            gain_r = gain0[idx] if bounce == 1 else ctx.antenna.relative_gain(p_sensor)
            ps_, pd_ = p_spec[idx] * gain_r, p_diff[idx] * gain_r
            ok = (ps_ + pd_) * (SQ_DEG_SR / ray_omega[idx]) >= floor_w
            if not ok.all():
                idx, ps_, pd_, p_sensor = idx[ok], ps_[ok], pd_[ok], p_sensor[ok]
            if len(idx):
                gtri = tri[idx]
                obj = soup.object_id[gtri]
                local = soup.local_triangle[gtri]
                cell = np.floor(p[idx] * (1.0 / settings.speckle_cell_m))
                phase = speckle_phase(scene.speckle_seed, obj, local, cell)
                amp = np.empty(len(idx), np.complex128)
                a_d = np.sqrt(pd_)
                amp.real = np.sqrt(ps_) + a_d * np.cos(phase)
                amp.imag = a_d * np.sin(phase)
                first_s = p_sensor if bounce == 1 else transform_points(world_to_sensor, first[idx])
                out[bounce - 1] = PathSet(first_s, p_sensor,
                                          length[idx] - first_len[idx], amp, obj, local,
                                          np.full(len(idx), bounce, np.int8))
        # -- specular continuation
        weight = weight * (1.0 - tab["kd"][tri]) * refl
        org = p + off * n
        dirw = mirror / np.sqrt(_rowdot(mirror, mirror))[:, None]
    return out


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
    rot, eye = pose[:3, :3], pose[:3, 3]
    lam = rig.chirp.wavelength_m
    max_len = 2.0 * (settings.max_range_m or rig.chirp.max_range_m)
    peak_t = 10.0 ** (rig.antenna.tx_gain_dbi / 10.0)
    peak_r = 10.0 ** (rig.antenna.rx_gain_dbi / 10.0)
    scale = rig.receiver.tx_power_w * peak_t * peak_r * lam ** 2 / FOUR_PI ** 3
    floor_w = -1.0
    if settings.power_floor_db is not None:
        floor_w = rig.receiver.noise_power_w(rig.chirp.sample_rate_hz) * 10.0 ** (settings.power_floor_db / 10.0)
    tab = _triangle_tables(caster, scene, settings, rig.chirp.start_freq_hz)

    dirs_s, omega = ray_fan(settings)  # N 3, N
    ctx = _Context(caster, scene, settings, tab, eye, rot, world_to_sensor, max_len, floor_w, rig.antenna)
    gain0 = _fan_gain(settings, rig.antenna)
    weight0 = scale * gain0 * omega
    # fixed blocks of rays, so the output (bounce-major, then block, then ray order) and its bytes do
    # not depend on how many threads run them
    block = getattr(caster, "block_rays", RAYS_PER_BLOCK)
    jobs = [(dirs_s[i:i + block], omega[i:i + block], weight0[i:i + block], gain0[i:i + block])
            for i in range(0, len(omega), block)]
    threads = default_threads()
    if threads > 1 and len(jobs) > 1:
        results = list(_pool(threads).map(lambda job: _trace_block(ctx, *job), jobs))
    else:
        results = [_trace_block(ctx, *job) for job in jobs]
    out = [r[b] for b in range(settings.max_bounces) for r in results if r[b] is not None]
    paths = PathSet.concat(out)
    log.debug("traced %d rays -> %d paths", len(omega), len(paths))
    return paths
