"""The compiled pre-pass of the fast IF synthesis (`signal._fast`): per antenna and path, the exact
delay, the NUFFT point and the strength. Module-level functions, so numba's on-disk cache
(`cache=True`) finds them again in every new process instead of compiling them anew.
"""
import numpy as np
from numba import njit

# 2 pi in three parts: the first two have 27 significant bits, so n * part is exact for |n| < 2^26
_TWO_PI_1 = 6.283185303211212
_TWO_PI_2 = 3.968374295837407e-09
_TWO_PI_3 = 2.2884754904439327e-17


@njit(cache=True, nogil=True, fastmath=False, inline="always")
def cis(x):
    """(cos x, sin x) to ~1e-15 for |x| < 4e8 rad, branch-free so loops over it vectorise:
    x - 2 pi n in three exact parts, then Taylor series at x / 4 and two angle doublings."""
    n = np.floor(x * (1.0 / (2.0 * np.pi)) + 0.5)
    r = ((x - n * _TWO_PI_1) - n * _TWO_PI_2) - n * _TWO_PI_3  # [-pi, pi]
    y = 0.25 * r
    y2 = y * y
    s = y * (1.0 - y2 / 6.0 * (1.0 - y2 / 20.0 * (1.0 - y2 / 42.0 * (1.0 - y2 / 72.0 * (
        1.0 - y2 / 110.0 * (1.0 - y2 / 156.0 * (1.0 - y2 / 210.0 * (1.0 - y2 / 272.0))))))))
    c = 1.0 - y2 / 2.0 * (1.0 - y2 / 12.0 * (1.0 - y2 / 30.0 * (1.0 - y2 / 56.0 * (
        1.0 - y2 / 90.0 * (1.0 - y2 / 132.0 * (1.0 - y2 / 182.0 * (1.0 - y2 / 240.0)))))))
    s, c = 2.0 * s * c, (c - s) * (c + s)
    return (c - s) * (c + s), 2.0 * s * c


@njit(cache=True, nogil=True, fastmath=False)
def prepass(first_t, last_t, interior, amp, tx, rx, phase_a, phase_b, inv_c, theta_per_s,
            theta_out, strength_out):
    """NUFFT points theta [p] (in [-pi, pi)) and strengths [p] of one antenna (tx, rx [3]).

    strength = amp exp(j (phase_a tau - phase_b tau^2)), tau the exact delay; one contiguous
    branch-free loop, so it runs on SIMD lanes (square roots, the phase reduction and series).
    """
    two_pi = 2.0 * np.pi
    tx0, tx1, tx2, rx0, rx1, rx2 = tx[0], tx[1], tx[2], rx[0], rx[1], rx[2]
    for p in range(interior.shape[0]):
        dx, dy, dz = first_t[0, p] - tx0, first_t[1, p] - tx1, first_t[2, p] - tx2
        ex, ey, ez = last_t[0, p] - rx0, last_t[1, p] - rx1, last_t[2, p] - rx2
        tau = (np.sqrt(dx * dx + dy * dy + dz * dz) + np.sqrt(ex * ex + ey * ey + ez * ez)
               + interior[p]) * inv_c
        th = theta_per_s * tau
        theta_out[p] = th - two_pi * np.floor(th * (1.0 / two_pi) + 0.5)  # whole turns: exact
        c, s = cis(tau * (phase_a - phase_b * tau))
        ar, ai = amp[0, p], amp[1, p]
        strength_out[2 * p] = ar * c - ai * s
        strength_out[2 * p + 1] = ar * s + ai * c
