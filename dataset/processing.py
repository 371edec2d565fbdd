"""Radar DSP in numpy: range FFT, angle FFTs -> intensity cube, Cartesian regrid, CFAR points.

Pure functions; every radar constant comes from the rig. `processing_torch` has the same functions
for torch tensors and agrees with these within float32 tolerance.

Cube axes (docs/contract.md): [..., azimuth, elevation, range]. Angle bins are direction cosines:
azimuth bin i holds u = x / r = sin(az) cos(el) (equal to sin(az) at zero elevation), elevation bin j
holds v = -y / r = sin(el); both grow with the index (to the right, upward). The virtual array sits on
a grid of pitch g = `rig.array.grid_unit_wavelengths` (wavelengths at the start frequency f0) in the
(tx + rx) sum coarray. After the range FFT, the phase of a range peak is the phase at the centre of the
(symmetric) window, where the instantaneous frequency is f_c = f0 + S (N - 1) / (2 fs), so an element
in cell m sees the phase -2 pi g (f_c / f0) m u. The angle transform sums exp(+2 pi j m k / M), giving
bin centres u_k = (k - M/2) / (M g) * f0 / f_c after fftshift (3 % finer than at f0 for the default
chirp: ignoring this shifts a target at 30 degrees by half a SAR beamwidth). Range bin k is at
k c fs / (2 S K) for a K-point range FFT.

Windows: the range FFT takes `rig.cube.window`; the angle transforms weight every occupied grid cell by
`rig.cube.angle_window` over the azimuth and over the elevation span of the array (Taylor, -30 dB
sidelobes and nbar 4, by default: unwindowed, a glint's -13 dB sidelobes streak across every azimuth);
an axis of fewer than three cells is left unweighted. Normalisation: the range window and the angle
weights are scaled to unit sum, so a single point target of IF amplitude |a| peaks at about |a|.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy import ndimage

from rimr.simulator.constants import SPEED_OF_LIGHT_M_PER_S
from rimr.simulator.radar.rig import Rig


def make_window(name: str, n: int) -> np.ndarray:
    """Symmetric window [n] (float64) scaled to unit sum: 'hann', 'hamming', 'blackman' or 'rect'."""
    makers = {"hann": np.hanning, "hamming": np.hamming, "blackman": np.blackman, "rect": np.ones}
    if name not in makers:
        raise ValueError(f"window must be one of {', '.join(makers)}, got {name!r}")
    w = makers[name](n).astype(np.float64)
    return w / w.sum()


def range_fft(if_samples: np.ndarray, window: str = "hann", n_fft: int | None = None,
              axis: int = -1) -> np.ndarray:
    """Windowed range FFT along `axis`: IF [..., N, ...] -> complex128 [..., n_fft, ...] (n_fft >= N)."""
    x = np.asarray(if_samples)
    n = x.shape[axis]
    shape = [1] * x.ndim
    shape[axis] = n
    return np.fft.fft(x * make_window(window, n).reshape(shape), n=n_fft, axis=axis)


def range_axis_m(rig: Rig, n_fft: int | None = None) -> np.ndarray:
    """Range of each range-bin centre [n_fft] [m]; default n_fft = rig.cube.range_bins."""
    k = rig.cube.range_bins if n_fft is None else n_fft
    c = rig.chirp
    return np.arange(k) * SPEED_OF_LIGHT_M_PER_S * c.sample_rate_hz / (2.0 * c.slope_hz_per_s * k)


def effective_carrier_hz(rig: Rig) -> float:
    """Instantaneous frequency at the centre of the sampled sweep, f0 + S (N - 1) / (2 fs) [Hz]."""
    c = rig.chirp
    return c.start_freq_hz + c.slope_hz_per_s * (c.num_samples - 1) / (2.0 * c.sample_rate_hz)


def _sine_step(bins: int, rig: Rig) -> float:
    """Direction-cosine step of one angle bin."""
    return rig.chirp.start_freq_hz / effective_carrier_hz(rig) / (bins * rig.array.grid_unit_wavelengths)


def azimuth_sines(rig: Rig) -> np.ndarray:
    """Azimuth-bin centres [az_bins] as the direction cosine u = sin(az) cos(el)."""
    m = rig.cube.azimuth_bins
    return (np.arange(m) - m // 2) * _sine_step(m, rig)


def elevation_sines(rig: Rig) -> np.ndarray:
    """Elevation-bin centres [el_bins] as sin(el)."""
    m = rig.cube.elevation_bins
    return (np.arange(m) - m // 2) * _sine_step(m, rig)


def grid_cells(rig: Rig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Occupied angle-grid cells: (cells [C, 2] (az, el), inverse [A] cell of each antenna, counts [C])."""
    cells, inverse, counts = np.unique(rig.virtual_grid, axis=0, return_inverse=True, return_counts=True)
    return cells, inverse.reshape(-1), counts


