"""Closed forms of the coherent scattering model: Fresnel and thin-slab coefficients per polarisation,
the coherent roughness factor, exact phase integrals over footprints, and the physical-optics (PO)
field that a lit planar footprint radiates. Pure functions, compiled with numba (`nogil`), callable
from Python and from the tracer's kernels. The model they serve is written up in docs/physics.md.

Conventions (exp(+j omega t) time dependence, as in physics texts):
- A plane wave travels along k_hat; the TE (s) unit vector is e_s = k_hat x n / |k_hat x n| for the
  surface normal n, TE is e_p = e_s x k_hat before and e_s x k_r after reflection, with
  k_r = k_hat - 2 (k_hat . n) n. With this basis the Fresnel coefficients below apply as they are:
  a perfect conductor has r_TE = -1, r_TM = +1 and reflects E_r = -E_i at normal incidence.
- Complex permittivity eps = eps' - j sigma / (omega eps0); the principal square root keeps
  Re >= 0, Im <= 0 (the transmitted wave decays).
- The IF model (`simulator/signal.py`) writes a path of length L as exp(+j k L): IF amplitudes are
  the complex conjugates of the physical amplitudes computed here; a phase that comes from a path
  length (footprint integrals) is written directly in the IF sign.
"""
from __future__ import annotations

import cmath
import math

import numpy as np
from numba import njit

# ---------------------------------------------------------------------------------------------
# reflection and transmission


@njit(nogil=True, cache=True)
def fresnel_te_tm(cos_i: float, eps: complex) -> tuple:
    """(r_TE, r_TM) amplitude reflection coefficients of a half space of permittivity eps for an
    incidence angle with cosine cos_i in [0, 1] (see the module's basis convention)."""
    c = min(max(abs(cos_i), 0.0), 1.0)
    root = cmath.sqrt(eps - (1.0 - c * c))
    return (c - root) / (c + root), (eps * c - root) / (eps * c + root)


@njit(nogil=True, cache=True)
def slab_te_tm(cos_i: float, eps: complex, thickness_m: float, k: float) -> tuple:
    """(R_TE, R_TM, T_TE, T_TM) of a homogeneous slab of permittivity eps and the given thickness in
    air (ITU-R P.2040 section 2.2.2 form): R = r (1 - e^{-2jq}) / (1 - r^2 e^{-2jq}),
    T = (1 - r^2) e^{-j (q - q0)} / (1 - r^2 e^{-2jq}), q = k d sqrt(eps - sin^2), q0 = k d cos.
    T is relative to free space over the slab, so a ray that crosses it keeps its straight path and
    its free-space length; r is the air-slab interface coefficient of each polarisation."""
    c = min(max(abs(cos_i), 0.0), 1.0)
    root = cmath.sqrt(eps - (1.0 - c * c))
    q = k * thickness_m * root
    q0 = k * thickness_m * c
    e2q = cmath.exp(-2j * q)
    t_phase = cmath.exp(-1j * (q - q0))
    r_te = (c - root) / (c + root)
    r_tm = (eps * c - root) / (eps * c + root)
    d_te = 1.0 - r_te * r_te * e2q
    d_tm = 1.0 - r_tm * r_tm * e2q
    return (r_te * (1.0 - e2q) / d_te, r_tm * (1.0 - e2q) / d_tm,
            (1.0 - r_te * r_te) * t_phase / d_te, (1.0 - r_tm * r_tm) * t_phase / d_tm)


@njit(nogil=True, cache=True)
def coherent_factor(cos_i: float, k: float, rms_height_m: float) -> float:
    """Amplitude factor of the coherent (specular) reflection of a surface with Gaussian heights of
    the given rms: exp(-2 (k h cos)^2) (Kirchhoff / Ament). Its power 1 - factor^2 is scattered
    diffusely."""
    g = k * rms_height_m * cos_i
    return math.exp(-2.0 * g * g)


