"""Independent physical-optics references for the tracer's known-answer tests.

Written apart from the tracer (no import of its physics): direct PO integrals on fine grids of the
exact geometry, with image theory for perfectly conducting and dielectric reflectors, as point
scatterers that the tests push through the same IF synthesis and range FFT as the tracer's paths.
Conventions: a scatterer's IF amplitude is the conjugate of its physical (exp(+j omega t))
amplitude; a PEC footprint radiates -j k / (4 pi R) (2 n x (k x E))_t dA.
"""
from __future__ import annotations

import itertools
import math

import numpy as np

from rimr.dataset.processing import range_fft

C = 299_792_458.0


def centre_wavelength(rig) -> float:
    c = rig.chirp
    return C / (c.start_freq_hz + 0.5 * c.bandwidth_hz)


def range_peak(paths, rig, n_fft: int = 2048) -> float:
    """Largest magnitude of the antenna-averaged, windowed range profile of `paths`."""
    from rimr.simulator.radar.signal import synthesize_if
    x = synthesize_if(paths, rig)
    return float(np.abs(range_fft(x, n_fft=n_fft)).mean(axis=0).max())


def _path_set(first, last, interior, amp, bounces):
    from rimr.simulator.radar.paths import PathSet
    n = len(amp)
    return PathSet(first, last, interior, amp, np.zeros(n, np.int32), np.zeros(n, np.int64),
                   np.full(n, bounces, np.int8))


def _polarisation(rig, pose):
    """World field vector the rig's elements radiate toward world directions (Ludwig-3, written
    here again from its definition)."""
    psi = math.radians(rig.antenna.polarization_deg)
    rot = pose[:3, :3]

    def field(k_world):
        d = k_world @ rot
        x, y, z = d[:, 0], d[:, 1], d[:, 2]
        w = 1.0 / (1.0 + z)
        ex = np.stack([1 - x * x * w, -x * y * w, -x], 1)
        ey = np.stack([-x * y * w, 1 - y * y * w, -y], 1)
        e = math.cos(psi) * ex - math.sin(psi) * ey
        e /= np.linalg.norm(e, axis=1, keepdims=True)
        return e @ rot.T
    return field


def _gain(rig, pose, points, eye):
    d = (points - eye) @ pose[:3, :3]
    return rig.antenna.relative_gain(d / np.linalg.norm(d, axis=1, keepdims=True))


def _scatterers(rig, pose, eye, first, last, interior, e_in, k_in, r_in, normal, cell, bounces):
    """IF point scatterers of PEC footprint cells at `last` lit by a wave of field e_in along k_in that
    left the radar toward `first` and travelled r_in to the cell; `cell` the cells' exact phase
    integrals (area times the in-cell phase factor)."""
    from rimr.simulator.geometry import invert_pose, transform_points
    lam = centre_wavelength(rig)
    k = 2 * math.pi / lam
    w = eye - last
    r_out = np.linalg.norm(w, axis=1)
    w /= r_out[:, None]
    n = normal * np.sign(-(k_in * normal).sum(1))[:, None]
    j = 2.0 * np.cross(n, np.cross(k_in, e_in))
    v = j - (j * w).sum(1)[:, None] * w
    pol = _polarisation(rig, pose)
    e_rx = pol(-w)
    s = math.sqrt(4 * math.pi) * (-1j * k / (4 * math.pi)) * (v * e_rx).sum(1) * cell
    pt = rig.receiver.tx_power_w
    gt, gr = 10 ** (rig.antenna.tx_gain_dbi / 10), 10 ** (rig.antenna.rx_gain_dbi / 10)
    amp = (np.sqrt(pt * gt * _gain(rig, pose, first, eye) / (4 * math.pi)) / r_in * s
           * np.sqrt(gr * _gain(rig, pose, last, eye)) * lam / (4 * math.pi * r_out))
    lit = (w * n).sum(1) > 0
    w2s = invert_pose(pose)
    sel = np.nonzero(lit)[0]
    return _path_set(transform_points(w2s, first[sel]), transform_points(w2s, last[sel]), interior[sel],
                     np.conj(amp[sel]), bounces)


