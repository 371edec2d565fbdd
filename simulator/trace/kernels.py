"""Compiled kernels of the SBR-PO tracer (`simulator/trace/tracer.py`): numba, nogil, one loop per stage.

Every kernel keeps the order of its inputs, so the tracer's output does not depend on threads.
Vectors are passed as separate float64 / complex128 columns of [N, 3] arrays; the closed forms
(Fresnel, slab, roughness, footprint integrals, PO radiation) come from `simulator/po.py`.
"""
from __future__ import annotations

import cmath
import math

import numpy as np
from numba import njit

from .po import (apply_te_tm, coherent_factor, fresnel_te_tm, po_radiation, simplex_phase_integral, sinc, slab_te_tm,
                 triangle_phase_integral)

#: tube status codes of `classify_tubes`
DEAD, REGULAR, BOUNDARY, SHAPE = 0, 1, 2, 3
#: return-leg classes of a corner hit toward the radar
RET_BLOCKED, RET_FREE, RET_GLASS = 0, 1, 2

_M1, _M2 = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)
_P0, _P1, _P2, _P3, _P4 = (np.uint64(v) for v in (0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9,
                                                   0x27D4EB2F165667C5, 0xFD7046C5EF9AB54B))
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)


@njit(nogil=True, cache=True)
def _mix(x):
    x = (x ^ (x >> _S30)) * _M1
    x = (x ^ (x >> _S27)) * _M2
    return x ^ (x >> _S31)


@njit(nogil=True, cache=True)
def speckle_phase(seed, obj, local, c0, c1, c2):
    """Phase [rad] in [0, 2 pi) of (seed uint64, object, local triangle, integer surface cell):
    a 53-bit splitmix hash, the same for every antenna and view of a sample."""
    key = seed ^ (np.uint64(obj) * _P0)
    key ^= np.uint64(np.int64(local)) * _P1
    key = _mix(key)
    key ^= np.uint64(c0) * _P2
    key ^= np.uint64(c1) * _P3
    key ^= np.uint64(c2) * _P4
    return np.float64(_mix(_mix(key)) >> _S11) * (2.0 * math.pi / 2.0 ** 53)


@njit(nogil=True, cache=True)
def hits(prim, org, dirs, v0, normals):
    """Closest hits in float64: prim [N] (-1 = miss) -> valid [N], t [N], point [N, 3], normal facing
    the incoming ray [N, 3], cos of incidence [N]. The distance is recomputed from the hit
    triangle's plane (the caster traverses in float32); a ray in the plane or behind is a miss."""
    n = prim.shape[0]
    valid = np.zeros(n, np.bool_)
    t = np.zeros(n)
    p = np.zeros((n, 3))
    nn = np.zeros((n, 3))
    cos = np.zeros(n)
    for i in range(n):
        tri = prim[i]
        if tri < 0:
            continue
        n0, n1, n2 = normals[tri, 0], normals[tri, 1], normals[tri, 2]
        d0, d1, d2 = dirs[i, 0], dirs[i, 1], dirs[i, 2]
        dn = d0 * n0 + d1 * n1 + d2 * n2
        if dn == 0.0:
            continue
        ti = ((v0[tri, 0] - org[i, 0]) * n0 + (v0[tri, 1] - org[i, 1]) * n1 + (v0[tri, 2] - org[i, 2]) * n2) / dn
        if not ti >= 0.0:
            continue
        if dn > 0.0:
            n0, n1, n2 = -n0, -n1, -n2
        valid[i] = True
        t[i] = ti
        p[i, 0], p[i, 1], p[i, 2] = org[i, 0] + ti * d0, org[i, 1] + ti * d1, org[i, 2] + ti * d2
        nn[i, 0], nn[i, 1], nn[i, 2] = n0, n1, n2
        cos[i] = abs(dn)
    return valid, t, p, nn, cos


@njit(nogil=True, cache=True)
def _quad_into(pa, pb, pc, pd, cen, u, v, nq):
    """Writes the centroid, edge vectors u, v (means of opposite edges) and unit normal (0 for a
    degenerate quad) of the quad of corner points pa, pb, pc, pd (cell order 00, 10, 11, 01) into
    cen, u, v, nq [3]; returns its area."""
    for j in range(3):
        cen[j] = 0.25 * (pa[j] + pb[j] + pc[j] + pd[j])
        u[j] = 0.5 * ((pb[j] - pa[j]) + (pc[j] - pd[j]))
        v[j] = 0.5 * ((pd[j] - pa[j]) + (pc[j] - pb[j]))
    x0 = u[1] * v[2] - u[2] * v[1]
    x1 = u[2] * v[0] - u[0] * v[2]
    x2 = u[0] * v[1] - u[1] * v[0]
    area = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
    if area > 0:
        nq[0], nq[1], nq[2] = x0 / area, x1 / area, x2 / area
    else:
        nq[0], nq[1], nq[2] = 0.0, 0.0, 0.0
    return area


@njit(nogil=True, cache=True)
def _quad(p, ci):
    """Centroid, edge vectors u, v, unit normal and area of the quad of corner points p[ci[0..3]]
    (`_quad_into`)."""
    cen = np.empty(3)
    u = np.empty(3)
    v = np.empty(3)
    nq = np.empty(3)
    area = _quad_into(p[ci[0]], p[ci[1]], p[ci[2]], p[ci[3]], cen, u, v, nq)
    return cen, u, v, nq, area