def taylor_window(n: int, nbar: int = 4, sidelobe_db: float = 30.0) -> np.ndarray:
    """Taylor window of `n` points (unnormalised, 1 + 2 sum F_m cos ...): the first `nbar` - 1
    sidelobes held near -`sidelobe_db` dB, the rest falling off like a uniform aperture's.

    Written from the closed form (Carrara, Goodman & Majewski, Spotlight SAR, app. D) so that the
    simulator needs no scipy.signal at run time.
    """
    b = 10.0 ** (sidelobe_db / 20.0)
    a = np.arccosh(b) / np.pi
    s2 = nbar ** 2 / (a ** 2 + (nbar - 0.5) ** 2)
    m = np.arange(1, nbar)
    coeff = np.empty(nbar - 1)
    for i, mi in enumerate(m):
        num = np.prod(1.0 - mi ** 2 / s2 / (a ** 2 + (m - 0.5) ** 2))
        den = np.prod(1.0 - mi ** 2 / np.delete(m, i).astype(float) ** 2)
        coeff[i] = (-1.0) ** (mi + 1) * num / (2.0 * den)
    xi = (np.arange(n) - n / 2.0 + 0.5) / n
    return 1.0 + 2.0 * np.cos(2.0 * np.pi * np.outer(xi, m)) @ coeff


def _axis_window(name: str, n: int) -> np.ndarray:
    if n < 3 or name == "rect":
        return np.ones(n)
    if name == "taylor":
        return taylor_window(n)
    return {"hann": np.hanning, "hamming": np.hamming, "blackman": np.blackman}[name](n)


@lru_cache(maxsize=16)
def angle_weights(rig: Rig) -> np.ndarray:
    """Weights [C] of the occupied grid cells (`grid_cells` order) in the angle transforms: the rig's
    angle window over the azimuth and the elevation span, their product per cell, summing to 1."""
    cells, _, _ = grid_cells(rig)
    span_az, span_el = (int(v) + 1 for v in cells.max(axis=0))
    name = rig.cube.angle_window
    w = _axis_window(name, span_az)[cells[:, 0]] * _axis_window(name, span_el)[cells[:, 1]]
    w = w / w.sum()
    w.setflags(write=False)
    return w


def angle_steering(bins: int, span: int) -> np.ndarray:
    """[bins, span] complex128: exp(+2 pi j m (k - bins/2) / bins), the zero-padded, fftshifted DFT
    of `span` occupied grid cells (row k = output bin, column m = grid cell)."""
    k = np.arange(bins) - bins // 2
    return np.exp(2j * np.pi * np.outer(k, np.arange(span)) / bins)


def radar_cube(if_samples: np.ndarray, rig: Rig) -> np.ndarray:
    """IF samples [..., A, N] -> magnitude cube float32 [..., az_bins, el_bins, range_bins].

    Elements sharing a grid cell are averaged; empty cells are zero; the angle transforms are the
    zero-padded, fftshifted DFTs over the grid (index grows with u, right, and v, up), computed as
    two small matrix products over the occupied span only, which equals the padded FFTs and is
    several times cheaper when the span is much smaller than the cube (2 elevation rows here).
    """
    x = np.asarray(if_samples)
    spec = rig.cube
    if x.shape[-2] != rig.num_antennas:
        raise ValueError(f"IF has {x.shape[-2]} antennas, rig {rig.name!r} has {rig.num_antennas}")
    lead = x.shape[:-2]
    r = range_fft(x, spec.window, spec.range_bins, axis=-1)  # ... A R
    cells, inverse, counts = grid_cells(rig)
    acc = np.zeros((len(cells),) + lead + (spec.range_bins,), np.complex128)  # C ... R
    np.add.at(acc, inverse, np.moveaxis(r, -2, 0))
    acc *= (angle_weights(rig) / counts).reshape((-1,) + (1,) * (acc.ndim - 1))
    span_az, span_el = (int(v) + 1 for v in cells.max(axis=0))
    grid = np.zeros(lead + (span_az, span_el, spec.range_bins), np.complex128)  # ... Ma Me R
    grid[..., cells[:, 0], cells[:, 1], :] = np.moveaxis(acc, 0, -2)
    e_az = angle_steering(spec.azimuth_bins, span_az)  # Az Ma (the weights sum to 1: peak = amplitude)
    e_el = angle_steering(spec.elevation_bins, span_el)  # El Me
    t = e_az @ grid.reshape(lead + (span_az, span_el * spec.range_bins))  # ... Az (Me R)
    t = t.reshape(lead + (spec.azimuth_bins, span_el, spec.range_bins))
    cube = e_el @ t  # ... Az El R
    return np.abs(cube).astype(np.float32)


