"""Pure-numpy reference of the tracer's per-bounce work (the model of `simulator/trace/tracer.py`).

The tracer runs the compiled kernels of `simulator/trace/shading.py`; this is the same model written
with numpy array operations, kept as the reference the tests compare the kernels against.
`trace_block` traces one block of rays through all bounces and returns one PathSet (or None) per
bounce.
"""
from __future__ import annotations

import math

import numpy as np

from ..geometry import transform_points
from ..radar.paths import PathSet
SQ_DEG_SR = math.radians(1.0) ** 2  #: one square degree [sr]
#: samples of the Fresnel look-up table over cos(theta_i) in [0, 1] (interpolation error < 1e-5)
_LUT_SIZE = LUT_SIZE = 2049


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


def _rowdot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", a, b)


def trace_block(ctx, dirs_s: np.ndarray, omega: np.ndarray, weight: np.ndarray,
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
                # cells centred on multiples of the cell size, so a surface on such a plane (the ground at z = 0)
                # is not split between cells by the last bit of its coordinates
                cell = np.floor(p[idx] * (1.0 / settings.speckle_cell_m) + 0.5)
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