@njit(nogil=True, cache=True)
def classify_tubes(corner, valid, tri, p, nrm, tri_obj, tri_mat, ret_class, plane_tol, cos_tight, cos_loose):
    """Status of every tube from its four corner hits (corner [T, 4] ray indices, -1 = no ray):
    DEAD (all corners missed), REGULAR (one object and material, the four points on one plane within
    plane_tol, every normal within acos(cos_tight) of the quad's, one return-leg class), SHAPE (as
    regular but curved: off the plane or normals within acos(cos_loose) only), BOUNDARY (anything
    else: an edge, a silhouette, a shadow line). Also the quad's centroid, edge vectors, normal
    (facing the rays) and area."""
    nt = corner.shape[0]
    status = np.zeros(nt, np.int8)
    cen = np.zeros((nt, 3))
    eu = np.zeros((nt, 3))
    ev = np.zeros((nt, 3))
    nq = np.zeros((nt, 3))
    area = np.zeros(nt)
    for i in range(nt):
        ci = corner[i]
        n_hit = 0
        for j in range(4):
            if ci[j] >= 0 and valid[ci[j]]:
                n_hit += 1
        if n_hit == 0:
            continue
        if n_hit < 4:
            status[i] = BOUNDARY
            continue
        a = ci[0]
        same = True
        for j in range(1, 4):
            b = ci[j]
            if tri_obj[tri[b]] != tri_obj[tri[a]] or tri_mat[tri[b]] != tri_mat[tri[a]] or \
                    ret_class[b] != ret_class[a]:
                same = False
        if not same:
            status[i] = BOUNDARY
            continue
        c, u, v, n, ar = _quad(p, ci)
        if ar == 0.0:
            status[i] = BOUNDARY
            continue
        if n[0] * nrm[a, 0] + n[1] * nrm[a, 1] + n[2] * nrm[a, 2] < 0:  # face the incoming rays
            n[0], n[1], n[2] = -n[0], -n[1], -n[2]
        worst_cos = 1.0
        worst_off = 0.0
        half_diag = 0.0
        for j in range(4):
            b = ci[j]
            cs = n[0] * nrm[b, 0] + n[1] * nrm[b, 1] + n[2] * nrm[b, 2]
            worst_cos = min(worst_cos, cs)
            d0, d1, d2 = p[b, 0] - c[0], p[b, 1] - c[1], p[b, 2] - c[2]
            worst_off = max(worst_off, abs(d0 * n[0] + d1 * n[1] + d2 * n[2]))
            half_diag = max(half_diag, math.sqrt(d0 * d0 + d1 * d1 + d2 * d2))
        for j in range(3):
            cen[i, j], eu[i, j], ev[i, j], nq[i, j] = c[j], u[j], v[j], n[j]
        area[i] = ar
        # the surface between the corners: a normal that turns by angle a over the half diagonal d
        # bulges by about a d / 2 (a cap whose corners lie in one plane is not flat)
        sag = math.acos(min(max(worst_cos, -1.0), 1.0)) * half_diag * 0.5
        if worst_off <= plane_tol and sag <= plane_tol and worst_cos >= cos_tight:
            status[i] = REGULAR
        elif worst_cos >= cos_loose:
            status[i] = SHAPE
        else:
            status[i] = BOUNDARY
    return status, cen, eu, ev, nq, area


@njit(nogil=True, cache=True)
def surface_coefficients(cos_i, m, eps, thickness, rms, k):
    """(r_TE, r_TM) without roughness, coherent factor rho, (t_TE, t_TM) (0 unless a slab) of
    material m at incidence cos_i."""
    if thickness[m] > 0.0:
        r_te, r_tm, t_te, t_tm = slab_te_tm(cos_i, eps[m], thickness[m], k)
    else:
        r_te, r_tm = fresnel_te_tm(cos_i, eps[m])
        t_te, t_tm = 0j, 0j
    return r_te, r_tm, coherent_factor(cos_i, k, rms[m]), t_te, t_tm


@njit(nogil=True, cache=True)
def _radiate(c0, c1, c2, n0, n1, n2, k0, k1, k2, e0, e1, e2, integral, lit, a_full, p_tube, m, ob, lo, eye, eps,
             thickness, rms, k, speckle_seed, cell_inv, diffuse_on):
    """PO and diffuse radiated vectors of a lit planar footprint (see `tube_fields`): centroid c,
    normal n facing the wave, incident direction kin and field e, phase integral `integral` over the
    lit part of area `lit` of a tube footprint of area `a_full` that carries p_tube [W]."""
    f_po = np.zeros(3, np.complex128)
    f_d = np.zeros(3, np.complex128)
    w0, w1, w2 = eye[0] - c0, eye[1] - c1, eye[2] - c2
    r_out = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    w0, w1, w2 = w0 / r_out, w1 / r_out, w2 / r_out
    cos_i = -(k0 * n0 + k1 * n1 + k2 * n2)
    if cos_i <= 1e-6 or a_full <= 0.0:
        return f_po, f_d
    r_te, r_tm, rho, _, _ = surface_coefficients(cos_i, m, eps, thickness, rms, k)
    amp = math.sqrt(p_tube / (a_full * cos_i))
    v0, v1, v2 = po_radiation(e0, e1, e2, k0, k1, k2, n0, n1, n2, rho * r_te, rho * r_tm, w0, w1, w2)
    g = -1j * (math.sqrt(4.0 * math.pi) * k / (4.0 * math.pi)) * integral * amp
    f_po[0], f_po[1], f_po[2] = g * v0, g * v1, g * v2
    if not diffuse_on or rho >= 1.0:
        return f_po, f_d
    kd = k0 * n0 + k1 * n1 + k2 * n2
    x0, x1, x2 = apply_te_tm(e0, e1, e2, k0, k1, k2, n0, n1, n2, r_te, r_tm,
                             k0 - 2 * kd * n0, k1 - 2 * kd * n1, k2 - 2 * kd * n2)
    refl = (x0 * x0.conjugate() + x1 * x1.conjugate() + x2 * x2.conjugate()).real
    cos_s = w0 * n0 + w1 * n1 + w2 * n2
    if refl <= 0.0 or cos_s <= 0.0:
        return f_po, f_d
    # the diffuse wave keeps the reflected polarisation, made transverse to the way out
    xs = x0 * w0 + x1 * w1 + x2 * w2
    x0, x1, x2 = x0 - xs * w0, x1 - xs * w1, x2 - xs * w2
    xm = math.sqrt((x0 * x0.conjugate() + x1 * x1.conjugate() + x2 * x2.conjugate()).real)
    if xm <= 0.0:
        return f_po, f_d
    p_d = p_tube * (lit / a_full) * refl * (1.0 - rho * rho)
    ph = speckle_phase(speckle_seed, ob, lo, np.int64(math.floor(c0 * cell_inv + 0.5)),
                       np.int64(math.floor(c1 * cell_inv + 0.5)), np.int64(math.floor(c2 * cell_inv + 0.5)))
    sd = math.sqrt(4.0 * p_d * cos_s) * complex(math.cos(ph), math.sin(ph)) / xm
    f_d[0], f_d[1], f_d[2] = sd * x0, sd * x1, sd * x2
    return f_po, f_d


