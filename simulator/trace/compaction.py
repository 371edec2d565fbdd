"""Merging and pruning of the tracer's paths: what the radar cannot tell apart becomes one path, so
that IF synthesis costs what the scene needs, not what the ray density made (docs/physics.md)."""
from __future__ import annotations

import cmath
import math

import numpy as np
from numba import njit

from ..radar.paths import KIND_DIFFUSE, PathSet


def _bins(values: np.ndarray, step: float, bits: int) -> np.ndarray:
    """Non-negative integer bins of `step` centred on 0, packed in `bits` bits (clipped)."""
    half = 1 << (bits - 1)
    return np.clip(np.floor(values / step + 0.5).astype(np.int64) + half, 0, (1 << bits) - 1)


def _pack3(points: np.ndarray, step: float, bits: int) -> np.ndarray:
    b = _bins(points, step, bits)
    return (b[:, 0] << (2 * bits)) | (b[:, 1] << bits) | b[:, 2]


def compact(paths: PathSet, wavelength_m: float, *, cell_m: float = 0.01, length_m: float = 1e-3,
            diffuse_rad: float = np.radians(1.0), diffuse_length_m: float = 0.01) -> PathSet:
    """Merge paths that the radar cannot tell apart, so that IF synthesis costs what the scene
    needs, not what the ray density made. Positions are relative to the radar (any rotation).
    Paths of one kind, bounce count and object merge when:
    - coherent (PO, edge): their first points and their last points share a `cell_m` cube and
      their lengths a `length_m` bin. The sum is kept exact at the sweep centre (each amplitude
      is turned to the merged length, the |a|-weighted mean); across the sweep the phase of a
      member moves by at most 2 pi B / c * length_m (0.08 rad for 1 mm and B = 3.75 GHz), and across
      a 6 cm aperture at 5 m a member's offset of half a cell changes the inter-antenna phase by
      about k D (cell / 2) / R (0.08 rad for 1 cm);
    - diffuse: their first and last directions share a `diffuse_rad` cell and their lengths a
      `diffuse_length_m` bin (below a range bin): powers add (the field is random), the phase is
      the strongest member's.
    Positions are weighted means; the merged path keeps the total length; the triangle is the
    strongest member's; a path that merges with nothing is kept as it is."""
    n = len(paths)
    if n == 0:
        return paths
    r1 = np.linalg.norm(paths.first_m, axis=1)
    r2 = np.linalg.norm(paths.last_m, axis=1)
    length = r1 + paths.interior_m + r2
    diffuse = (paths.kind & KIND_DIFFUSE) != 0
    _, obj_small = np.unique(paths.object_id, return_inverse=True)
    head = (paths.bounces.astype(np.int64) << 12) | (paths.kind.astype(np.int64) << 8) | np.minimum(obj_small, 255)
    k1 = np.empty(n, np.int64)
    k2 = np.empty(n, np.int64)
    c = ~diffuse
    k1[c] = (head[c] << 39) | _pack3(paths.first_m[c], cell_m, 13)
    k2[c] = (_pack3(paths.last_m[c], cell_m, 13) << 16) | _bins(length[c] - length[c].min(initial=0.0), length_m, 16)
    if diffuse.any():
        def angles(p, r):
            az = np.arctan2(p[:, 0], p[:, 2])
            el = np.arcsin(np.clip(-p[:, 1] / np.maximum(r, 1e-12), -1.0, 1.0))
            return (_bins(az, diffuse_rad, 10) << 10) | _bins(el, diffuse_rad, 10)
        d = diffuse
        k1[d] = (head[d] << 40) | (np.int64(1) << 39) | (angles(paths.first_m[d], r1[d]) << 16)
        k2[d] = (angles(paths.last_m[d], r2[d]) << 16) | _bins(length[d], diffuse_length_m, 16)
    order = np.lexsort((k2, k1))
    k1o, k2o = k1[order], k2[order]
    start = np.ones(n, bool)
    start[1:] = (k1o[1:] != k1o[:-1]) | (k2o[1:] != k2o[:-1])
    if start.all():
        return paths
    first, last, merged_len, merged, strongest = reduce_groups(
        order, np.nonzero(start)[0], paths.first_m, paths.last_m, length, paths.amplitude, diffuse,
        2.0 * np.pi / wavelength_m)
    bounce1 = paths.bounces[strongest] == 1
    # a single-scattering path has first == last: put the merged point at half the merged length
    rr = np.linalg.norm(last, axis=1)
    last[bounce1] *= (0.5 * merged_len[bounce1] / np.maximum(rr[bounce1], 1e-12))[:, None]
    first[bounce1] = last[bounce1]
    interior = np.where(bounce1, 0.0, np.maximum(merged_len - np.linalg.norm(first, axis=1)
                                                 - np.linalg.norm(last, axis=1), 0.0))
    return PathSet(first, last, interior, merged, paths.object_id[strongest], paths.triangle_id[strongest],
                   paths.bounces[strongest], paths.kind[strongest])


