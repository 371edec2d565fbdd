"""First-order edge diffraction of conductor edges: the fringe (PTD) part of every lit, visible edge.

The surface PO integral of `simulator/trace/tracer.py` already holds the edge waves of uniform PO currents;
what it lacks is the fringe wave of the non-uniform currents near an edge. For a wedge of exterior
angle n pi, Ufimtsev's backscatter coefficients (observation and incidence angle phi from face 0,
through the free space) are, in the co-polar E-field sense used here,
    f = (sin(pi/n)/n) [1/(cos(pi/n) - 1) - 1/(cos(pi/n) - cos(2 phi / n))]     (E along the edge)
    h = -(sin(pi/n)/n) [1/(cos(pi/n) - 1) + 1/(cos(pi/n) - cos(2 phi / n))]    (E across the edge)
and the PO part of each lit face is tan(psi) / 2 for both (psi the angle from that face). The
fringe coefficients f1 = f - PO and h1 = h - PO are finite everywhere (the specular singularities
cancel). An edge segment of length l seen at angle beta to its axis radiates, as an equivalent
line current, the RCS amplitude vector (l / sqrt(pi)) [f1 (E . t) t + h1 (E . b) b] / sin(beta) times
the integral of its two-way phase along it (t the edge direction made transverse, b the other
transverse direction); for beta = 90 deg this gives the textbook sigma = l^2 |f|^2 / pi of a straight
edge. The segment's phase integral is written like a footprint's: one term at its middle for a
small phase change along it, else one at each end (so that each term follows the frequency, and
the ends of neighbouring segments cancel along a straight edge).

Edges: boundary edges of conductor sheets (a half plane, n = 2) and convex edges between two
conductor faces of a consistently wound mesh whose normals turn by more than `SHARP_DEG` (exterior
angle pi + the turn). Concave edges (the creases of corner reflectors) have no first-order edge
term of their own (an interior right angle diffracts nothing) and are left out.
"""
from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import numpy as np

from ..radar.paths import KIND_EDGE, PathSet

#: normals turning by more than this across an edge make it sharp [deg]
SHARP_DEG = 20.0
#: longest edge segment [m]
SEGMENT_M = 0.01
#: below this sin(beta) (edge seen nearly end-on) the segment is left out
MIN_SIN_BETA = 0.2
#: a segment whose two-way phase changes by more than this is written as terms at its ends [rad]
SPLIT_RAD = 1.5


@dataclass(frozen=True)
class EdgeSet:
    """Sharp conductor edges of a scene (world frame)."""

    a: np.ndarray  #: [E, 3] start
    b: np.ndarray  #: [E, 3] end
    d0: np.ndarray  #: [E, 3] unit direction from the edge into face 0, normal to the edge
    n0: np.ndarray  #: [E, 3] unit normal of face 0 toward the free space (a sheet: either side)
    alpha: np.ndarray  #: [E] exterior angle [rad] (2 pi for a sheet)
    sheet: np.ndarray  #: [E] bool: boundary edge of a sheet (its free side is the radar's)
    obj: np.ndarray  #: [E] int32 object id
    tri: np.ndarray  #: [E] int64 object-local triangle of face 0

    def __len__(self) -> int:
        return len(self.a)


_CACHE: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def sharp_edges(soup) -> EdgeSet:
    """The sharp conductor edges of a `scene.TriangleSoup` (cached per soup)."""
    hit = _CACHE.get(soup)
    if hit is None:
        hit = _extract(soup)
        _CACHE[soup] = hit
    return hit