@njit(nogil=True, cache=True)
def _reference_length(verts, lin, nv, c0, c1, c2, src):
    """Incident path length at the centroid c of a footprint from its vertices' lengths: their mean,
    corrected by the image source's own mean-minus-centroid (exact for flat reflections)."""
    lin_mean = 0.0
    dimg = 0.0
    for j in range(nv):
        lin_mean += lin[j] / nv
        s0, s1, s2 = verts[j, 0] - src[0], verts[j, 1] - src[1], verts[j, 2] - src[2]
        dimg += math.sqrt(s0 * s0 + s1 * s1 + s2 * s2) / nv
    s0, s1, s2 = c0 - src[0], c1 - src[1], c2 - src[2]
    return lin_mean - (dimg - math.sqrt(s0 * s0 + s1 * s1 + s2 * s2))


@njit(nogil=True, cache=True)
def tube_fields(cen, area, kin, jin, nq, fraction, mat, obj, loc, p_tube, eye, eps, thickness, rms, k,
                speckle_seed, cell_inv, diffuse_on):
    """Radiated amplitude vectors toward the radar of T quad footprints.

    Footprint i is the planar quad of centroid cen[i] and area area[i] (`classify_tubes`) with unit
    normal nq[i] facing the incoming wave, lit by a tube of power p_tube[i] [W] arriving along
    kin[i] with the mean field vector jin[i] (relative to the launch field; carries every earlier
    interaction); `fraction` of it is lit. Returns, per footprint:
    - F_po = sqrt(P / A_perp) s for a phase integral equal to the lit area: s = sqrt(4 pi)
      (-j k / 4 pi) V I is the footprint's RCS amplitude vector (`po.po_radiation`, with the
      coherent roughness factor on the reflection); the phase integral itself is the caller's
      (`subcell_terms`);
    - F_d = sqrt(4 P_d cos_s) e_d exp(j phi): a Lambertian part of power P_d = P |E_r|^2 (1 - rho^2),
      polarised as the reflected wave (made transverse), with the hashed speckle phase phi;
    the received amplitude of either is (e_rx . F) sqrt(G_r) lambda / (4 pi R_out).
    Rows are independent (thread-safe, order-preserving)."""
    nt = cen.shape[0]
    f_po = np.zeros((nt, 3), np.complex128)
    f_d = np.zeros((nt, 3), np.complex128)
    for i in range(nt):
        lit = area[i] * fraction[i]
        fp, fd = _radiate(cen[i, 0], cen[i, 1], cen[i, 2], nq[i, 0], nq[i, 1], nq[i, 2], kin[i, 0], kin[i, 1],
                          kin[i, 2], jin[i, 0], jin[i, 1], jin[i, 2], complex(lit), lit, area[i], p_tube[i], mat[i],
                          obj[i], loc[i], eye, eps, thickness, rms, k, speckle_seed, cell_inv, diffuse_on)
        f_po[i] = fp
        f_d[i] = fd
    return f_po, f_d


@njit(nogil=True, cache=True)
def polygon_fields(verts, nvert, lin, a_full, kin, jin, nq, mat, obj, loc, p_tube, src, eye, eps, thickness, rms, k,
                   speckle_seed, cell_inv, diffuse_on):
    """As `tube_fields` for the lit part of a tube's footprint: a convex polygon verts[i, :nvert[i]]
    (3 to 5 vertices in order) with incident lengths lin[i] at its vertices, cut from a footprint of
    area a_full[i]. The phase integral is exact for a phase linear on each triangle of the fan from
    vertex 0 (`po.triangle_phase_integral`), relative to the polygon's centroid."""
    nt = verts.shape[0]
    cen = np.zeros((nt, 3))
    f_po = np.zeros((nt, 3), np.complex128)
    f_d = np.zeros((nt, 3), np.complex128)
    lin_c = np.zeros(nt)
    ltot = np.empty(5)
    for i in range(nt):
        nv = nvert[i]
        # centroid by area over the fan
        tot = 0.0
        c0 = c1 = c2 = 0.0
        for j in range(1, nv - 1):
            a0, a1, a2 = verts[i, j, 0] - verts[i, 0, 0], verts[i, j, 1] - verts[i, 0, 1], verts[i, j, 2] - verts[i, 0, 2]
            b0, b1, b2 = (verts[i, j + 1, 0] - verts[i, 0, 0], verts[i, j + 1, 1] - verts[i, 0, 1],
                          verts[i, j + 1, 2] - verts[i, 0, 2])
            x0, x1, x2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
            at = 0.5 * math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
            tot += at
            c0 += at * (verts[i, 0, 0] + verts[i, j, 0] + verts[i, j + 1, 0]) / 3.0
            c1 += at * (verts[i, 0, 1] + verts[i, j, 1] + verts[i, j + 1, 1]) / 3.0
            c2 += at * (verts[i, 0, 2] + verts[i, j, 2] + verts[i, j + 1, 2]) / 3.0
        if tot <= 0.0:
            continue
        c0, c1, c2 = c0 / tot, c1 / tot, c2 / tot
        cen[i, 0], cen[i, 1], cen[i, 2] = c0, c1, c2
        for j in range(nv):
            q0, q1, q2 = verts[i, j, 0] - eye[0], verts[i, j, 1] - eye[1], verts[i, j, 2] - eye[2]
            ltot[j] = lin[i, j] + math.sqrt(q0 * q0 + q1 * q1 + q2 * q2)
        lc = _reference_length(verts[i], lin[i], nv, c0, c1, c2, src[i])
        w0, w1, w2 = eye[0] - c0, eye[1] - c1, eye[2] - c2
        lref = lc + math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
        lin_c[i] = lc
        integral = 0j
        for j in range(1, nv - 1):
            a0, a1, a2 = verts[i, j, 0] - verts[i, 0, 0], verts[i, j, 1] - verts[i, 0, 1], verts[i, j, 2] - verts[i, 0, 2]
            b0, b1, b2 = (verts[i, j + 1, 0] - verts[i, 0, 0], verts[i, j + 1, 1] - verts[i, 0, 1],
                          verts[i, j + 1, 2] - verts[i, 0, 2])
            x0, x1, x2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
            at = 0.5 * math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
            integral += triangle_phase_integral(at, k * (ltot[0] - lref), k * (ltot[j] - lref), k * (ltot[j + 1] - lref))
        # the IF sign of a path phase is exp(+j k L); the PO kernel works in the physical sign
        fp, fd = _radiate(c0, c1, c2, nq[i, 0], nq[i, 1], nq[i, 2], kin[i, 0], kin[i, 1], kin[i, 2], jin[i, 0],
                          jin[i, 1], jin[i, 2], integral.conjugate(), tot, a_full[i], p_tube[i], mat[i], obj[i],
                          loc[i], eye, eps, thickness, rms, k, speckle_seed, cell_inv, diffuse_on)
        f_po[i] = fp
        f_d[i] = fd
    return cen, f_po, f_d, lin_c