def prune(paths: PathSet, budget_w: float) -> PathSet:
    """Drop the weakest paths while their powers together stay within `budget_w` [W]; the rest keep
    their order. (After `compact` the weakest paths are mostly what is left where neighbouring
    terms cancelled inside a surface.)"""
    if len(paths) == 0 or budget_w <= 0:
        return paths
    power = np.abs(paths.amplitude) ** 2
    order = np.argsort(power, kind="stable")
    n = int(np.searchsorted(np.cumsum(power[order]), budget_w, side="right"))
    if n == 0:
        return paths
    keep = np.ones(len(paths), bool)
    keep[order[:n]] = False
    return paths.select(keep)


@njit(nogil=True, cache=True)
def reduce_groups(order, starts, first, last, length, amp, diffuse, k):
    """Per group (rows order[starts[g]:starts[g+1]]): |a|-weighted (|a|^2 for diffuse groups)
    mean first and last points and length, the merged amplitude (coherent: the sum of the members
    turned to the merged length; diffuse: sqrt of the summed power with the strongest member's
    phase) and the strongest member. A group of one is its member unchanged."""
    g_n = starts.shape[0]
    n = order.shape[0]
    out_f = np.empty((g_n, 3))
    out_l = np.empty((g_n, 3))
    out_len = np.empty(g_n)
    out_a = np.empty(g_n, np.complex128)
    out_s = np.empty(g_n, np.int64)
    for g in range(g_n):
        lo = starts[g]
        hi = starts[g + 1] if g + 1 < g_n else n
        if hi - lo == 1:
            i = order[lo]
            out_f[g] = first[i]
            out_l[g] = last[i]
            out_len[g] = length[i]
            out_a[g] = amp[i]
            out_s[g] = i
            continue
        dif = False
        best = -1.0
        bi = order[lo]
        for r in range(lo, hi):
            i = order[r]
            if diffuse[i]:
                dif = True
            m = abs(amp[i])
            if m > best:
                best = m
                bi = i
        wsum = 0.0
        f0 = f1 = f2 = l0 = l1 = l2 = ls = 0.0
        power = 0.0
        for r in range(lo, hi):
            i = order[r]
            m = abs(amp[i])
            w = m * m if dif else m
            wsum += w
            f0 += w * first[i, 0]
            f1 += w * first[i, 1]
            f2 += w * first[i, 2]
            l0 += w * last[i, 0]
            l1 += w * last[i, 1]
            l2 += w * last[i, 2]
            ls += w * length[i]
            power += m * m
        if wsum <= 0.0:  # members of no amplitude: plain means
            wsum = 0.0
            f0 = f1 = f2 = l0 = l1 = l2 = ls = 0.0
            for r in range(lo, hi):
                i = order[r]
                wsum += 1.0
                f0 += first[i, 0]
                f1 += first[i, 1]
                f2 += first[i, 2]
                l0 += last[i, 0]
                l1 += last[i, 1]
                l2 += last[i, 2]
                ls += length[i]
        out_f[g, 0], out_f[g, 1], out_f[g, 2] = f0 / wsum, f1 / wsum, f2 / wsum
        out_l[g, 0], out_l[g, 1], out_l[g, 2] = l0 / wsum, l1 / wsum, l2 / wsum
        mean_len = ls / wsum
        out_len[g] = mean_len
        out_s[g] = bi
        if dif:
            a = amp[bi]
            ph = a / abs(a) if abs(a) > 0 else 1.0 + 0j
            out_a[g] = math.sqrt(power) * ph
        else:
            acc = 0j
            for r in range(lo, hi):
                i = order[r]
                acc += amp[i] * cmath.exp(1j * k * (length[i] - mean_len))
            out_a[g] = acc
    return out_f, out_l, out_len, out_a, out_s