def fresnel(cos_i, eps) -> tuple[np.ndarray, np.ndarray]:
    """numpy form of `fresnel_te_tm` for arrays of cos_i (tests and reports)."""
    c = np.clip(np.abs(np.asarray(cos_i, float)), 0.0, 1.0)
    root = np.sqrt(np.asarray(eps, complex) - (1.0 - c ** 2))
    return (c - root) / (c + root), (eps * c - root) / (eps * c + root)


# ---------------------------------------------------------------------------------------------
# phase integrals over planar footprints


@njit(nogil=True, cache=True)
def sinc(x: float) -> float:
    """sin(x) / x, 1 at 0."""
    if abs(x) < 1e-4:
        return 1.0 - x * x / 6.0
    return math.sin(x) / x


@njit(nogil=True, cache=True)
def _dd1(a: float, b: float) -> complex:
    """First divided difference of exp(j x) at a, b: j exp(j (a + b) / 2) sinc((a - b) / 2), stable
    for close points."""
    return 1j * cmath.exp(0.5j * (a + b)) * sinc(0.5 * (a - b))


@njit(nogil=True, cache=True)
def simplex_phase_integral(alpha: float, beta: float) -> complex:
    """The integral of exp(j (alpha u + beta v)) over the unit triangle u, v >= 0, u + v <= 1.

    It is minus the second divided difference of exp(j x) at 0, alpha, beta, evaluated with the two
    farthest points outermost (no cancellation beyond the spread of the points) and by its series
    about the mean when all three are within 1e-4 rad (then 1/2 exp(j mean) to 1e-9)."""
    lo, mid, hi = 0.0, alpha, beta
    if lo > mid:
        lo, mid = mid, lo
    if mid > hi:
        mid, hi = hi, mid
    if lo > mid:
        lo, mid = mid, lo
    spread = hi - lo
    if spread < 1e-4:
        return 0.5 * cmath.exp(1j * (alpha + beta) / 3.0)
    return -(_dd1(mid, hi) - _dd1(lo, mid)) / spread


@njit(nogil=True, cache=True)
def triangle_phase_integral(area: float, phi0: float, phi1: float, phi2: float) -> complex:
    """Integral of exp(j phi) over a triangle of `area` whose phase is linear with values phi0..2 at
    its vertices."""
    return 2.0 * area * cmath.exp(1j * phi0) * simplex_phase_integral(phi1 - phi0, phi2 - phi0)


@njit(nogil=True, cache=True)
def parallelogram_phase_integral(area: float, dphi_u: float, dphi_v: float) -> float:
    """Integral of exp(j phi) over a parallelogram centred on the phase reference, where phi is
    linear and changes by dphi_u and dphi_v across its two edge vectors: area sinc sinc (real)."""
    return area * sinc(0.5 * dphi_u) * sinc(0.5 * dphi_v)


def polygon_phase_integral(vertices: np.ndarray, phases: np.ndarray) -> complex:
    """Integral of exp(j phi) over a planar convex polygon [n, 3] with a phase that is linear on each
    triangle of the fan from vertex 0 and takes `phases` [n] at the vertices."""
    v = np.asarray(vertices, float)
    total = 0j
    for i in range(1, len(v) - 1):
        area = 0.5 * np.linalg.norm(np.cross(v[i] - v[0], v[i + 1] - v[0]))
        total += triangle_phase_integral(area, phases[0], phases[i], phases[i + 1])
    return total


# ---------------------------------------------------------------------------------------------
# the PO field of a lit planar footprint


@njit(nogil=True, cache=True)
def _cross(a0, a1, a2, b0, b1, b2):
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@njit(nogil=True, cache=True)
def te_basis(k0, k1, k2, n0, n1, n2):
    """Unit TE vector e_s = k x n / |k x n|; at normal incidence any unit vector normal to k."""
    s0, s1, s2 = _cross(k0, k1, k2, n0, n1, n2)
    m = math.sqrt(s0 * s0 + s1 * s1 + s2 * s2)
    if m < 1e-9:  # normal incidence: the plane of incidence is any plane through k
        a0, a1, a2 = (1.0, 0.0, 0.0) if abs(k0) < 0.9 else (0.0, 1.0, 0.0)
        s0, s1, s2 = _cross(k0, k1, k2, a0, a1, a2)
        m = math.sqrt(s0 * s0 + s1 * s1 + s2 * s2)
    return s0 / m, s1 / m, s2 / m


