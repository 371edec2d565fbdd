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
  lobe of the material's width, and the second term a Lambertian part. Metal bodies therefore return
  only where they face the radar (or via multipath).
- Radar equation with per-leg spreading: P = Pt Gt(d0) Gr(dl) lambda^2 Gamma sigma /
  ((4 pi)^3 L^2 R_out^2), Gamma the product of earlier specular reflectances. L^2 cancels, so the
  power of every return is proportional to dOmega and the total (incoherent) returned power does not
  depend on the ray density.
- The ray then continues along the mirror direction with Gamma *= (1 - k_d) R, up to max_bounces.
- Diffuse returns carry a deterministic pseudo-random phase per surface point: a hash of the speckle
  seed, object id, object-local triangle id and the point quantised in the object frame, so it is the
  same for every antenna and view. Specular returns carry no extra phase.
Returns beyond the radar's unambiguous range are dropped (the IF anti-alias filter), and returns
weaker than `power_floor_db` (re the per-sample noise power, per square degree of rays, so the cut
does not depend on the ray density) are dropped to keep path sets small.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace

import numpy as np

from .backends import RayCaster, resolve_caster
from .errors import RimrError
from .geometry import invert_pose, transform_points
from .paths import PathSet
from .rig import Rig
from .scene import Scene

log = logging.getLogger(__name__)

FOUR_PI = 4.0 * math.pi
SQ_DEG_SR = math.radians(1.0) ** 2  #: one square degree [sr]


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
    """Sensor-frame unit directions [N, 3] and the solid angle of each ray's cell [N] (sum = FOV)."""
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
    return dirs, omega


def speckle_phase(seed: int, object_id: np.ndarray, triangle: np.ndarray, cell: np.ndarray) -> np.ndarray:
    """Deterministic phase [rad] in [0, 2 pi) per (seed, object, triangle, integer cell [N, 3])."""
    def mix(x):  # splitmix64 finaliser; uint64 arithmetic wraps by design
        x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return x ^ (x >> np.uint64(31))

    with np.errstate(over="ignore"):
        h = mix(np.full(len(triangle), np.uint64(seed & 0xFFFFFFFFFFFFFFFF)))
        for v in (object_id, triangle, cell[:, 0], cell[:, 1], cell[:, 2]):
            h = mix(h ^ np.asarray(v).astype(np.int64).astype(np.uint64))
    return (h >> np.uint64(11)).astype(np.float64) * (2.0 * math.pi / 2.0 ** 53)


def _material_tables(scene: Scene, settings: TraceSettings, freq_hz: float):
    mats = scene.soup.materials
    eps = np.array([m.complex_permittivity(freq_hz) for m in mats])
    kd = np.array([m.diffuse_fraction if settings.diffuse_fraction is None else settings.diffuse_fraction
                   for m in mats])
    lobe = np.array([m.lobe_width_rad for m in mats])
    return eps, kd, lobe


