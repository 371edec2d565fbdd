"""IF synthesis: propagation paths -> dechirped FMCW samples per virtual antenna, receiver noise, ADC.

IF model (docs/physics.md): for a path of total length L seen by virtual antenna a, with delay
tau = L / c, the complex IF sample n is

    a_p * exp(j 2 pi (f0 tau + S tau t_n - S tau^2 / 2)),   t_n = n / fs,

summed over all paths. The last term is the residual video phase. Path lengths are exact per antenna:
the first leg starts at that antenna's TX, the last leg ends at its RX (`PathSet.total_length_m`).

Three implementations give the same numbers:
- ``method="direct"``: the float64 sum over paths and samples, chunked; the reference in tests.
- ``method="fast"`` (default): for each antenna the sum over paths is a type-1 non-uniform FFT,
  x_n = sum_p c_p exp(i n theta_p) with theta_p = 2 pi S tau_p / fs and
  c_p = a_p exp(j 2 pi (f0 tau_p - S tau_p^2 / 2)); one finufft type-1 transform per antenna keeps
  every antenna's own delays, so range migration across a SAR aperture is exact, not expanded.
  theta is wrapped into [-pi, pi): the samples are integer multiples of theta, so this is exact and
  reproduces the aliasing of returns beyond the maximum range, as on the real sensor. Per antenna
  and block of 65536 paths one compiled (numba) loop computes the exact delays, theta and the
  strengths (its own branch-free float64 cos/sin, ~1e-15), straight into cache-sized buffers that
  finufft reads; NUFFTs of path blocks are summed, so beyond the path set it needs ~1.5 MiB a
  thread for any number of paths x antennas. Antennas are split over `nthreads` threads, each
  antenna's sum in a fixed order, so the bytes do not depend on the thread count. Its relative
  error against the direct sum is about 5e-10 (finufft tolerance `FAST_EPS`); tests hold it to 1e-5.
- ``method="nufft-basic"``: the first fast method (numpy passes, finufft threads), for benchmarks.

The IF power |a|^2 equals the received RF power (unit mixer conversion gain); noise and ADC full
scale refer to the same point.
"""
from __future__ import annotations

import logging
import math
import os

import numpy as np

from ..constants import SPEED_OF_LIGHT_M_PER_S
from ..errors import RimrError
from .paths import PathSet
from .rig import Rig

log = logging.getLogger(__name__)

#: finufft tolerance of the fast method; its relative error against the direct sum stays <= 1e-7
FAST_EPS = 1e-9
#: upper bound on antennas x paths float64 values held at once by the direct sum (32 MiB per array)
_CHUNK_VALUES = 4_000_000
#: the fast method works on blocks of at most this many antennas x paths values (512 KiB per array),
#: so its elementwise passes run from cache instead of memory; NUFFTs of path blocks are summed
_CACHE_VALUES = 1 << 16


def _antennas(rig: Rig, tx_m, rx_m) -> tuple[np.ndarray, np.ndarray]:
    tx = rig.tx_positions_m if tx_m is None else np.asarray(tx_m, np.float64)
    rx = rig.rx_positions_m if rx_m is None else np.asarray(rx_m, np.float64)
    if tx.ndim != 2 or tx.shape[1] != 3 or tx.shape != rx.shape:
        raise ValueError(f"tx_m and rx_m must both be [A, 3], got {tx.shape} and {rx.shape}")
    return tx, rx


def _nonzero(paths: PathSet) -> PathSet:
    keep = paths.amplitude != 0
    return paths if keep.all() else paths.select(keep)