@njit(nogil=True, cache=True)
def spawn(parent, branch, org, dirs, L, J, t, p, nrm, cos, tri, tri_mat, eps, thickness, rms, k, off):
    """Rays of the next bounce: for each (parent ray, branch) the reflected (branch 0) or, on a slab,
    the transmitted (branch 1) continuation: origin just off the surface, direction, unfolded length
    and field after the interaction's TE / TM coefficients (times the coherent factor for a
    reflection)."""
    n = parent.shape[0]
    o2 = np.empty((n, 3))
    d2 = np.empty((n, 3))
    l2 = np.empty(n)
    j2 = np.empty((n, 3), np.complex128)
    for r in range(n):
        i = parent[r]
        d0, d1, dd2 = dirs[i, 0], dirs[i, 1], dirs[i, 2]
        n0, n1, n2 = nrm[i, 0], nrm[i, 1], nrm[i, 2]
        m = tri_mat[tri[i]]
        r_te, r_tm, rho, t_te, t_tm = surface_coefficients(cos[i], m, eps, thickness, rms, k)
        l2[r] = L[i] + t[i]
        if branch[r] == 0:
            kd = d0 * n0 + d1 * n1 + dd2 * n2
            e0, e1, e2 = d0 - 2 * kd * n0, d1 - 2 * kd * n1, dd2 - 2 * kd * n2
            mm = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
            e0, e1, e2 = e0 / mm, e1 / mm, e2 / mm
            x0, x1, x2 = apply_te_tm(J[i, 0], J[i, 1], J[i, 2], d0, d1, dd2, n0, n1, n2, rho * r_te, rho * r_tm,
                                     e0, e1, e2)
            s = off
        else:
            e0, e1, e2 = d0, d1, dd2
            x0, x1, x2 = apply_te_tm(J[i, 0], J[i, 1], J[i, 2], d0, d1, dd2, n0, n1, n2, t_te, t_tm, d0, d1, dd2)
            s = -off
        o2[r, 0], o2[r, 1], o2[r, 2] = p[i, 0] + s * n0, p[i, 1] + s * n1, p[i, 2] + s * n2
        d2[r, 0], d2[r, 1], d2[r, 2] = e0, e1, e2
        j2[r, 0], j2[r, 1], j2[r, 2] = x0, x1, x2
    return o2, d2, l2, j2


@njit(nogil=True, cache=True)
def plane_points(corner, org, dirs, L, pt, nr):
    """For each tube (corner [T, 4]) the four corner rays (origin, direction, length so far)
    intersected with the plane through pt[T] with normal nr[T]: points [T, 4, 3], incident lengths
    [T, 4] and ok [T] (False where a ray is parallel to the plane or the plane is behind it)."""
    nt = corner.shape[0]
    q = np.zeros((nt, 4, 3))
    lin = np.zeros((nt, 4))
    ok = np.ones(nt, np.bool_)
    for i in range(nt):
        for j in range(4):
            b = corner[i, j]
            dn = dirs[b, 0] * nr[i, 0] + dirs[b, 1] * nr[i, 1] + dirs[b, 2] * nr[i, 2]
            if abs(dn) < 1e-9:
                ok[i] = False
                break
            tt = ((pt[i, 0] - org[b, 0]) * nr[i, 0] + (pt[i, 1] - org[b, 1]) * nr[i, 1]
                  + (pt[i, 2] - org[b, 2]) * nr[i, 2]) / dn
            if tt < 0:
                ok[i] = False
                break
            for x in range(3):
                q[i, j, x] = org[b, x] + tt * dirs[b, x]
            lin[i, j] = L[b] + tt
    return q, lin, ok


#: term kinds of `_tri_terms`
TERM_VERTEX, TERM_EDGE, TERM_CENTROID = 0, 1, 2
#: most sub-cells per footprint edge `subcell_terms` takes
MAX_SUB = 8


