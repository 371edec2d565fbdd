"""Compiled per-hit kernels of the radar tracer (numba, nogil): the model of `simulator/trace/tracer.py`.

The tracer runs these on its worker threads between ray casts; they release the GIL, as embreex
does, so shading runs on every core. Each kernel keeps the order of its rays (compaction is
stable), so the output does not depend on how the rays are split into chunks or threads. The
arithmetic follows `simulator/trace/tracer_numpy.py` (the reference) operation by operation; results
agree with it to rounding (a few ulp from exp/sin/cos and summation order).

Kernels:
- `fan_rows`: the ray fan's directions and transmit gains (`simulator/trace/fan.py`).
- `primary_rays`: sensor-frame fan directions -> world directions (float64) and float32 rays.
- `shade_hits`: closest hits of one bounce -> the continuing rays and the shadow-ray candidates.
- `count_returns`, `emit_returns`: unblocked candidates -> how many path rows, then the rows (sensor
  frame, amplitude with speckle phase), written straight into the output arrays.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from .tracer_numpy import LUT_SIZE, SQ_DEG_SR

_M1, _M2 = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)
_P0, _P1, _P2, _P3, _P4 = (np.uint64(v) for v in (0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9,
                                                   0x27D4EB2F165667C5, 0xFD7046C5EF9AB54B))
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_PHASE_SCALE = 2.0 * math.pi / 2.0 ** 53


@njit(nogil=True, cache=True)
def _mix(x):
    x = (x ^ (x >> _S30)) * _M1
    x = (x ^ (x >> _S27)) * _M2
    return x ^ (x >> _S31)


@njit(nogil=True, cache=True)
def speckle_hash(seed, obj, local, c0, c1, c2):
    """53-bit hash of (seed uint64, object, local triangle, integer cell): the speckle phase is
    2 pi hash / 2^53, as in `tracer_numpy.speckle_phase`."""
    key = seed ^ (np.uint64(obj) * _P0)
    key ^= np.uint64(np.int64(local)) * _P1
    key = _mix(key)
    key ^= np.uint64(c0) * _P2
    key ^= np.uint64(c1) * _P3
    key ^= np.uint64(c2) * _P4
    return _mix(_mix(key)) >> _S11


@njit(nogil=True, cache=True)
def speckle_phase_one(seed, obj, local, c0, c1, c2):
    """Phase [rad] in [0, 2 pi) of one (seed, object, local triangle, integer cell)."""
    return np.float64(speckle_hash(seed, obj, local, c0, c1, c2)) * _PHASE_SCALE


# Taylor coefficients of sin and cos to x^17 / x^16: on |x| <= pi/4 the truncation error is < 1e-17
_SIN = tuple((-1.0) ** k / math.factorial(2 * k + 1) for k in range(9))
_COS = tuple((-1.0) ** k / math.factorial(2 * k) for k in range(9))


@njit(nogil=True, cache=True, error_model="numpy")
def cos_sin_turns(h):
    """(cos, sin) of 2 pi h / 2^53 for a 53-bit integer h, to a few ulp (as libm of the phase).

    The angle is split exactly into quarter turns q and a rest y in [-pi/4, pi/4] (v = 4 h / 2^53
    and v - q are exact in float64), so only y goes through the polynomials (Estrin's scheme in
    y^2, for a short dependency chain), and the quarter turns swap and negate without branches."""
    v = np.float64(np.int64(h)) * (4.0 / 2.0 ** 53)
    q = np.int64(math.floor(v + 0.5))
    y = (v - q) * (0.5 * math.pi)
    z = y * y
    z2 = z * z
    z4 = z2 * z2
    s = ((_SIN[0] + _SIN[1] * z) + z2 * (_SIN[2] + _SIN[3] * z)
         + z4 * ((_SIN[4] + _SIN[5] * z) + z2 * (_SIN[6] + _SIN[7] * z)) + (z4 * z4) * _SIN[8]) * y
    c = ((_COS[0] + _COS[1] * z) + z2 * (_COS[2] + _COS[3] * z)
         + z4 * ((_COS[4] + _COS[5] * z) + z2 * (_COS[6] + _COS[7] * z)) + (z4 * z4) * _COS[8])
    odd = (q & 1) == 1
    a = s if odd else c
    b = c if odd else s
    # quarter turn 0: (c, s), 1: (-s, c), 2: (-c, -s), 3: (s, -c)
    return a * (1.0 - 2.0 * (((q + 1) >> 1) & 1)), b * (1.0 - 2.0 * ((q >> 1) & 1))


@njit(nogil=True, cache=True, error_model="numpy")
def fan_gain_one(cos_az, cos_el, q_az, q_el, floor):
    """The separable cos^q pattern (`rig.AntennaPattern.relative_gain`) of a direction given by the
    cosines of its azimuth and elevation."""
    return max(max(cos_az, 0.0) ** q_az * max(cos_el, 0.0) ** q_el, floor)


@njit(nogil=True, cache=True, error_model="numpy")
def rx_gain(d0, d1, d2, q_az, q_el, floor):
    """`rig.AntennaPattern.relative_gain` of one sensor-frame direction (any length): the cosines of
    az = atan2(x, z) and el = asin(-y / |d|) without the round trip through the angles."""
    h = math.sqrt(d0 * d0 + d2 * d2)
    cos_az = d2 / h if h > 0 else 1.0
    u = min(max(-d1 / max(math.sqrt(d0 * d0 + d1 * d1 + d2 * d2), 1e-300), -1.0), 1.0)
    return fan_gain_one(cos_az, math.sqrt(1.0 - u * u), q_az, q_el, floor)


@njit(nogil=True, cache=True, error_model="numpy")
def fan_rows(az_edges, s_edges, fa, fs, r0, r1, dirs, gain, q_az, q_el, floor, with_gain):
    """Rows r0:r1 of the ray fan: directions into dirs [E * A, 3] and (with_gain) the transmit gain
    into gain [E * A]; fa, fs [E, A] the places of the rays in their cells."""
    n_az = az_edges.shape[0] - 1
    for r in range(r0, r1):
        ds = s_edges[r + 1] - s_edges[r]
        for a in range(n_az):
            az = az_edges[a] + fa[r, a] * (az_edges[a + 1] - az_edges[a])
            s = s_edges[r] + fs[r, a] * ds
            c = math.sqrt(1.0 - s * s)
            ca = math.cos(az)
            i = r * n_az + a
            dirs[i, 0] = c * math.sin(az)
            dirs[i, 1] = -s
            dirs[i, 2] = c * ca
            if with_gain:  # for these directions the pattern's azimuth and elevation are az and el
                gain[i] = fan_gain_one(ca, c, q_az, q_el, floor)


@njit(nogil=True, cache=True, error_model="numpy")
def rx_gains(blocked, c_p, w2s, q_az, q_el, floor):
    """Receive gain [C] toward the candidates' points c_p [C, 3] (world; w2s world-to-sensor);
    1 where blocked (not used)."""
    n = blocked.shape[0]
    out = np.ones(n)
    for i in range(n):
        if blocked[i]:
            continue
        p0, p1, p2 = c_p[i, 0], c_p[i, 1], c_p[i, 2]
        d0 = (p0 * w2s[0, 0] + p1 * w2s[0, 1] + p2 * w2s[0, 2]) + w2s[0, 3]
        d1 = (p0 * w2s[1, 0] + p1 * w2s[1, 1] + p2 * w2s[1, 2]) + w2s[1, 3]
        d2 = (p0 * w2s[2, 0] + p1 * w2s[2, 1] + p2 * w2s[2, 2]) + w2s[2, 3]
        out[i] = rx_gain(d0, d1, d2, q_az, q_el, floor)
    return out


@njit(nogil=True, cache=True)
def _rotate(dirs_s, rot, i, j):
    return dirs_s[i, 0] * rot[j, 0] + dirs_s[i, 1] * rot[j, 1] + dirs_s[i, 2] * rot[j, 2]


@njit(nogil=True, cache=True)
def primary_rays(dirs_s, rot, max_len):
    """Fan [N, 3] (sensor frame) -> float32 world directions [N, 3] and tmax [N] (all max_len)."""
    n = dirs_s.shape[0]
    d32 = np.empty((n, 3), np.float32)
    tmax = np.empty(n, np.float32)
    for i in range(n):
        for j in range(3):
            d32[i, j] = _rotate(dirs_s, rot, i, j)
        tmax[i] = max_len
    return d32, tmax


@njit(nogil=True, cache=True, error_model="numpy")
def shade_hits(prim, t_in, recompute_t, primary, last, eye, org, dirw, rot, length, weight, scale, ray, first,
               first_len, omega, v0, normals, lut_row, lut, kd, kappa, spec_norm, diff_norm, max_len, floor_w, off):
    """One bounce of a chunk of rays: closest hits -> (continuing rays, shadow-ray candidates).

    prim [N] triangle or -1; t_in [N] hit distances, used unless recompute_t: then the distance to
    the hit triangle's plane in float64 (a ray in the plane or behind counts as a miss), as the
    Embree backend's `intersect` does. ray [N] int32: the chunk's primary ray each ray continues.
    primary: org is `eye` for every ray, `dirw` are the fan's sensor-frame directions (turned to
    the world by `rot` here, as `primary_rays` does), `weight` is the fan's gain (the ray's weight
    is scale * gain * omega) and `ray` is unused; the hit points and their
    lengths are written into the chunk's tables `first` [n, 3] / `first_len` [n]. `omega` [n]: the
    solid angle of each primary ray. last: no continuing rays (state arrays are empty).

    Returns two tuples of arrays, rows in ray order: state (org [H, 3], dir [H, 3], o32, d32,
    tmax32, length, weight, ray) of the H hits, and candidates (o32, d32, tmax32 of the shadow rays;
    last point [C, 3], p_spec, p_diff, length, ray, triangle).
    """
    n = prim.shape[0]
    ns = 0 if last else n
    s_org = np.empty((ns, 3))
    s_dir = np.empty((ns, 3))
    s_o32 = np.empty((ns, 3), np.float32)
    s_d32 = np.empty((ns, 3), np.float32)
    s_tmax = np.empty(ns, np.float32)
    s_len = np.empty(ns)
    s_w = np.empty(ns)
    s_ray = np.empty(ns, np.int32)
    c_o32 = np.empty((n, 3), np.float32)
    c_d32 = np.empty((n, 3), np.float32)
    c_tmax = np.empty(n, np.float32)
    c_p = np.empty((n, 3))
    c_ps = np.empty(n)
    c_pd = np.empty(n)
    c_len = np.empty(n)
    c_ray = np.empty(n, np.int32)
    c_tri = np.empty(n, np.int32)
    k = 0
    c = 0
    for i in range(n):
        tri = prim[i]
        if tri < 0:
            continue
        if primary:
            d0, d1, d2 = _rotate(dirw, rot, i, 0), _rotate(dirw, rot, i, 1), _rotate(dirw, rot, i, 2)
            o0, o1, o2 = eye[0], eye[1], eye[2]
            r = i
        else:
            d0, d1, d2 = dirw[i, 0], dirw[i, 1], dirw[i, 2]
            o0, o1, o2 = org[i, 0], org[i, 1], org[i, 2]
            r = ray[i]
        n0, n1, n2 = normals[tri, 0], normals[tri, 1], normals[tri, 2]
        if recompute_t:
            dn = d0 * n0 + d1 * n1 + d2 * n2
            t = ((v0[tri, 0] - o0) * n0 + (v0[tri, 1] - o1) * n1 + (v0[tri, 2] - o2) * n2) / (1.0 if dn == 0 else dn)
            if dn == 0 or not t >= 0:
                continue
        else:
            t = t_in[i]
        p0, p1, p2 = o0 + t * d0, o1 + t * d1, o2 + t * d2
        cos_i = -(d0 * n0 + d1 * n1 + d2 * n2)
        if cos_i < 0:  # faces are two-sided: make the normal face the incoming ray
            n0, n1, n2 = -n0, -n1, -n2
        cos_i = abs(cos_i)
        ln = length[i] + t
        if primary:
            first[i, 0], first[i, 1], first[i, 2] = p0, p1, p2
            first_len[i] = ln
        wt = (scale * weight[i]) * omega[r] if primary else weight[i]
        x = min(cos_i, 1.0) * (LUT_SIZE - 1)
        i0 = min(np.int64(x), LUT_SIZE - 2)
        frac = x - i0
        li = lut_row[tri] + i0
        refl = lut[li] * (1.0 - frac) + lut[li + 1] * frac
        m0, m1, m2 = d0 + (2.0 * cos_i) * n0, d1 + (2.0 * cos_i) * n1, d2 + (2.0 * cos_i) * n2
        w0, w1, w2 = eye[0] - p0, eye[1] - p1, eye[2] - p2
        r_out = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
        w0, w1, w2 = w0 / r_out, w1 / r_out, w2 / r_out
        cos_s = w0 * n0 + w1 * n1 + w2 * n2
        cos_psi = m0 * w0 + m1 * w1 + m2 * w2
        base = wt * refl / (r_out * r_out)
        lobe = kappa[tri] * (cos_psi - 1.0)
        # exp underflows to exactly 0 below -745.2: skip the call there (far off the mirror direction)
        p_spec = base * spec_norm[tri] * (math.exp(lobe) if lobe > -746.0 else 0.0)
        p_diff = base * diff_norm[tri] * max(cos_s, 0.0)
        # the receive gain is <= 1: returns under the floor even at full gain need no shadow ray
        if cos_s > 0 and (ln + r_out) <= max_len and (p_spec + p_diff) * (SQ_DEG_SR / omega[r]) >= floor_w:
            c_o32[c, 0], c_o32[c, 1], c_o32[c, 2] = p0 + off * n0, p1 + off * n1, p2 + off * n2
            c_d32[c, 0], c_d32[c, 1], c_d32[c, 2] = w0, w1, w2
            c_p[c, 0], c_p[c, 1], c_p[c, 2] = p0, p1, p2
            c_tmax[c] = r_out - 2.0 * off
            c_ps[c] = p_spec
            c_pd[c] = p_diff
            c_len[c] = ln
            c_ray[c] = r
            c_tri[c] = tri
            c += 1
        if last:
            continue
        # specular continuation
        s_w[k] = wt * (1.0 - kd[tri]) * refl
        mn = math.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
        q0, q1, q2 = p0 + off * n0, p1 + off * n1, p2 + off * n2
        s_org[k, 0], s_org[k, 1], s_org[k, 2] = q0, q1, q2
        s_o32[k, 0], s_o32[k, 1], s_o32[k, 2] = q0, q1, q2
        e0, e1, e2 = m0 / mn, m1 / mn, m2 / mn
        s_dir[k, 0], s_dir[k, 1], s_dir[k, 2] = e0, e1, e2
        s_d32[k, 0], s_d32[k, 1], s_d32[k, 2] = e0, e1, e2
        s_len[k] = ln
        s_tmax[k] = max_len - ln
        s_ray[k] = r
        k += 1
    state = (s_org[:k], s_dir[:k], s_o32[:k], s_d32[:k], s_tmax[:k], s_len[:k], s_w[:k], s_ray[:k])
    cand = (c_o32[:c], c_d32[:c], c_tmax[:c], c_p[:c], c_ps[:c], c_pd[:c], c_len[:c], c_ray[:c], c_tri[:c])
    return state, cand


@njit(nogil=True, cache=True, error_model="numpy")
def count_returns(blocked, gain, primary, c_ps, c_pd, c_ray, omega, floor_w):
    """How many candidates `emit_returns` keeps: unblocked and above the floor after the receive
    gain. gain [C], or (primary) [n] per primary ray: a direct return comes back along its own ray."""
    m = 0
    for i in range(blocked.shape[0]):
        if blocked[i]:
            continue
        r = c_ray[i]
        g = gain[r] if primary else gain[i]
        if (c_ps[i] * g + c_pd[i] * g) * (SQ_DEG_SR / omega[r]) >= floor_w:
            m += 1
    return m


@njit(nogil=True, cache=True, error_model="numpy")
def emit_returns(blocked, gain, primary, c_p, c_ps, c_pd, c_len, c_ray, c_tri, first, first_len, omega, w2s,
                 floor_w, cell_inv, seed, object_id, local_triangle, first_s, last_s, interior, amp, obj, local, at):
    """Write the candidates `count_returns` keeps as path rows from row `at` on: first_s [P, 3] and
    last_s [P, 3] (sensor frame), interior [P], amp [P] complex (with the speckle phase of the
    diffuse part), obj [P] int32, local [P] int64 (object-local triangle). first / first_len /
    omega: the chunk's tables (`shade_hits`)."""
    k = at
    for i in range(blocked.shape[0]):
        if blocked[i]:
            continue
        r = c_ray[i]
        g = gain[r] if primary else gain[i]
        ps_ = c_ps[i] * g
        pd_ = c_pd[i] * g
        if not (ps_ + pd_) * (SQ_DEG_SR / omega[r]) >= floor_w:
            continue
        p0, p1, p2 = c_p[i, 0], c_p[i, 1], c_p[i, 2]
        for j in range(3):
            last_s[k, j] = (p0 * w2s[j, 0] + p1 * w2s[j, 1] + p2 * w2s[j, 2]) + w2s[j, 3]
        if primary:
            first_s[k, 0], first_s[k, 1], first_s[k, 2] = last_s[k, 0], last_s[k, 1], last_s[k, 2]
            interior[k] = 0.0
        else:
            f0, f1, f2 = first[r, 0], first[r, 1], first[r, 2]
            for j in range(3):
                first_s[k, j] = (f0 * w2s[j, 0] + f1 * w2s[j, 1] + f2 * w2s[j, 2]) + w2s[j, 3]
            interior[k] = c_len[i] - first_len[r]
        tri = c_tri[i]
        ob = object_id[tri]
        lo = local_triangle[tri]
        obj[k] = ob
        local[k] = lo
        cph, sph = cos_sin_turns(speckle_hash(seed, ob, lo, np.int64(math.floor(p0 * cell_inv + 0.5)),
                                              np.int64(math.floor(p1 * cell_inv + 0.5)),
                                              np.int64(math.floor(p2 * cell_inv + 0.5))))
        a_d = math.sqrt(pd_)
        amp[k] = complex(math.sqrt(ps_) + a_d * cph, a_d * sph)
        k += 1
    return k - at