def synthesize_if(paths: PathSet, rig: Rig, *, method: str = "fast", tx_m: np.ndarray | None = None,
                  rx_m: np.ndarray | None = None, dtype=np.complex64, eps: float = FAST_EPS,
                  nthreads: int | None = None) -> np.ndarray:
    """Noiseless IF samples [A, N] for the paths of one view.

    paths: sensor-frame paths, P of them. tx_m, rx_m: [A, 3] antenna positions (default: the rig's
    virtual elements, slider stops included); pass a subset to synthesize only those antennas.
    method: "fast" (finufft, default), "direct" (exact float64 sum) or "nufft-basic" (the earlier fast
    method). All compute in float64 and return `dtype` [A, N]. nthreads: threads over antennas for
    "fast" (finufft's own threads for "nufft-basic"); None: OMP_NUM_THREADS, else all cores.
    """
    tx, rx = _antennas(rig, tx_m, rx_m)
    paths = _nonzero(paths)
    n = rig.chirp.num_samples
    out = np.zeros((len(tx), n), dtype=np.complex128)
    if len(paths) == 0:
        return out.astype(dtype)
    if method == "direct":
        _direct(paths, rig, tx, rx, out)
    elif method == "fast":
        _fast(paths, rig, tx, rx, out, eps, nthreads)
    elif method == "nufft-basic":
        _fast_basic(paths, rig, tx, rx, out, eps, nthreads)
    else:
        raise ValueError(f"method must be 'fast', 'nufft-basic' or 'direct', got {method!r}")
    return out.astype(dtype, copy=False)


class _Geometry:
    """Path end points as contiguous coordinate rows, for fast exact per-antenna delays."""

    def __init__(self, paths: PathSet) -> None:
        self.first = np.ascontiguousarray(paths.first_m.T)  # 3 P
        self.last = np.ascontiguousarray(paths.last_m.T)  # 3 P
        self.interior = paths.interior_m  # P

    def block(self, start: int, stop: int) -> "_Geometry":
        """The paths start:stop (views, no copies)."""
        sub = object.__new__(_Geometry)
        sub.first, sub.last = self.first[:, start:stop], self.last[:, start:stop]
        sub.interior = self.interior[start:stop]
        return sub

    def delays(self, tx: np.ndarray, rx: np.ndarray) -> np.ndarray:
        """[a, P] exact delays tau [s] for antennas tx, rx [a, 3].

        The same exact leg lengths as `PathSet.total_length_m`, evaluated coordinate by coordinate
        so no [a, P, 3] temporaries are made (five times faster for 1e6 paths).
        """
        out = np.empty((len(tx), self.interior.shape[0]))
        for i in range(len(tx)):
            out[i] = _distance(self.first, tx[i])
            out[i] += _distance(self.last, rx[i])
            out[i] += self.interior
        out /= SPEED_OF_LIGHT_M_PER_S
        return out