def _extract(soup) -> EdgeSet:
    tri = soup.triangles  # T 3 3
    conductor = np.array([m.is_conductor for m in soup.materials], bool)[soup.material_index]
    keep = np.nonzero(conductor)[0]
    empty = EdgeSet(*(np.zeros((0, 3)),) * 4, np.zeros(0), np.zeros(0, bool), np.zeros(0, np.int32),
                    np.zeros(0, np.int64))
    if not len(keep):
        return empty
    t = tri[keep]
    # vertices merged by position (and object), so that parts sharing an edge share it
    q = np.round(t.reshape(-1, 3) / 1e-6).astype(np.int64)
    obj = np.repeat(soup.object_id[keep], 3)
    _, vid = np.unique(np.column_stack([obj, q]), axis=0, return_inverse=True)
    vid = vid.reshape(-1, 3)
    # directed edges (i -> j) of every face
    ei = vid[:, [0, 1, 2]].reshape(-1)
    ej = vid[:, [1, 2, 0]].reshape(-1)
    face = np.repeat(np.arange(len(t)), 3)
    lo, hi = np.minimum(ei, ej), np.maximum(ei, ej)
    key = lo * (int(vid.max()) + 1) + hi
    order = np.argsort(key, kind="stable")
    key_s = key[order]
    start = np.concatenate([[True], key_s[1:] != key_s[:-1]])
    group = np.cumsum(start) - 1
    count = np.bincount(group)
    first = order[start]
    second = np.full(len(first), -1)
    two = count == 2
    idx2 = np.nonzero(start)[0][two] + 1
    second[two] = order[idx2]
    normals = soup.normals[keep]
    out = []
    # boundary edges: half planes
    b1 = count == 1
    e1 = first[b1]
    out.append(_edges(t, face[e1], ei[e1], ej[e1], vid, normals, None, keep, soup))
    # two faces: convex, sharp, consistently wound (the shared edge runs opposite ways)
    e_a, e_b = first[two], second[two]
    fa, fb = face[e_a], face[e_b]
    consistent = ei[e_a] == ej[e_b]
    na, nb = normals[fa], normals[fb]
    turn = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", na, nb), -1.0, 1.0)))
    cb = t[fb].mean(axis=1)
    pa = t.reshape(-1, 3)[3 * fa]  # a vertex of face a
    convex = np.einsum("ij,ij->i", cb - pa, na) < 0  # face b lies behind face a's plane
    sel = consistent & convex & (turn > SHARP_DEG)
    if sel.any():
        out.append(_edges(t, fa[sel], ei[e_a][sel], ej[e_a][sel], vid, normals, turn[sel], keep, soup))
    parts = [o for o in out if o is not None]
    if not parts:
        return empty
    return EdgeSet(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                     ("a", "b", "d0", "n0", "alpha", "sheet", "obj", "tri")))


def _edges(t, faces, vi, vj, vid, normals, turn, keep, soup) -> EdgeSet | None:
    """Edges (vertex ids vi -> vj of the faces `faces`) as an EdgeSet with face 0 = that face."""
    if not len(faces):
        return None
    flat_v = vid.reshape(-1)
    flat_p = t.reshape(-1, 3)
    # a position for every vertex id
    uniq, at = np.unique(flat_v, return_index=True)
    table = np.empty((int(uniq.max()) + 1, 3))
    table[uniq] = flat_p[at]
    a, b = table[vi], table[vj]
    axis = b - a
    length = np.linalg.norm(axis, axis=1)
    ok = length > 1e-9
    tang = axis / np.where(ok, length, 1.0)[:, None]
    n0 = normals[faces]
    centre = t[faces].mean(axis=1)
    d0 = np.cross(n0, tang)
    # point d0 into the face (toward its centroid)
    flip = np.einsum("ij,ij->i", centre - a, d0) < 0
    d0[flip] *= -1.0
    sheet = turn is None
    alpha = np.full(len(faces), 2.0 * math.pi) if sheet else math.pi + np.radians(turn)
    sel = np.nonzero(ok)[0]
    gl = keep[faces]
    return EdgeSet(a[sel], b[sel], d0[sel], n0[sel], alpha[sel], np.full(len(sel), sheet), soup.object_id[gl][sel],
                   soup.local_triangle[gl][sel])