@njit(nogil=True, cache=True)
def _tri_terms(out_t, out_kind, out_i, out_j, out_c, out_p, out_l, n, tube, scale, pts, lin, ph, a, b, c, area,
               split, k):
    """Append the terms of the phase integral over triangle (a, b, c) of a footprint (vertex phases
    ph, area): 2 A exp(j ph_a) E2 = -2 A g[ph_a, ph_b, ph_c], g = exp(j x), written in a stable
    divided-difference form: three vertex terms when every pair of phases is more than `split`
    apart; two vertex terms and one at the middle of the close pair's edge when one pair is
    close; one term at the centroid otherwise. Coefficients multiply exp(j k L) of each term's own
    path (the IF synthesis supplies it), times `scale`."""
    idx = (a, b, c)
    # order the vertices by phase
    v0, v1, v2 = a, b, c
    if ph[v0] > ph[v1]:
        v0, v1 = v1, v0
    if ph[v1] > ph[v2]:
        v1, v2 = v2, v1
    if ph[v0] > ph[v1]:
        v0, v1 = v1, v0
    g01, g12 = ph[v1] - ph[v0], ph[v2] - ph[v1]
    f = -2.0 * area * scale
    if g01 > split and g12 > split:
        for r in range(3):
            va = idx[r]
            vb, vc = idx[(r + 1) % 3], idx[(r + 2) % 3]
            out_t[n], out_kind[n], out_i[n], out_j[n] = tube, TERM_VERTEX, va, va
            out_c[n] = f / ((ph[va] - ph[vb]) * (ph[va] - ph[vc]))
            n += 1
        return n
    if g01 + g12 <= split:
        # one term at the centroid with the triangle's exact integral
        cx = (pts[a, 0] + pts[b, 0] + pts[c, 0]) / 3.0
        cy = (pts[a, 1] + pts[b, 1] + pts[c, 1]) / 3.0
        cz = (pts[a, 2] + pts[b, 2] + pts[c, 2]) / 3.0
        out_t[n], out_kind[n], out_i[n], out_j[n] = tube, TERM_CENTROID, a, a
        out_p[n, 0], out_p[n, 1], out_p[n, 2] = cx, cy, cz
        out_l[n] = (lin[a] + lin[b] + lin[c]) / 3.0
        ph_c = (ph[a] + ph[b] + ph[c]) / 3.0
        out_c[n] = 2.0 * area * scale * cmath.exp(1j * (ph[a] - ph_c)) * simplex_phase_integral(ph[b] - ph[a],
                                                                                               ph[c] - ph[a])
        n += 1
        return n
    # one close pair (p, q) and a far vertex r: g[p, q, r] = (g[q, r] - g[p, q]) / (ph_r - ph_p), with
    # p, r the farthest pair; g[q, r] in vertex form, g[p, q] = j exp(j mean) sinc(gap / 2) at the edge.
    # The close pair is the closer of the two gaps, so |ph_q - ph_r| >= split / 2 and no coefficient
    # exceeds 2 A / (split^2 / 2) (when both gaps are under split, the other choice divides by the
    # smaller one: terms far larger than the triangle's integral that cancel only at one frequency)
    if g01 <= g12:
        p, q, r = v0, v1, v2
    else:
        p, q, r = v2, v1, v0
    den = ph[r] - ph[p]
    dqr = ph[q] - ph[r]
    out_t[n], out_kind[n], out_i[n], out_j[n] = tube, TERM_VERTEX, q, q
    out_c[n] = f / (dqr * den)
    n += 1
    out_t[n], out_kind[n], out_i[n], out_j[n] = tube, TERM_VERTEX, r, r
    out_c[n] = -f / (dqr * den)
    n += 1
    out_t[n], out_kind[n], out_i[n], out_j[n] = tube, TERM_EDGE, min(p, q), max(p, q)
    out_c[n] = -f * 1j * sinc(0.5 * (ph[p] - ph[q])) / den
    n += 1
    return n


@njit(nogil=True, cache=True)
def _sub_phase(x0, x1, x2, w, src, eye, offset, k):
    """Two-way phase k (L_in + L_out) at a point x of a footprint: L_in from the image source plus
    the footprint's offset (0 for a chain of flat reflections), L_out to the radar."""
    s0, s1, s2 = x0 - src[0], x1 - src[1], x2 - src[2]
    e0, e1, e2 = x0 - eye[0], x1 - eye[1], x2 - eye[2]
    lin = math.sqrt(s0 * s0 + s1 * s1 + s2 * s2) + offset
    return lin, k * (lin + math.sqrt(e0 * e0 + e1 * e1 + e2 * e2))


@njit(nogil=True, cache=True)
def bulge(pts, nrm, nq):
    """Curved-patch coefficients (a, b) [T] of quad footprints: the surface is taken as
    x(s, t) + h(s, t) nq over s, t in [-1/2, 1/2], x bilinear in the corners pts [T, 4, 3] and
    h = a (s^2 - 1/4) + b (t^2 - 1/4), zero at the corners, fitted to the corners' normals nrm
    [T, 4, 3] by least squares on the slopes h_s = -(n . u) / (n . nq), h_t = -(n . v) / (n . nq)
    (u, v the quad's edge vectors). A plane gives a = b = 0; a sphere of radius R seen across a
    quad of sides |u|, |v| gives a = -|u|^2 / (2 R), a cap bulging by -(a + b) / 4 at the centre."""
    nt = pts.shape[0]
    a = np.zeros(nt)
    b = np.zeros(nt)
    for i in range(nt):
        u0 = 0.5 * ((pts[i, 1, 0] - pts[i, 0, 0]) + (pts[i, 2, 0] - pts[i, 3, 0]))
        u1 = 0.5 * ((pts[i, 1, 1] - pts[i, 0, 1]) + (pts[i, 2, 1] - pts[i, 3, 1]))
        u2 = 0.5 * ((pts[i, 1, 2] - pts[i, 0, 2]) + (pts[i, 2, 2] - pts[i, 3, 2]))
        v0 = 0.5 * ((pts[i, 3, 0] - pts[i, 0, 0]) + (pts[i, 2, 0] - pts[i, 1, 0]))
        v1 = 0.5 * ((pts[i, 3, 1] - pts[i, 0, 1]) + (pts[i, 2, 1] - pts[i, 1, 1]))
        v2 = 0.5 * ((pts[i, 3, 2] - pts[i, 0, 2]) + (pts[i, 2, 2] - pts[i, 1, 2]))
        sa = 0.0
        sb = 0.0
        for j in range(4):
            su = 1.0 if (j == 1 or j == 2) else -1.0
            sv = 1.0 if (j == 2 or j == 3) else -1.0
            nd = nrm[i, j, 0] * nq[i, 0] + nrm[i, j, 1] * nq[i, 1] + nrm[i, j, 2] * nq[i, 2]
            if nd <= 1e-6:
                continue
            hs = -(nrm[i, j, 0] * u0 + nrm[i, j, 1] * u1 + nrm[i, j, 2] * u2) / nd
            ht = -(nrm[i, j, 0] * v0 + nrm[i, j, 1] * v1 + nrm[i, j, 2] * v2) / nd
            sa += 0.25 * hs * su  # h_s = 2 a s = +-a at s = +-1/2
            sb += 0.25 * ht * sv
        a[i] = sa
        b[i] = sb
    return a, b