def plate_paths(rig, pose, corners, n: int = 600):
    """Single-bounce PO of a flat PEC quad `corners` [4, 3] (world) on an n x n grid of cells, each
    with its exact linear-phase integral (area sinc sinc)."""
    lam = centre_wavelength(rig)
    k = 2 * math.pi / lam
    eye = pose[:3, 3]
    q = np.asarray(corners, float)
    eu, ev = (q[1] - q[0]) / n, (q[3] - q[0]) / n
    u = np.arange(n) + 0.5
    uu, vv = np.meshgrid(u, u, indexing="ij")
    x = (q[0] + uu[..., None] * eu + vv[..., None] * ev).reshape(-1, 3)
    d = x - eye
    r = np.linalg.norm(d, axis=1)
    kin = d / r[:, None]
    normal = np.cross(eu, ev)
    area = np.linalg.norm(normal)
    normal = np.broadcast_to(normal / area, x.shape)
    # the two-way phase changes across the cell along its edges
    sinc = lambda a: np.sinc(a / np.pi)
    cell = area * sinc(k * (kin @ eu)) * sinc(k * (kin @ ev))
    e_in = _polarisation(rig, pose)(kin)
    return _scatterers(rig, pose, eye, x, x, np.zeros(len(x)), e_in, kin, r, normal, cell, 1)


def _reflect(p, q0, n):
    return p - 2.0 * np.dot(p - q0, n) * n


def _inside(p, quad):
    c = quad.mean(0)
    n = np.cross(quad[1] - quad[0], quad[2] - quad[0])
    ok = np.ones(len(p), bool)
    for i in range(4):
        a, b = quad[i], quad[(i + 1) % 4]
        ok &= (np.cross(b - a, p - a) @ n) * (np.cross(b - a, c - a) @ n) >= 0
    return ok