def _coefficients(phi: np.ndarray, alpha: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fringe backscatter coefficients (f1, h1) [N] of wedges of exterior angle alpha at angle phi
    from face 0 (0 < phi < alpha)."""
    n = alpha / math.pi
    s, c = np.sin(math.pi / n), np.cos(math.pi / n)
    # keep off the specular directions of the faces by a hair: the singular parts cancel there
    for spec in (0.5 * math.pi, alpha - 0.5 * math.pi):
        near = np.abs(phi - spec) < 1e-6
        phi = np.where(near, spec + 1e-6, phi)
    x = 1.0 / (c - 1.0)
    y = 1.0 / (c - np.cos(2.0 * phi / n))
    f = (s / n) * (x - y)
    h = -(s / n) * (x + y)
    po = np.zeros_like(phi)
    lit0 = phi < math.pi
    po = np.where(lit0, 0.5 * np.tan(phi), po)
    psi = alpha - phi
    lit_n = psi < math.pi
    po = po + np.where(lit_n, 0.5 * np.tan(psi), 0.0)
    return f - po, h - po


def edge_paths(view, cast) -> PathSet:
    """The fringe terms of the sharp conductor edges that the radar of `view` (`tracer._View`) sees;
    `cast(view, origins, directions, tmax)` gives the closest-hit triangle of rays (-1 = none)."""
    edges = sharp_edges(view.scene.soup)
    if not len(edges):
        return PathSet.empty()
    seg_n = np.maximum(1, np.ceil(np.linalg.norm(edges.b - edges.a, axis=1) / SEGMENT_M)).astype(np.int64)
    e = np.repeat(np.arange(len(edges)), seg_n)
    j = np.concatenate([np.arange(m) for m in seg_n])
    f0 = j / seg_n[e]
    f1 = (j + 1) / seg_n[e]
    a = edges.a[e] + f0[:, None] * (edges.b[e] - edges.a[e])
    b = edges.a[e] + f1[:, None] * (edges.b[e] - edges.a[e])
    mid = 0.5 * (a + b)
    seg = b - a
    length = np.linalg.norm(seg, axis=1)
    tang = seg / length[:, None]
    s = view.eye - mid
    r = np.linalg.norm(s, axis=1)
    s /= r[:, None]
    cos_b = np.einsum("ij,ij->i", s, tang)
    sin_b = np.sqrt(np.maximum(0.0, 1.0 - cos_b ** 2))
    n0 = edges.n0[e].copy()
    flip = edges.sheet[e] & (np.einsum("ij,ij->i", n0, s) < 0)  # a sheet's free side is the radar's
    n0[flip] *= -1.0
    d0 = edges.d0[e]
    sp = s - cos_b[:, None] * tang
    sp /= np.maximum(np.linalg.norm(sp, axis=1, keepdims=True), 1e-12)
    phi = np.mod(np.arctan2(np.einsum("ij,ij->i", sp, n0), np.einsum("ij,ij->i", sp, d0)), 2.0 * math.pi)
    alpha = edges.alpha[e]
    lit = (phi > 1e-3) & (phi < alpha - 1e-3) & ((phi < math.pi) | (alpha - phi < math.pi))
    ok = lit & (sin_b > MIN_SIN_BETA) & (r * 2.0 <= view.max_len)
    if not ok.any():
        return PathSet.empty()
    sel = np.nonzero(ok)[0]
    # the edge point must see the radar: leave the edge a little into the free space
    out_dir = s[sel] + 0.5 * (n0[sel] - d0[sel])
    out_dir /= np.linalg.norm(out_dir, axis=1, keepdims=True)
    org = mid[sel] + view.settings.offset_m * out_dir
    dist = np.linalg.norm(view.eye - org, axis=1)
    wdir = (view.eye - org) / dist[:, None]
    blocked = cast(view, org, wdir, dist - view.settings.offset_m) >= 0
    sel = sel[~blocked]
    if not len(sel):
        return PathSet.empty()
    f1, h1 = _coefficients(phi[sel], alpha[sel])
    # the radar's field at the edge and the transverse basis (t along the edge, b across)
    d_s = (mid[sel] - view.eye) @ view.rot  # sensor frame direction toward the segment (world -> sensor)
    d_s /= np.linalg.norm(d_s, axis=1, keepdims=True)
    e_tx = view.rig.antenna.polarization(d_s) @ view.rot.T
    t_perp = tang[sel] - cos_b[sel, None] * s[sel]
    t_perp /= np.linalg.norm(t_perp, axis=1, keepdims=True)
    bvec = np.cross(s[sel], t_perp)
    e_t = np.einsum("ij,ij->i", e_tx, t_perp)
    e_b = np.einsum("ij,ij->i", e_tx, bvec)
    svec = (f1 * e_t)[:, None] * t_perp + (h1 * e_b)[:, None] * bvec
    svec /= (math.sqrt(math.pi) * sin_b[sel])[:, None]
    g = view.rig.antenna.relative_gain(d_s)
    power = view.rig.receiver.tx_power_w * view.tx_peak * view.rx_peak * g * g
    amp = np.sqrt(power) * view.lam * np.einsum("ij,ij->i", e_tx, svec) / ((4.0 * math.pi) ** 1.5 * r[sel] ** 2)
    amp = np.conj(amp)  # IF sign
    # the segment's phase integral: one term at its middle, or one at each end
    la = np.linalg.norm(a[sel] - view.eye, axis=1)
    lb = np.linalg.norm(b[sel] - view.eye, axis=1)
    dphi = 2.0 * view.k * (lb - la)
    l_ = length[sel]
    whole = np.abs(dphi) <= SPLIT_RAD
    pts, amps, rows = [], [], []
    w = np.nonzero(whole)[0]
    pts.append(mid[sel][w])
    amps.append(amp[w] * l_[w] * np.sinc(dphi[w] / (2.0 * math.pi)))
    rows.append(w)
    sp_ = np.nonzero(~whole)[0]
    c = l_[sp_] / (1j * dphi[sp_])
    pts += [b[sel][sp_], a[sel][sp_]]
    amps += [amp[sp_] * c, -amp[sp_] * c]
    rows += [sp_, sp_]
    points = np.concatenate(pts)
    rows = np.concatenate(rows)
    p_s = points - view.eye  # the tracer's merging frame: origin at the radar, world axes
    # the end terms keep each end's own phase; the middle term's phase is the middle's
    n = len(points)
    return PathSet(p_s, p_s, np.zeros(n), np.concatenate(amps), edges.obj[e][sel][rows], edges.tri[e][sel][rows],
                   np.ones(n, np.int8), np.full(n, KIND_EDGE, np.uint8))