@njit(nogil=True, cache=True)
def apply_te_tm(e0, e1, e2, k0, k1, k2, n0, n1, n2, c_te, c_tm, out_k0, out_k1, out_k2):
    """The field (e0, e1, e2) of a wave along k after an interaction with TE / TM coefficients
    c_te, c_tm on a surface of normal n, for an outgoing direction out_k (k_r for a reflection, k
    for a transmission through a thin slab): components on e_s and e_p = e_s x k are scaled and
    rebuilt on e_s and e_s x out_k."""
    s0, s1, s2 = te_basis(k0, k1, k2, n0, n1, n2)
    p0, p1, p2 = _cross(s0, s1, s2, k0, k1, k2)
    q0, q1, q2 = _cross(s0, s1, s2, out_k0, out_k1, out_k2)
    a_s = (e0 * s0 + e1 * s1 + e2 * s2) * c_te
    a_p = (e0 * p0 + e1 * p1 + e2 * p2) * c_tm
    return a_s * s0 + a_p * q0, a_s * s1 + a_p * q1, a_s * s2 + a_p * q2


@njit(nogil=True, cache=True)
def po_radiation(e0, e1, e2, k0, k1, k2, n0, n1, n2, r_te, r_tm, s0, s1, s2):
    """V = eta J_t + M x s of a lit footprint per unit area, for the incident field (e0, e1, e2)
    along k on a surface of normal n (facing the incoming wave) with reflection coefficients r_te,
    r_tm, radiating toward the unit direction s: eta J = n x (k x E_i + k_r x E_r),
    M = (E_i + E_r) x n, and J_t the part of J transverse to s. The far field of a footprint whose
    phase integral is I is E_s = -j k / (4 pi R) e^{-j k R} V I, so its RCS amplitude vector is
    sqrt(4 pi) (-j k / (4 pi)) V I."""
    kd = k0 * n0 + k1 * n1 + k2 * n2
    r0, r1, r2 = k0 - 2.0 * kd * n0, k1 - 2.0 * kd * n1, k2 - 2.0 * kd * n2
    f0, f1, f2 = apply_te_tm(e0, e1, e2, k0, k1, k2, n0, n1, n2, r_te, r_tm, r0, r1, r2)
    a0, a1, a2 = _cross(k0, k1, k2, e0, e1, e2)
    b0, b1, b2 = _cross(r0, r1, r2, f0, f1, f2)
    j0, j1, j2 = _cross(n0, n1, n2, a0 + b0, a1 + b1, a2 + b2)
    js = j0 * s0 + j1 * s1 + j2 * s2
    j0, j1, j2 = j0 - js * s0, j1 - js * s1, j2 - js * s2
    m0, m1, m2 = _cross(e0 + f0, e1 + f1, e2 + f2, n0, n1, n2)
    x0, x1, x2 = _cross(m0, m1, m2, s0, s1, s2)
    return j0 + x0, j1 + x1, j2 + x2


def po_rcs_vector(e_inc, k_inc, normal, r_te, r_tm, s_dir, integral, k):
    """numpy entry point: the RCS amplitude vector sqrt(4 pi) (-j k / 4 pi) V I of one footprint."""
    v = po_radiation(*[complex(x) for x in e_inc], *[float(x) for x in k_inc], *[float(x) for x in normal],
                     complex(r_te), complex(r_tm), *[float(x) for x in s_dir])
    return math.sqrt(4.0 * math.pi) * (-1j * k / (4.0 * math.pi)) * np.array(v) * integral
