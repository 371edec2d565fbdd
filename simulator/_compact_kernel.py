"""The reduction of `paths.compact` (numba): one pass over the paths in group order."""
from __future__ import annotations

import cmath
import math

import numpy as np
from numba import njit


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