def corner_paths(rig, pose, faces, bounces: int, n: int = 500, ground=None):
    """Multi-bounce GO-PO of PEC quads `faces` (world [4, 3] each) by image theory: for every
    ordering of `bounces` faces, the last face is lit from the radar's image through the earlier
    ones where the ray from each image crosses the previous face inside it; PO on an n x n grid of
    the last face. `ground`: (eps, rms_height) of an infinite ground z = 0 instead of the first face
    of a two-bounce path (image theory with its Fresnel and roughness coefficients)."""
    lam = centre_wavelength(rig)
    k = 2 * math.pi / lam
    eye = pose[:3, 3]
    pol = _polarisation(rig, pose)
    rows = []
    nf = len(faces) + (1 if ground is not None else 0)
    for seq in itertools.permutations(range(nf), bounces):
        if any(seq[i] == seq[i + 1] for i in range(bounces - 1)):
            continue
        if ground is not None and seq[-1] == len(faces):
            continue  # PO only on the faces; the reversed ordering is the same path (reciprocity)
        quads, normals, is_ground = [], [], []
        for s in seq:
            if s == len(faces):
                quads.append(np.zeros((4, 3)))
                normals.append(np.array([0.0, 0.0, 1.0]))
                is_ground.append(True)
            else:
                f = np.asarray(faces[s], float)
                nn = np.cross(f[1] - f[0], f[3] - f[0])
                quads.append(f)
                normals.append(nn / np.linalg.norm(nn))
                is_ground.append(False)
        images = [eye]
        for q, nn in zip(quads[:-1], normals[:-1]):
            images.append(_reflect(images[-1], q[0], nn))
        last = quads[-1]
        u = (np.arange(n) + 0.5) / n
        uu, vv = np.meshgrid(u, u, indexing="ij")
        x = (last[0] + uu[..., None] * (last[1] - last[0]) + vv[..., None] * (last[3] - last[0])).reshape(-1, 3)
        da = np.linalg.norm(np.cross(last[1] - last[0], last[3] - last[0])) / n ** 2
        ok = np.ones(len(x), bool)
        cur, pts = x.copy(), [x]
        for j in range(bounces - 1, 0, -1):
            src, q, nn = images[j], quads[j - 1], normals[j - 1]
            d = cur - src
            dn = d @ nn
            t = ((q[0] - src) @ nn) / np.where(np.abs(dn) < 1e-12, 1e-12, dn)
            hit = src + t[:, None] * d
            ok &= (t > 0) & (t < 1)
            if not is_ground[j - 1]:
                ok &= _inside(hit, q)
            pts.insert(0, hit)
            cur = hit
        first = pts[0]
        kin = x - images[-1]
        r_in = np.linalg.norm(kin, axis=1)
        kin /= r_in[:, None]
        k0 = first - eye
        k0 /= np.linalg.norm(k0, axis=1, keepdims=True)
        e = pol(k0)
        kk = k0
        for q, nn, g in zip(quads[:-1], normals[:-1], is_ground[:-1]):
            kr = kk - 2 * (kk @ nn)[:, None] * nn
            if g:
                eps, rms = ground
                cos_i = np.abs(kk @ nn)
                root = np.sqrt(eps - (1 - cos_i ** 2))
                r_te = (cos_i - root) / (cos_i + root)
                r_tm = (eps * cos_i - root) / (eps * cos_i + root)
                rho = np.exp(-2 * (k * rms * cos_i) ** 2)
                es = np.cross(kk, nn)
                es /= np.linalg.norm(es, axis=1, keepdims=True)
                ep, ep2 = np.cross(es, kk), np.cross(es, kr)
                e = (rho * r_te * (e * es).sum(1))[:, None] * es + (rho * r_tm * (e * ep).sum(1))[:, None] * ep2
            else:
                e = -e + 2 * (e @ nn)[:, None] * nn
            kk = kr
        interior = np.zeros(len(x))
        for a, b in zip(pts[:-1], pts[1:]):
            interior += np.linalg.norm(b - a, axis=1)
        sel = np.nonzero(ok)[0]
        ps = _scatterers(rig, pose, eye, first[sel], x[sel], interior[sel], e[sel], kin[sel], r_in[sel],
                         np.broadcast_to(normals[-1], (len(sel), 3)), np.full(len(sel), da), bounces)
        if ground is not None:  # the reversed ordering (PO on the ground) carries the same return
            ps = type(ps)(ps.first_m, ps.last_m, ps.interior_m, 2.0 * ps.amplitude, ps.object_id, ps.triangle_id,
                          ps.bounces)
        rows.append(ps)
    from rimr.simulator.radar.paths import PathSet
    return PathSet.concat(rows)


def sphere_rcs(radius: float, nearest_range: float) -> float:
    """GO backscatter of a perfectly conducting sphere seen from `nearest_range` to its surface:
    pi a^2 (R / (R + a))^2 (the reflected wave's divergence at a finite distance)."""
    return math.pi * radius ** 2 * (nearest_range / (nearest_range + radius)) ** 2


def slab_transfer_matrix(cos_i: float, eps: complex, thickness: float, k: float, pol: str):
    """Reflection and transmission of a homogeneous slab in air by the characteristic-matrix method
    (Born & Wolf), an independent route to the slab formulas: (r, t) with t relative to free space
    across the slab (the phase k d cos removed)."""
    eps = np.conj(eps)  # Born & Wolf write exp(-i omega t): a lossy medium has Im(eps) > 0 there
    sin2 = 1 - cos_i ** 2
    kz1 = cos_i
    kz2 = np.sqrt(eps - sin2)
    if pol == "TE":
        y1, y2 = kz1, kz2
    else:
        y1, y2 = kz1, kz2 / eps  # admittances of the TM wave ~ kz / eps
    delta = k * thickness * kz2
    m = np.array([[np.cos(delta), -1j * np.sin(delta) / y2], [-1j * y2 * np.sin(delta), np.cos(delta)]])
    num_r = (m[0, 0] + m[0, 1] * y1) * y1 - (m[1, 0] + m[1, 1] * y1)
    den = (m[0, 0] + m[0, 1] * y1) * y1 + (m[1, 0] + m[1, 1] * y1)
    r = num_r / den
    t = 2 * y1 / den * np.exp(-1j * k * thickness * kz1)
    return np.conj(r), np.conj(t)