@njit(nogil=True, cache=True)
def subcell_terms(pts, lin, src, eye, k, nsub, vertex_form, inner, split, nq, ba, bb):
    """Phase integrals of quad footprints pts [T, 4, 3] (corners in cell order 00, 10, 11, 01;
    incident lengths lin [T, 4]; image sources src [T, 3]) over nsub[T] x nsub[T] sub-cells: the
    sub-vertices lie on the curved patch of `bulge` (coefficients ba, bb [T] along the quad normal
    nq [T, 3]; 0 for a plane), their phase is exact (the image source's distance plus the corners'
    mean offset from it, plus the return leg), so the path's curvature across a large tube and the
    surface's own are followed; each sub-cell is a parallelogram with a linear phase and the mean
    quadratic part of its corners (a third of theirs).

    Footprints with vertex_form[i] False give one value: the integral relative to the phase at the
    centroid (returned in `integral`, to be written as one term there). The others (next to a
    boundary, where each term's phase must follow the frequency) are written as point terms:
    every sub-cell whose phases spread over more than `split` in the stable divided-difference
    form of its two triangles (`_tri_terms`), the others as one term at their centre. For a
    footprint of one sub-cell, the terms at corners marked `inner` [T, 4] (all four tubes around
    them are in this form on one plane) and on edges between two of them are left out: there the
    neighbours' coefficients cancel exactly for a linear phase, and what is left is the path's
    curvature, far below the cube's noise (`paths.prune` would drop it). Returns
    (integral [T], terms: tube, point [M, 3], incident length [M], coefficient [M]); coefficients
    multiply exp(j k L) of the term's own path; the value of a whole footprint multiplies exp(j k L)
    of the path through its centroid (on the patch: returned, with its incident length,
    centre [T, 3] and lin_ref [T])."""
    nt = pts.shape[0]
    centre = np.zeros((nt, 3))
    integral = np.zeros(nt, np.complex128)
    lin_ref = np.zeros(nt)
    cap = 0
    for i in range(nt):
        if vertex_form[i]:
            cap += 6 * nsub[i] * nsub[i]
    out_t = np.empty(cap, np.int64)
    out_kind = np.empty(cap, np.int8)
    out_i = np.empty(cap, np.int64)
    out_j = np.empty(cap, np.int64)
    out_c = np.empty(cap, np.complex128)
    out_p = np.zeros((cap, 3))
    out_l = np.zeros(cap)
    t_p = np.zeros((cap, 3))
    t_l = np.zeros(cap)
    out_g = np.full(cap, -1, np.int64)
    acc = np.zeros((MAX_SUB + 1) ** 2, np.complex128)
    acc_at = np.full((MAX_SUB + 1) ** 2, -1, np.int64)
    n = 0
    sp = np.empty((4, 3))
    sl = np.empty(4)
    sph = np.empty(4)
    for i in range(nt):
        m = nsub[i]
        tube_start = n
        # offset of the corners' incident lengths from the image source's distances
        off = 0.0
        for j in range(4):
            s0, s1, s2 = pts[i, j, 0] - src[i, 0], pts[i, j, 1] - src[i, 1], pts[i, j, 2] - src[i, 2]
            off += 0.25 * (lin[i, j] - math.sqrt(s0 * s0 + s1 * s1 + s2 * s2))
        hc = -0.25 * (ba[i] + bb[i])  # the patch's height at the centre
        c0 = 0.25 * (pts[i, 0, 0] + pts[i, 1, 0] + pts[i, 2, 0] + pts[i, 3, 0]) + hc * nq[i, 0]
        c1 = 0.25 * (pts[i, 0, 1] + pts[i, 1, 1] + pts[i, 2, 1] + pts[i, 3, 1]) + hc * nq[i, 1]
        c2 = 0.25 * (pts[i, 0, 2] + pts[i, 1, 2] + pts[i, 2, 2] + pts[i, 3, 2]) + hc * nq[i, 2]
        centre[i, 0], centre[i, 1], centre[i, 2] = c0, c1, c2
        lin_ref[i], ph_ref = _sub_phase(c0, c1, c2, 0.0, src[i], eye, off, k)
        for a in range(m):
            for b in range(m):
                # sub-cell corners in cell order, bilinear in the footprint's corners
                for q in range(4):
                    u = (a + (1 if q == 1 or q == 2 else 0)) / m
                    v = (b + (1 if q == 2 or q == 3 else 0)) / m
                    hq = ba[i] * ((u - 0.5) ** 2 - 0.25) + bb[i] * ((v - 0.5) ** 2 - 0.25)
                    for x in range(3):
                        sp[q, x] = ((1 - u) * (1 - v) * pts[i, 0, x] + u * (1 - v) * pts[i, 1, x]
                                    + u * v * pts[i, 2, x] + (1 - u) * v * pts[i, 3, x]) + hq * nq[i, x]
                    sl[q], sph[q] = _sub_phase(sp[q, 0], sp[q, 1], sp[q, 2], 0.0, src[i], eye, off, k)
                    sph[q] -= ph_ref
                e0 = 0.5 * ((sp[1, 0] - sp[0, 0]) + (sp[2, 0] - sp[3, 0]))
                e1 = 0.5 * ((sp[1, 1] - sp[0, 1]) + (sp[2, 1] - sp[3, 1]))
                e2 = 0.5 * ((sp[1, 2] - sp[0, 2]) + (sp[2, 2] - sp[3, 2]))
                f0 = 0.5 * ((sp[3, 0] - sp[0, 0]) + (sp[2, 0] - sp[1, 0]))
                f1 = 0.5 * ((sp[3, 1] - sp[0, 1]) + (sp[2, 1] - sp[1, 1]))
                f2 = 0.5 * ((sp[3, 2] - sp[0, 2]) + (sp[2, 2] - sp[1, 2]))
                x0, x1, x2 = e1 * f2 - e2 * f1, e2 * f0 - e0 * f2, e0 * f1 - e1 * f0
                area = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
                lo = min(min(sph[0], sph[1]), min(sph[2], sph[3]))
                hi = max(max(sph[0], sph[1]), max(sph[2], sph[3]))
                uc, vc = (a + 0.5) / m, (b + 0.5) / m
                hq = ba[i] * ((uc - 0.5) ** 2 - 0.25) + bb[i] * ((vc - 0.5) ** 2 - 0.25)
                cx = ((1 - uc) * (1 - vc) * pts[i, 0, 0] + uc * (1 - vc) * pts[i, 1, 0] + uc * vc * pts[i, 2, 0]
                      + (1 - uc) * vc * pts[i, 3, 0]) + hq * nq[i, 0]
                cy = ((1 - uc) * (1 - vc) * pts[i, 0, 1] + uc * (1 - vc) * pts[i, 1, 1] + uc * vc * pts[i, 2, 1]
                      + (1 - uc) * vc * pts[i, 3, 1]) + hq * nq[i, 1]
                cz = ((1 - uc) * (1 - vc) * pts[i, 0, 2] + uc * (1 - vc) * pts[i, 1, 2] + uc * vc * pts[i, 2, 2]
                      + (1 - uc) * vc * pts[i, 3, 2]) + hq * nq[i, 2]
                lc, phc = _sub_phase(cx, cy, cz, 0.0, src[i], eye, off, k)
                phc -= ph_ref
                hu = 0.25 * ((sph[1] - sph[0]) + (sph[2] - sph[3]))
                hv = 0.25 * ((sph[3] - sph[0]) + (sph[2] - sph[1]))
                quad = 0.25 * (sph[0] + sph[1] + sph[2] + sph[3]) - phc
                val = area * sinc(hu) * sinc(hv) * cmath.exp(1j * (phc + quad / 3.0))
                if not vertex_form[i]:
                    integral[i] += val
                    continue
                if hi - lo <= split:
                    out_t[n], out_kind[n], out_i[n], out_j[n] = i, TERM_CENTROID, 0, 0
                    t_p[n, 0], t_p[n, 1], t_p[n, 2] = cx, cy, cz
                    t_l[n] = lc
                    out_c[n] = val * cmath.exp(-1j * phc)
                    out_g[n] = -1
                    n += 1
                    continue
                start = n
                for (ta, tb, tc) in ((0, 1, 2), (0, 2, 3)):
                    g0, g1, g2 = sp[tb, 0] - sp[ta, 0], sp[tb, 1] - sp[ta, 1], sp[tb, 2] - sp[ta, 2]
                    h0, h1, h2 = sp[tc, 0] - sp[ta, 0], sp[tc, 1] - sp[ta, 1], sp[tc, 2] - sp[ta, 2]
                    y0, y1, y2 = g1 * h2 - g2 * h1, g2 * h0 - g0 * h2, g0 * h1 - g1 * h0
                    at = 0.5 * math.sqrt(y0 * y0 + y1 * y1 + y2 * y2)
                    n = _tri_terms(out_t, out_kind, out_i, out_j, out_c, out_p, out_l, n, i, 1.0, sp, sl, sph, ta,
                                   tb, tc, at, split, k)
                if m == 1:  # drop the terms that cancel against the neighbours'
                    w = start
                    for r in range(start, n):
                        if out_kind[r] == TERM_VERTEX and inner[i, out_i[r]]:
                            continue
                        if out_kind[r] == TERM_EDGE and inner[i, out_i[r]] and inner[i, out_j[r]] and \
                                (out_i[r] + out_j[r]) % 2 == 1:
                            continue
                        out_t[w], out_kind[w], out_i[w], out_j[w], out_c[w] = out_t[r], out_kind[r], out_i[r], out_j[r], out_c[r]
                        out_p[w] = out_p[r]
                        out_l[w] = out_l[r]
                        w += 1
                    n = w
                for r in range(start, n):  # the vertex / edge terms' own points and lengths
                    out_g[r] = -1
                    if out_kind[r] == TERM_CENTROID:
                        t_p[r] = out_p[r]
                        t_l[r] = out_l[r]
                    else:
                        qa, qb = out_i[r], out_j[r]
                        for x in range(3):
                            t_p[r, x] = 0.5 * (sp[qa, x] + sp[qb, x])
                        t_l[r] = 0.5 * (sl[qa] + sl[qb])
                        if out_kind[r] == TERM_VERTEX:
                            gu = a + (1 if qa == 1 or qa == 2 else 0)
                            gv = b + (1 if qa == 2 or qa == 3 else 0)
                            out_g[r] = gu * (m + 1) + gv
        if m > 1 and vertex_form[i]:
            # the sub-cells' terms on one sub-vertex are one term: sum them in place
            for r in range(tube_start, n):
                g = out_g[r]
                if g >= 0:
                    if acc_at[g] < 0:
                        acc_at[g] = r
                        acc[g] = out_c[r]
                    else:
                        acc[g] += out_c[r]
            w = tube_start
            for r in range(tube_start, n):
                g = out_g[r]
                if g >= 0:
                    if acc_at[g] != r:
                        continue
                    out_c[r] = acc[g]
                    acc_at[g] = -1
                    acc[g] = 0j
                out_t[w], out_c[w], out_g[w] = out_t[r], out_c[r], -1
                t_p[w] = t_p[r]
                t_l[w] = t_l[r]
                w += 1
            n = w
    return integral, centre, lin_ref, out_t[:n], t_p[:n], t_l[:n], out_c[:n]