def _distance(points_t: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """|p - origin| for points as rows [3, P]."""
    d = points_t[0] - origin[0]
    d *= d
    for k in (1, 2):
        e = points_t[k] - origin[k]
        e *= e
        d += e
    return np.sqrt(d, out=d)


def _carrier_cycles(rig: Rig, tau: np.ndarray) -> np.ndarray:
    """f0 tau - S tau^2 / 2 [cycles]: carrier phase plus residual video phase."""
    c = rig.chirp
    return c.start_freq_hz * tau - 0.5 * c.slope_hz_per_s * tau * tau


def _direct(paths: PathSet, rig: Rig, tx, rx, out) -> None:
    c = rig.chirp
    t = np.arange(c.num_samples) / c.sample_rate_hz  # N
    path_chunk = max(1, _CHUNK_VALUES // (4 * c.num_samples))
    geo = _Geometry(paths)
    for a in range(len(tx)):
        tau = geo.delays(tx[a:a + 1], rx[a:a + 1])[0]  # P
        base = _carrier_cycles(rig, tau)
        for s in range(0, len(paths), path_chunk):
            tau_c, base_c = tau[s:s + path_chunk], base[s:s + path_chunk]
            cycles = base_c[:, None] + c.slope_hz_per_s * tau_c[:, None] * t[None, :]  # p N
            out[a] += paths.amplitude[s:s + path_chunk] @ np.exp(2j * np.pi * cycles)


def _fast_basic(paths: PathSet, rig: Rig, tx, rx, out, eps: float, nthreads: int | None) -> None:
    """The first fast method (numpy passes per block, then one NUFFT per antenna); kept for the benchmark."""
    import finufft  # imported here: only the fast path needs the compiled library

    c = rig.chirp
    n = c.num_samples
    opts = {} if nthreads is None else {"nthreads": int(nthreads)}
    plan = finufft.Plan(1, (n,), n_trans=1, eps=eps, isign=1, dtype="complex128", modeord=0, **opts)
    # finufft returns modes k = -N/2 .. N/2 - 1 (modeord 0); sample n = k + N/2, i.e. the strengths
    # carry an extra exp(i N/2 theta) and output index j is sample j directly.
    k0 = n // 2
    geo = _Geometry(paths)
    two_pi = 2.0 * np.pi
    theta_per_s = two_pi * c.slope_hz_per_s / c.sample_rate_hz
    # strength phase 2 pi (f0 tau - S tau^2 / 2) + k0 theta, folded into tau (a - b tau); it uses the
    # unwrapped theta: k0 is an integer, so wrapping theta changes it by whole turns only
    phase_a = two_pi * c.start_freq_hz + k0 * theta_per_s
    phase_b = np.pi * c.slope_hz_per_s
    for p0 in range(0, len(paths), _CACHE_VALUES):
        g = geo.block(p0, p0 + _CACHE_VALUES)
        amp = paths.amplitude[p0:p0 + _CACHE_VALUES]
        chunk = max(1, _CACHE_VALUES // len(amp))
        for s in range(0, len(tx), chunk):
            tau = g.delays(tx[s:s + chunk], rx[s:s + chunk])  # a p
            theta = theta_per_s * tau
            # finufft takes points in [-3 pi, 3 pi); in-range paths have theta in [0, 2 pi)
            if theta.max() >= 3.0 * np.pi or theta.min() < -3.0 * np.pi:
                theta -= two_pi * np.floor(theta / two_pi + 0.5)  # into [-pi, pi)
            phase = tau * -phase_b
            phase += phase_a
            phase *= tau
            strength = np.empty(phase.shape, np.complex128)  # a p
            np.cos(phase, out=strength.real)
            np.sin(phase, out=strength.imag)
            strength *= amp[None, :]
            for i in range(len(tau)):
                plan.setpts(theta[i])
                out[s + i] += plan.execute(strength[i])


# --- the default fast method: a compiled pre-pass per antenna, one NUFFT per antenna and block -----
#: paths per block of the default fast method: one NUFFT call each; its buffers (24 bytes a path per
#: thread, 1.5 MiB) stay in cache, and finufft's per-call cost is spread over many points
_PATH_BLOCK = 1 << 16
def _prepass_kernel():
    """The compiled per-(antenna, path) pre-pass (`if_kernels`: numba is imported on first use only,
    and its compiled code comes from numba's on-disk cache after the first run on a machine)."""
    from .if_kernels import prepass
    return prepass


def _fast(paths: PathSet, rig: Rig, tx, rx, out, eps: float, nthreads: int | None) -> None:
    """Antennas split over threads when nthreads > 1 (each antenna's sum always in the same order, so
    the result does not depend on the thread count); per antenna and path block the compiled pre-pass,
    then one single-threaded finufft type-1 transform, summed over path blocks."""
    import finufft

    c = rig.chirp
    n = c.num_samples
    k0 = n // 2  # finufft modes -N/2 .. N/2-1 -> sample index: strengths carry exp(i k0 theta)
    theta_per_s = 2.0 * np.pi * c.slope_hz_per_s / c.sample_rate_hz
    phase_a = 2.0 * np.pi * c.start_freq_hz + k0 * theta_per_s
    phase_b = np.pi * c.slope_hz_per_s
    prepass = _prepass_kernel()
    first_t = np.ascontiguousarray(paths.first_m.T)
    last_t = np.ascontiguousarray(paths.last_m.T)
    amp = np.ascontiguousarray(np.stack([paths.amplitude.real, paths.amplitude.imag]))
    block = min(_PATH_BLOCK, len(paths))
    workers = min(_threads(nthreads), len(tx))
    parts = np.array_split(np.arange(len(tx)), workers)

    def run(antennas: np.ndarray) -> None:
        plan = finufft.Plan(1, (n,), n_trans=1, eps=eps, isign=1, dtype="complex128", modeord=0, nthreads=1,
                            spread_sort=0)
        theta = np.empty(block)
        strength = np.empty(block, np.complex128)
        for a in antennas:
            for p0 in range(0, len(paths), block):
                p1 = min(p0 + block, len(paths))
                th, st = theta[:p1 - p0], strength[:p1 - p0]
                prepass(first_t[:, p0:p1], last_t[:, p0:p1], paths.interior_m[p0:p1], amp[:, p0:p1], tx[a],
                        rx[a], phase_a, phase_b, 1.0 / SPEED_OF_LIGHT_M_PER_S, theta_per_s, th, st.view(np.float64))
                plan.setpts(th)
                out[a] += plan.execute(st)

    if workers == 1:
        run(parts[0])
    else:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(workers) as pool:
            list(pool.map(run, parts))


def _threads(nthreads: int | None) -> int:
    if nthreads is not None:
        return max(1, int(nthreads))
    env = os.environ.get("OMP_NUM_THREADS", "")
    return max(1, int(env)) if env.isdigit() else (os.cpu_count() or 1)


# ---------------------------------------------------------------------------------------------
def thermal_noise_power_w(rig: Rig) -> float:
    """Complex noise power per ADC sample, k T F fs [W]."""
    return rig.receiver.noise_power_w(rig.chirp.sample_rate_hz)


def add_thermal_noise(if_samples: np.ndarray, rig: Rig, rng: np.random.Generator) -> np.ndarray:
    """IF samples [..., N] plus circular complex Gaussian noise of power k T F fs per sample.

    Same dtype as the input; the same generator state gives the same noise.
    """
    x = np.asarray(if_samples)
    sigma = math.sqrt(thermal_noise_power_w(rig) / 2.0)  # per I and Q rail
    noise = rng.standard_normal(size=x.shape + (2,))
    return (x + sigma * (noise[..., 0] + 1j * noise[..., 1])).astype(x.dtype, copy=False)


def _adc_scale(rig: Rig) -> tuple[float, int, int]:
    bits = rig.receiver.adc_bits
    top = 2 ** (bits - 1) - 1
    return rig.receiver.full_scale_amplitude / top, -top - 1, top


def quantize_adc(if_samples: np.ndarray, rig: Rig) -> np.ndarray:
    """Complex IF [...] in sqrt(W) -> int16 ADC codes [..., 2] (I, Q), rounded and clipped.

    Full scale `rig.receiver.full_scale_amplitude` per rail maps to code 2^(bits-1) - 1.
    """
    x = np.asarray(if_samples)
    if not np.iscomplexobj(x):
        raise ValueError("quantize_adc expects complex IF samples")
    lsb, lo, hi = _adc_scale(rig)
    iq = np.stack([x.real, x.imag], axis=-1).astype(np.float64) / lsb
    codes = np.rint(iq)
    clipped = int(np.count_nonzero((codes < lo) | (codes > hi)))
    if clipped:
        log.warning("ADC clipping: %d of %d rail samples beyond full scale (%.1f dBm)", clipped,
                    codes.size, rig.receiver.adc_full_scale_dbm)
    return np.clip(codes, lo, hi).astype(np.int16)


def dequantize_adc(codes: np.ndarray, rig: Rig) -> np.ndarray:
    """int16 ADC codes [..., 2] (I, Q) -> complex64 IF [...] in sqrt(W); inverse of `quantize_adc`."""
    c = np.asarray(codes)
    if c.shape[-1:] != (2,):
        raise RimrError(f"ADC codes must end in an (I, Q) axis of length 2, got shape {c.shape}")
    lsb, _, _ = _adc_scale(rig)
    return ((c[..., 0].astype(np.float64) + 1j * c[..., 1].astype(np.float64)) * lsb).astype(np.complex64)