def _fresnel(cos_i: np.ndarray, eps: np.ndarray) -> np.ndarray:
    root = np.sqrt(eps - (1.0 - cos_i ** 2))
    r_te = (cos_i - root) / (cos_i + root)
    r_tm = (eps * cos_i - root) / (eps * cos_i + root)
    return 0.5 * (np.abs(r_te) ** 2 + np.abs(r_tm) ** 2)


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
    floor_w = None
    if settings.power_floor_db is not None:
        floor_w = rig.receiver.noise_power_w(rig.chirp.sample_rate_hz) * 10.0 ** (settings.power_floor_db / 10.0)
    eps_t, kd_t, lobe_t = _material_tables(scene, settings, rig.chirp.start_freq_hz)
    soup = scene.soup
    to_object = {o.object_id: invert_pose(o.pose) for o in scene.objects}

    dirs_s, omega = ray_fan(settings)  # N 3, N
    gain_t = rig.antenna.relative_gain(dirs_s)  # N
    # per-ray state, world frame
    org = np.repeat(eye[None], len(dirs_s), axis=0)
    dirw = dirs_s @ rot.T
    weight = scale * gain_t * omega  # W sr^-1 ... times Gamma (product of reflectances so far)
    length = np.zeros(len(dirs_s))  # unfolded path length so far
    first = np.zeros((len(dirs_s), 3))  # first scattering point, world
    first_len = np.zeros(len(dirs_s))
    ray_omega = omega
    out: list[PathSet] = []
    for bounce in range(1, settings.max_bounces + 1):
        if len(org) == 0:
            break
        hits = caster.intersect(org, dirw, np.maximum(max_len - length, 0.0))
        keep = hits.hit
        if not keep.any():
            break
        org, dirw, weight, length, first, first_len, ray_omega = (
            a[keep] for a in (org, dirw, weight, length, first, first_len, ray_omega))
        t = hits.t[keep]
        tri = hits.triangle[keep]
        n = hits.normal[keep]
        p = org + t[:, None] * dirw  # N 3
        cos_i = -np.einsum("ij,ij->i", dirw, n)
        n = n * np.sign(cos_i + (cos_i == 0))[:, None]  # faces are two-sided: face the incoming ray
        cos_i = np.clip(np.abs(cos_i), 1e-9, 1.0)
        length = length + t
        if bounce == 1:
            first, first_len = p.copy(), length.copy()
        mat = soup.material_index[tri]
        refl = _fresnel(cos_i, eps_t[mat])
        kd, lobe = kd_t[mat], lobe_t[mat]
        mirror = dirw + 2.0 * cos_i[:, None] * n

        # -- return toward the receiver through a shadow ray
        to_rx = eye - p
        r_out = np.linalg.norm(to_rx, axis=1)
        w = to_rx / r_out[:, None]
        cos_s = np.einsum("ij,ij->i", w, n)
        cand = (cos_s > 0) & ((length + r_out) <= max_len)
        idx = np.nonzero(cand)[0]
        if len(idx):
            start = p[idx] + settings.offset_m * n[idx]
            blocked = caster.occluded(start, w[idx], r_out[idx] - 2.0 * settings.offset_m)
            idx = idx[~blocked]
        if len(idx):
            psi = np.arccos(np.clip(np.einsum("ij,ij->i", mirror[idx], w[idx]), -1.0, 1.0))
            s2 = lobe[idx] ** 2
            lobe_f = np.exp(-psi ** 2 / (2.0 * s2)) / (2.0 * math.pi * s2)
            p_sensor = transform_points(world_to_sensor, p[idx])
            gain_r = rig.antenna.relative_gain(p_sensor)
            common = weight[idx] * gain_r * refl[idx] / r_out[idx] ** 2
            p_spec = common * FOUR_PI * (1.0 - kd[idx]) * lobe_f
            p_diff = common * 4.0 * kd[idx] * cos_s[idx]
            total = p_spec + p_diff
            if floor_w is not None:
                ok = total / ray_omega[idx] * SQ_DEG_SR >= floor_w
                idx, p_spec, p_diff, p_sensor = idx[ok], p_spec[ok], p_diff[ok], p_sensor[ok]
            if len(idx):
                obj = soup.object_id[tri[idx]]
                local = soup.local_triangle[tri[idx]]
                cell = np.empty((len(idx), 3), np.int64)
                for oid in np.unique(obj):
                    sel = obj == oid
                    q = transform_points(to_object[int(oid)], p[idx[sel]]) / settings.speckle_cell_m
                    cell[sel] = np.floor(q).astype(np.int64)
                phase = speckle_phase(scene.speckle_seed, obj, local, cell)
                amp = np.sqrt(p_spec) + np.sqrt(p_diff) * np.exp(1j * phase)
                out.append(PathSet(transform_points(world_to_sensor, first[idx]), p_sensor,
                                   length[idx] - first_len[idx], amp, obj, local,
                                   np.full(len(idx), bounce, np.int8)))
        # -- specular continuation
        weight = weight * (1.0 - kd) * refl
        org = p + settings.offset_m * n
        dirw = mirror / np.linalg.norm(mirror, axis=1)[:, None]
        live = length < max_len
        org, dirw, weight, length, first, first_len, ray_omega = (
            a[live] for a in (org, dirw, weight, length, first, first_len, ray_omega))
    paths = PathSet.concat(out)
    log.debug("traced %d rays -> %d paths", len(omega), len(paths))
    return paths