@njit(nogil=True, cache=True)
def _same_surface(valid, tri, p, nrm, ret, tri_obj, tri_mat, tol, cos_loose, i, a, b):
    """Whether vertices a and b of polygon i hit one surface: object, material, return-leg class,
    normals within acos(cos_loose) and b within tol (or 5 % of their distance) of a's plane."""
    if not (valid[i, a] and valid[i, b]):
        return False
    ta, tb = tri[i, a], tri[i, b]
    if tri_obj[ta] != tri_obj[tb] or tri_mat[ta] != tri_mat[tb] or ret[i, a] != ret[i, b]:
        return False
    if nrm[i, a, 0] * nrm[i, b, 0] + nrm[i, a, 1] * nrm[i, b, 1] + nrm[i, a, 2] * nrm[i, b, 2] < cos_loose:
        return False
    d0, d1, d2 = p[i, b, 0] - p[i, a, 0], p[i, b, 1] - p[i, a, 1], p[i, b, 2] - p[i, a, 2]
    off = abs(d0 * nrm[i, a, 0] + d1 * nrm[i, a, 1] + d2 * nrm[i, a, 2])
    return off <= max(tol, 0.05 * math.sqrt(d0 * d0 + d1 * d1 + d2 * d2))


@njit(nogil=True, cache=True)
def polygon_runs(nvert, valid, tri, p, nrm, ret, tri_obj, tri_mat, tol, cos_loose):
    """The runs of consecutive vertices (cyclic order) of each polygon that hit one surface, leaving
    out vertices that missed or whose return leg is blocked. Returns (polygon, first vertex, run
    length, whole) per run; `whole`: the run is the whole polygon."""
    n = nvert.shape[0]
    vmax = valid.shape[1]
    cap = n * vmax
    r_poly = np.empty(cap, np.int64)
    r_start = np.empty(cap, np.int64)
    r_len = np.empty(cap, np.int64)
    r_whole = np.empty(cap, np.bool_)
    link = np.zeros(vmax, np.bool_)
    m = 0
    for i in range(n):
        nv = nvert[i]
        for j in range(nv):
            link[j] = (ret[i, j] != RET_BLOCKED and ret[i, (j + 1) % nv] != RET_BLOCKED
                       and _same_surface(valid, tri, p, nrm, ret, tri_obj, tri_mat, tol, cos_loose, i, j, (j + 1) % nv))
        all_linked = True
        for j in range(nv):
            if not link[j]:
                all_linked = False
        if all_linked:
            r_poly[m], r_start[m], r_len[m], r_whole[m] = i, 0, nv, True
            m += 1
            continue
        # start scanning just after a break in the chain of links
        s0 = 0
        for j in range(nv):
            if not link[(j - 1) % nv]:
                s0 = j
                break
        j = 0
        while j < nv:
            a = (s0 + j) % nv
            if not valid[i, a] or ret[i, a] == RET_BLOCKED:
                j += 1
                continue
            length = 1
            while j + length < nv and link[(a + length - 1) % nv]:
                length += 1
            r_poly[m], r_start[m], r_len[m], r_whole[m] = i, a, length, False
            m += 1
            j += length
    return r_poly[:m], r_start[:m], r_len[:m], r_whole[:m]