def azimuth_mirror_index(bins: int) -> np.ndarray:
    """[bins] permutation that mirrors a polar cube in azimuth: cube[..., index, :, :] is the cube of the
    scene mirrored about the sensor's x = 0 plane. Bin i holds u_(i - bins//2); its mirror holds -u,
    bin 2 (bins//2) - i, taken modulo `bins` (the angle transform is periodic in the bin: for an even
    count the -M/2 bin is its own mirror)."""
    return (2 * (bins // 2) - np.arange(bins)) % bins


def mirror_asymmetry(rig: Rig) -> str | None:
    """Why the rig does not see a mirrored scene as its azimuth-mirrored cube, or None if it does.

    Mirroring the scene about the sensor's x = 0 plane gives the cube `cube[azimuth_mirror_index(M)]`
    when the virtual elements, counted with their repeats, are symmetric about that plane: then their
    grid cells are too, about the centre of the azimuth span, the angle weights (symmetric windows over
    the span) give a mirrored cell the weight of its own, and the sensor origin (the centroid of the
    phase centres) lies on the mirror plane. A set of cells that is symmetric but shared unevenly puts
    the origin off that plane: one target still mirrors, but two in one range bin interfere with the
    wrong phase (tests/test_dsp.py). Further: the element pattern is even in azimuth (cos^q, always),
    the polarisation vertical or horizontal (a slant polarisation mirrors to the other slant), and no
    SAR jitter moves a stop off its mirror. The camera's principal point is the image centre, so the
    depth image mirrors to its left-right flip. Exact up to the coarray model: a mirrored cell's TX and
    RX are not the mirrors of the cell's own pair, which changes its phase by about k (tx - rx)^2 / (8 R),
    falling as 1 / R (a residual of a few 1e-3 of the peak at 3-7 m).
    """
    if rig.sar.jitter_std_m > 0:
        return "sar.jitter_std_m > 0 moves the slider stops off their mirror positions"
    v = np.round(rig.virtual_positions_m[:, :2] / rig.chirp.wavelength_m, 6)  # (x, y) in wavelengths
    m = v * [-1.0, 1.0]
    if not np.array_equal(v[np.lexsort(v.T)], m[np.lexsort(m.T)]):  # equal as multisets
        return "its virtual elements are not symmetric about the sensor's vertical plane"
    if rig.antenna.polarization_deg % 90.0 != 0.0:
        return f"antenna.polarization_deg = {rig.antenna.polarization_deg} is neither vertical nor horizontal"
    return None


def cartesian_voxel_centres(rig: Rig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Voxel-centre coordinates of the Cartesian grid: x [X], height [H], depth [D] in metres."""
    spec = rig.cube

    def centres(bounds, n):
        lo, hi = bounds
        return lo + (np.arange(n) + 0.5) * (hi - lo) / n

    nx, nh, nd = spec.cartesian_shape
    return (centres(spec.x_bounds_m, nx), centres(spec.height_bounds_m, nh),
            centres(spec.depth_bounds_m, nd))


def cartesian_sample_indices(rig: Rig) -> np.ndarray:
    """Fractional (az, el, range) cube indices of every Cartesian voxel centre [3, X, H, D] (float64).

    Sensor frame: x right, height = -y up, depth = z forward; r = |p|, u = x / r, v = height / r.
    """
    x, h, d = cartesian_voxel_centres(rig)
    xx, hh, dd = np.meshgrid(x, h, d, indexing="ij")  # X H D
    r = np.sqrt(xx * xx + hh * hh + dd * dd)
    spec = rig.cube
    i_az = xx / r / _sine_step(spec.azimuth_bins, rig) + spec.azimuth_bins // 2
    i_el = hh / r / _sine_step(spec.elevation_bins, rig) + spec.elevation_bins // 2
    i_r = r / range_axis_m(rig)[1]
    return np.stack([i_az, i_el, i_r])


def _check_cube_shape(shape: tuple[int, ...], rig: Rig) -> None:
    spec = rig.cube
    want = (spec.azimuth_bins, spec.elevation_bins, spec.range_bins)
    if tuple(shape[-3:]) != want:
        raise ValueError(f"cube ends in {tuple(shape[-3:])}, rig {rig.name!r} makes {want} cubes")


@lru_cache(maxsize=8)
def _cached_sample_indices(rig: Rig) -> np.ndarray:
    idx = cartesian_sample_indices(rig)
    idx.setflags(write=False)
    return idx


def cartesian_cube(cube: np.ndarray, rig: Rig) -> np.ndarray:
    """Spherical cube [..., Az, El, R] -> Cartesian cube float32 [..., X, H, D] (trilinear).

    Grid bounds and shape from `rig.cube` (x_bounds_m, height_bounds_m, depth_bounds_m,
    cartesian_shape); voxels outside the spherical cube are 0.
    """
    c = np.asarray(cube, np.float32)
    _check_cube_shape(c.shape, rig)
    idx = _cached_sample_indices(rig)  # 3 X H D
    lead = c.shape[:-3]
    flat = c.reshape((-1,) + c.shape[-3:])
    out = np.stack([ndimage.map_coordinates(v, idx, order=1, mode="grid-constant", cval=0.0)
                    for v in flat])
    return out.reshape(lead + idx.shape[1:]).astype(np.float32)


def cell_to_sensor(i_az, i_el, i_r, rig: Rig) -> np.ndarray:
    """(fractional) cube indices -> sensor-frame points [..., 3]; NaN outside the visible region."""
    spec = rig.cube
    u = (np.asarray(i_az, np.float64) - spec.azimuth_bins // 2) * _sine_step(spec.azimuth_bins, rig)
    v = (np.asarray(i_el, np.float64) - spec.elevation_bins // 2) * _sine_step(spec.elevation_bins, rig)
    r = np.asarray(i_r, np.float64) * range_axis_m(rig)[1]
    w2 = 1.0 - u * u - v * v
    w = np.where(w2 >= 0, np.sqrt(np.maximum(w2, 0.0)), np.nan)
    return np.stack([r * u, -r * v, r * w], axis=-1)


def cfar_threshold(power: np.ndarray, guard: tuple[int, int, int], train: tuple[int, int, int],
                   pfa: float) -> np.ndarray:
    """Cell-averaging CFAR threshold for a power cube [Az, El, R] (same shape, float64).

    The noise level of a cell is the mean of the training ring: cells within `guard + train` of it
    (per axis) but outside `guard`, counting only cells inside the cube. alpha = n (pfa^(-1/n) - 1)
    for n training cells (square-law detector, exponential noise).
    """
    p = np.asarray(power, np.float64)
    outer = tuple(2 * (g + t) + 1 for g, t in zip(guard, train))
    inner = tuple(2 * g + 1 for g in guard)
    ones = np.ones_like(p)

    def box_sum(a, size):
        return ndimage.uniform_filter(a, size=size, mode="constant", cval=0.0) * np.prod(size)

    n = box_sum(ones, outer) - box_sum(ones, inner)
    noise = (box_sum(p, outer) - box_sum(p, inner)) / np.maximum(n, 1.0)
    n_nominal = np.prod(outer) - np.prod(inner)
    alpha = n_nominal * (pfa ** (-1.0 / n_nominal) - 1.0)
    return alpha * noise


def cfar_points(cube: np.ndarray, rig: Rig, *, guard: tuple[int, int, int] = (1, 1, 2),
                train: tuple[int, int, int] = (2, 2, 4), pfa: float = 1e-4, peaks_only: bool = True,
                min_range_m: float = 0.2, threshold_db: float | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """Classical point extraction from one magnitude cube [Az, El, R].

    CA-CFAR on power (or, with `threshold_db`, a fixed threshold that many dB below the cube peak),
    optionally keeping only local maxima (3x3x3). Returns sensor-frame points float32 [K, 3] at the
    detected bin centres and their cube magnitudes float32 [K], ordered by cube index.
    """
    mag = np.asarray(cube, np.float64)
    if mag.ndim != 3:
        raise ValueError(f"cfar_points takes one cube [Az, El, R], got shape {mag.shape}")
    power = mag * mag
    if threshold_db is None:
        hit = power > cfar_threshold(power, guard, train, pfa)
    else:
        hit = power > power.max() * 10.0 ** (-threshold_db / 10.0)
    if peaks_only:
        hit &= mag >= ndimage.maximum_filter(mag, size=3, mode="constant", cval=0.0)
    hit &= (np.arange(mag.shape[-1]) * range_axis_m(rig, mag.shape[-1])[1] >= min_range_m)[None, None, :]
    i_az, i_el, i_r = np.nonzero(hit)
    pts = cell_to_sensor(i_az, i_el, i_r, rig)
    ok = np.all(np.isfinite(pts), axis=1)
    return pts[ok].astype(np.float32), mag[i_az, i_el, i_r][ok].astype(np.float32)