@njit(nogil=True, cache=True)
def polygon_areas(pts, nvert):
    """Areas of planar convex polygons pts [P, V, 3] (first nvert vertices) by their fans."""
    n = nvert.shape[0]
    out = np.zeros(n)
    for i in range(n):
        for j in range(1, nvert[i] - 1):
            a0, a1, a2 = pts[i, j, 0] - pts[i, 0, 0], pts[i, j, 1] - pts[i, 0, 1], pts[i, j, 2] - pts[i, 0, 2]
            b0, b1, b2 = (pts[i, j + 1, 0] - pts[i, 0, 0], pts[i, j + 1, 1] - pts[i, 0, 1],
                          pts[i, j + 1, 2] - pts[i, 0, 2])
            x0, x1, x2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
            out[i] += 0.5 * math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
    return out


@njit(nogil=True, cache=True)
def _transmit_rows(v, idx, w, nrm, t_te, t_tm, r):
    i = idx[r]
    x0, x1, x2 = apply_te_tm(v[i, 0], v[i, 1], v[i, 2], w[i, 0], w[i, 1], w[i, 2], nrm[r, 0], nrm[r, 1], nrm[r, 2],
                             t_te, t_tm, w[i, 0], w[i, 1], w[i, 2])
    v[i, 0], v[i, 1], v[i, 2] = x0, x1, x2


@njit(nogil=True, cache=True)
def transmit_slabs(va, vb, idx, cos_i, mat, nrm, w, eps, thickness, rms, k):
    """Multiply the field vectors va[i], vb[i] ([N, 3] complex, in place) of rows i = idx[r] by the
    TE / TM transmission of the slab of material mat[r] that they cross along w[i] (unit normal
    nrm[r] facing them, incidence cosine cos_i[r])."""
    for r in range(len(idx)):
        _, _, _, t_te, t_tm = surface_coefficients(cos_i[r], mat[r], eps, thickness, rms, k)
        _transmit_rows(va, idx, w, nrm, t_te, t_tm, r)
        _transmit_rows(vb, idx, w, nrm, t_te, t_tm, r)
