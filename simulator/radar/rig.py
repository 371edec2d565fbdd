"""The radar + camera rig: one typed, frozen, validated description, loaded from TOML presets.

The rig is the single source of truth for radar constants. The simulator writes `Rig.to_dict()` into
every shard; processing, training and evaluation rebuild it with `Rig.from_dict()` and never
re-declare chirp or array constants.

Units are SI unless a field name says otherwise (`_deg`, `_dbm`, `_dbi`, `_db`, `_wavelengths`).
Array positions are given in units of half a wavelength at the start frequency, as (azimuth,
elevation) pairs: azimuth grows to the right (+x of the sensor frame), elevation grows upward (-y).
"""
from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field, fields
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import RimrError
from ..constants import BOLTZMANN_J_PER_K, REFERENCE_TEMPERATURE_K, SPEED_OF_LIGHT_M_PER_S
from ..geometry import look_at
from ..presets import PresetKind, check_keys, deep_merge, is_file_reference, load


class RigError(RimrError):
    """A rig configuration that cannot work; the message names the offending value."""


def _positive(owner: str, **values: float) -> None:
    for name, value in values.items():
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise RigError(f"{owner}.{name} must be a positive number, got {value!r}")


# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Chirp:
    """FMCW chirp and ADC sampling. Complex (IQ) sampling: the IF band is [0, fs)."""

    start_freq_hz: float = 60.0e9  #: chirp start frequency [Hz]
    slope_hz_per_s: float = 29.982e12  #: frequency slope [Hz/s]
    num_samples: int = 256  #: complex ADC samples per chirp
    sample_rate_hz: float = 2.047e6  #: complex ADC sample rate [Hz]

    def __post_init__(self) -> None:
        _positive("chirp", start_freq_hz=self.start_freq_hz, slope_hz_per_s=self.slope_hz_per_s,
                  sample_rate_hz=self.sample_rate_hz)
        if not isinstance(self.num_samples, int) or self.num_samples < 2:
            raise RigError(f"chirp.num_samples must be an integer >= 2, got {self.num_samples!r}")

    @property
    def duration_s(self) -> float:
        """Sampled part of the ramp [s]."""
        return self.num_samples / self.sample_rate_hz

    @property
    def bandwidth_hz(self) -> float:
        """Sampled bandwidth B = S N / fs [Hz]."""
        return self.slope_hz_per_s * self.duration_s

    @property
    def wavelength_m(self) -> float:
        """Wavelength at the start frequency [m]; array spacings are stated in its halves."""
        return SPEED_OF_LIGHT_M_PER_S / self.start_freq_hz

    @property
    def range_resolution_m(self) -> float:
        """Range bin c / 2B [m]."""
        return SPEED_OF_LIGHT_M_PER_S / (2.0 * self.bandwidth_hz)

    @property
    def max_range_m(self) -> float:
        """Largest unambiguous range with complex sampling, c fs / 2S [m]."""
        return SPEED_OF_LIGHT_M_PER_S * self.sample_rate_hz / (2.0 * self.slope_hz_per_s)


@dataclass(frozen=True)
class ArrayLayout:
    """TX and RX antennas of one radar board, positions in half wavelengths (azimuth, elevation)."""

    tx: tuple[tuple[float, float], ...] = ((0, 0), (2, 1), (4, 0))
    rx: tuple[tuple[float, float], ...] = ((0, 0), (1, 0), (2, 0), (3, 0))
    #: which TX fire, in TDM order (0-based indices into `tx`)
    tdm_order: tuple[int, ...] = (0, 1, 2)
    #: FFT grid pitch of the virtual (tx + rx) array, in wavelengths; > 0.5 aliases angles
    grid_unit_wavelengths: float = 0.5

    def __post_init__(self) -> None:
        object.__setattr__(self, "tx", tuple(tuple(float(v) for v in p) for p in self.tx))
        object.__setattr__(self, "rx", tuple(tuple(float(v) for v in p) for p in self.rx))
        object.__setattr__(self, "tdm_order", tuple(int(i) for i in self.tdm_order))
        for name in ("tx", "rx"):
            pts = getattr(self, name)
            if not pts or any(len(p) != 2 for p in pts):
                raise RigError(f"array.{name} must be a non-empty list of [azimuth, elevation] pairs")
        if not self.tdm_order or any(i < 0 or i >= len(self.tx) for i in self.tdm_order):
            raise RigError(f"array.tdm_order {list(self.tdm_order)} must index array.tx "
                           f"(0..{len(self.tx) - 1})")
        if len(set(self.tdm_order)) != len(self.tdm_order):
            raise RigError(f"array.tdm_order {list(self.tdm_order)} repeats a TX")
        _positive("array", grid_unit_wavelengths=self.grid_unit_wavelengths)
        if self.grid_unit_wavelengths > 0.5 + 1e-12:
            raise RigError(f"array.grid_unit_wavelengths = {self.grid_unit_wavelengths} > 0.5: "
                           "virtual elements that far apart alias angles (grating lobes)")


@dataclass(frozen=True)
class Sar:
    """Slider stops: the board is moved to a regular grid of positions (row-major, bottom row first)."""

    horizontal_stops: int = 1
    horizontal_step_wavelengths: float = 2.0  #: board displacement between stops [wavelengths]
    vertical_stops: int = 1
    vertical_step_wavelengths: float = 0.25
    #: standard deviation of a fixed per-stop position error, each axis [m]; 0 = ideal slider
    jitter_std_m: float = 0.0
    jitter_seed: int = 0

    def __post_init__(self) -> None:
        for name in ("horizontal_stops", "vertical_stops"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise RigError(f"sar.{name} must be an integer >= 1, got {value!r}")
        _positive("sar", horizontal_step_wavelengths=self.horizontal_step_wavelengths,
                  vertical_step_wavelengths=self.vertical_step_wavelengths)
        if self.jitter_std_m < 0 or not math.isfinite(self.jitter_std_m):
            raise RigError(f"sar.jitter_std_m must be >= 0, got {self.jitter_std_m!r}")


@dataclass(frozen=True)
class AntennaPattern:
    """Separable cos^q element pattern, identical for every TX and RX element."""

    tx_gain_dbi: float = 7.0  #: peak TX element gain [dBi]
    rx_gain_dbi: float = 7.0  #: peak RX element gain [dBi]
    az_half_power_beamwidth_deg: float = 100.0  #: full width at -3 dB in azimuth [deg]
    el_half_power_beamwidth_deg: float = 40.0  #: full width at -3 dB in elevation [deg]
    floor_db: float = -30.0  #: gain floor relative to peak, also behind the board [dB]
    #: linear polarisation of every TX and RX element: the angle of E on the board from horizontal
    #: (+x, right) toward up [deg]; 90 = vertical. The IWR6843ISK's series-fed patch columns run
    #: vertically, so their E-plane (and polarisation) is vertical.
    polarization_deg: float = 90.0

    def __post_init__(self) -> None:
        for name in ("az_half_power_beamwidth_deg", "el_half_power_beamwidth_deg"):
            value = getattr(self, name)
            if not (0 < value < 180):
                raise RigError(f"antenna.{name} must be in (0, 180), got {value!r}")
        if self.floor_db >= 0:
            raise RigError(f"antenna.floor_db must be negative, got {self.floor_db!r}")
        if not (isinstance(self.polarization_deg, (int, float)) and math.isfinite(self.polarization_deg)):
            raise RigError(f"antenna.polarization_deg must be a number, got {self.polarization_deg!r}")

    def polarization(self, directions: np.ndarray) -> np.ndarray:
        """Unit field vectors [..., 3] (sensor frame) that the elements radiate, and receive best,
        toward unit `directions` [..., 3]: Ludwig's third definition for a linear element whose
        polarisation on the board is `polarization_deg`, smooth everywhere in front of the board.
        For a direction (x, y, z): e_x = (1 - x^2/(1+z), -x y/(1+z), -x),
        e_y = (-x y/(1+z), 1 - y^2/(1+z), -y); e = cos(psi) e_x - sin(psi) e_y (up is -y)."""
        d = np.asarray(directions, float)
        x, y, z = d[..., 0], d[..., 1], d[..., 2]
        w = 1.0 / np.maximum(1.0 + z, 1e-12)
        ex = np.stack([1.0 - x * x * w, -x * y * w, -x], axis=-1)
        ey = np.stack([-x * y * w, 1.0 - y * y * w, -y], axis=-1)
        psi = math.radians(self.polarization_deg)
        e = math.cos(psi) * ex - math.sin(psi) * ey
        return e / np.linalg.norm(e, axis=-1, keepdims=True)

    def _exponent(self, hpbw_deg: float) -> float:
        return math.log(0.5) / math.log(math.cos(math.radians(hpbw_deg) / 2.0))

    def relative_gain(self, directions: np.ndarray) -> np.ndarray:
        """Power gain relative to peak for unit directions [..., 3] in the sensor frame."""
        d = np.asarray(directions, float)
        az = np.arctan2(d[..., 0], d[..., 2])
        el = np.arcsin(np.clip(-d[..., 1] / np.maximum(np.linalg.norm(d, axis=-1), 1e-300), -1, 1))
        ca = np.clip(np.cos(az), 0.0, None)
        ce = np.clip(np.cos(el), 0.0, None)
        g = ca ** self._exponent(self.az_half_power_beamwidth_deg) * ce ** self._exponent(
            self.el_half_power_beamwidth_deg)
        return np.maximum(g, 10.0 ** (self.floor_db / 10.0))

    def two_way_gain(self, directions: np.ndarray) -> np.ndarray:
        """Linear Gt * Gr toward `directions` [..., 3] (monostatic: same direction both ways)."""
        peak = 10.0 ** ((self.tx_gain_dbi + self.rx_gain_dbi) / 10.0)
        return peak * self.relative_gain(directions) ** 2


@dataclass(frozen=True)
class Receiver:
    """Transmit power, receiver noise and ADC."""

    tx_power_dbm: float = 12.0  #: transmit power per TX [dBm]
    noise_figure_db: float = 12.0  #: receiver noise figure [dB]
    temperature_k: float = REFERENCE_TEMPERATURE_K  #: noise reference temperature [K]
    adc_bits: int = 16  #: ADC word size (DCA1000 records int16)
    adc_full_scale_dbm: float = -20.0  #: IF input power that reaches ADC full scale [dBm]

    def __post_init__(self) -> None:
        if self.noise_figure_db < 0:
            raise RigError(f"receiver.noise_figure_db must be >= 0, got {self.noise_figure_db!r}")
        _positive("receiver", temperature_k=self.temperature_k)
        if not isinstance(self.adc_bits, int) or not 2 <= self.adc_bits <= 16:
            raise RigError(f"receiver.adc_bits must be an integer in 2..16, got {self.adc_bits!r}")

    @property
    def tx_power_w(self) -> float:
        return 10.0 ** (self.tx_power_dbm / 10.0) * 1e-3

    def noise_power_w(self, sample_rate_hz: float) -> float:
        """Complex noise power per ADC sample, k T F fs [W] (complex sampling: noise bandwidth fs)."""
        return BOLTZMANN_J_PER_K * self.temperature_k * 10.0 ** (self.noise_figure_db / 10.0) * sample_rate_hz

    @property
    def full_scale_amplitude(self) -> float:
        """IF amplitude [sqrt(W)] that maps to the largest ADC code, per I and Q rail."""
        return math.sqrt(10.0 ** (self.adc_full_scale_dbm / 10.0) * 1e-3)


@dataclass(frozen=True)
class Camera:
    """Pinhole depth camera co-located with the radar (sensor frame, OpenCV axes)."""

    width: int = 256
    height: int = 256
    hfov_deg: float = 85.0
    vfov_deg: float = 54.0

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise RigError(f"camera.{name} must be a positive integer, got {value!r}")
        for name in ("hfov_deg", "vfov_deg"):
            value = getattr(self, name)
            if not (0 < value < 180):
                raise RigError(f"camera.{name} must be in (0, 180), got {value!r}")

    @property
    def intrinsics(self) -> np.ndarray:
        """3x3 K; pixel (u, v) has its centre at (u + 0.5, v + 0.5)."""
        fx = self.width / 2.0 / math.tan(math.radians(self.hfov_deg) / 2.0)
        fy = self.height / 2.0 / math.tan(math.radians(self.vfov_deg) / 2.0)
        return np.array([[fx, 0.0, self.width / 2.0], [0.0, fy, self.height / 2.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Views:
    """Where the radar+camera pairs stand around the object (world frame, z up).

    layout "square": edge midpoints of a square of side `square_side_m` centred on `center_m`;
    "ring": `count` views equally spaced on a circle of `radius_m`, the first at `start_deg`;
    "explicit": `positions_m`. Every view looks at (center x, center y, `look_at_height_m`).
    """

    layout: str = "square"
    count: int = 4
    square_side_m: float = 10.0
    radius_m: float = 5.0
    start_deg: float = 0.0
    height_m: float = 1.25
    look_at_height_m: float | None = None  #: None = same as height_m (horizontal boresight)
    center_m: tuple[float, float] = (0.0, 0.0)
    positions_m: tuple[tuple[float, float, float], ...] = ()
    #: half-size of the scene around the centre that must lie inside the radar's max range [m]
    scene_radius_m: float = 3.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "center_m", tuple(float(v) for v in self.center_m))
        object.__setattr__(self, "positions_m", tuple(tuple(float(v) for v in p) for p in self.positions_m))
        if self.layout not in ("square", "ring", "explicit"):
            raise RigError(f"views.layout must be 'square', 'ring' or 'explicit', got {self.layout!r}")
        if self.layout == "square" and self.count != 4:
            raise RigError(f"views.count must be 4 for the 'square' layout, got {self.count!r}")
        if self.layout == "explicit":
            if not self.positions_m or any(len(p) != 3 for p in self.positions_m):
                raise RigError("views.positions_m must list [x, y, z] positions for the 'explicit' layout")
            object.__setattr__(self, "count", len(self.positions_m))
        if not isinstance(self.count, int) or self.count < 1:
            raise RigError(f"views.count must be a positive integer, got {self.count!r}")
        _positive("views", square_side_m=self.square_side_m, radius_m=self.radius_m,
                  scene_radius_m=self.scene_radius_m)

    def positions(self) -> np.ndarray:
        """View positions [V, 3], world frame [m]."""
        cx, cy = self.center_m
        if self.layout == "explicit":
            return np.array(self.positions_m, float)
        if self.layout == "square":
            h = self.square_side_m / 2.0
            xy = [(h, 0.0), (0.0, h), (-h, 0.0), (0.0, -h)]
        else:
            ang = np.radians(self.start_deg) + 2 * np.pi * np.arange(self.count) / self.count
            xy = list(zip(self.radius_m * np.cos(ang), self.radius_m * np.sin(ang)))
        return np.array([(cx + x, cy + y, self.height_m) for x, y in xy], float)

    def poses(self) -> np.ndarray:
        """Sensor-to-world poses [V, 4, 4]."""
        tz = self.height_m if self.look_at_height_m is None else self.look_at_height_m
        target = (self.center_m[0], self.center_m[1], tz)
        return np.stack([look_at(p, target) for p in self.positions()])


@dataclass(frozen=True)
class CubeSpec:
    """Radar cube made by dataset.processing: FFT sizes, window, optional Cartesian regrid."""

    azimuth_bins: int = 64
    elevation_bins: int = 64
    range_bins: int = 256
    window: str = "hann"  #: range window
    #: window of the azimuth and elevation transforms, over each axis of the array's grid span
    angle_window: str = "taylor"
    #: Cartesian regrid in the sensor frame: x (right), height (up = -y), depth (z) bounds [m] and sizes
    x_bounds_m: tuple[float, float] = (-2.0, 2.0)
    height_bounds_m: tuple[float, float] = (-1.25, 1.75)
    depth_bounds_m: tuple[float, float] = (3.0, 7.0)
    cartesian_shape: tuple[int, int, int] = (64, 64, 256)  #: (x, height, depth)

    def __post_init__(self) -> None:
        for name in ("azimuth_bins", "elevation_bins", "range_bins"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise RigError(f"cube.{name} must be a positive integer, got {value!r}")
        if self.window not in ("hann", "hamming", "blackman", "rect"):
            raise RigError(f"cube.window must be hann, hamming, blackman or rect, got {self.window!r}")
        if self.angle_window not in ("taylor", "hann", "hamming", "blackman", "rect"):
            raise RigError(f"cube.angle_window must be taylor, hann, hamming, blackman or rect, got "
                           f"{self.angle_window!r}")
        for name in ("x_bounds_m", "height_bounds_m", "depth_bounds_m"):
            lo, hi = getattr(self, name)
            object.__setattr__(self, name, (float(lo), float(hi)))
            if not lo < hi:
                raise RigError(f"cube.{name} = [{lo}, {hi}] must be increasing")
        if self.depth_bounds_m[0] <= 0:
            raise RigError(f"cube.depth_bounds_m must start above 0, got {self.depth_bounds_m[0]}")
        shape = tuple(int(v) for v in self.cartesian_shape)
        if len(shape) != 3 or min(shape) < 1:
            raise RigError(f"cube.cartesian_shape must be 3 positive integers, got {self.cartesian_shape!r}")
        object.__setattr__(self, "cartesian_shape", shape)


# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Rig:
    """Everything about the sensors that the data depends on."""

    name: str = "custom"
    chirp: Chirp = field(default_factory=Chirp)
    array: ArrayLayout = field(default_factory=ArrayLayout)
    sar: Sar = field(default_factory=Sar)
    antenna: AntennaPattern = field(default_factory=AntennaPattern)
    receiver: Receiver = field(default_factory=Receiver)
    camera: Camera = field(default_factory=Camera)
    views: Views = field(default_factory=Views)
    cube: CubeSpec = field(default_factory=CubeSpec)

    def __post_init__(self) -> None:
        grid = self._grid_float()
        if np.max(np.abs(grid - np.round(grid))) > 1e-6:
            raise RigError(
                "array/sar: virtual elements do not fall on the grid of pitch "
                f"{self.array.grid_unit_wavelengths} wavelengths (check sar.*_step_wavelengths "
                "and the array positions)")
        idx = np.round(grid).astype(int)
        span = idx.max(axis=0) - idx.min(axis=0) + 1
        if span[0] > self.cube.azimuth_bins or span[1] > self.cube.elevation_bins:
            raise RigError(f"cube.azimuth_bins/elevation_bins ({self.cube.azimuth_bins}, "
                           f"{self.cube.elevation_bins}) are smaller than the virtual array "
                           f"({span[0]} x {span[1]} grid cells)")
        if self.cube.range_bins < self.chirp.num_samples:
            raise RigError(f"cube.range_bins ({self.cube.range_bins}) must be >= chirp.num_samples "
                           f"({self.chirp.num_samples})")
        dist = np.linalg.norm(self.views.positions()[:, :2] - np.array(self.views.center_m), axis=1)
        needed = float(dist.max() + self.views.scene_radius_m)
        if needed > self.chirp.max_range_m:
            raise RigError(f"chirp: max range {self.chirp.max_range_m:.2f} m is shorter than the scene "
                           f"({needed:.2f} m = view distance + views.scene_radius_m); raise "
                           "chirp.sample_rate_hz or lower chirp.slope_hz_per_s")
        if self.cube.depth_bounds_m[1] > self.chirp.max_range_m:
            raise RigError(f"cube.depth_bounds_m ends at {self.cube.depth_bounds_m[1]} m, beyond the "
                           f"max range {self.chirp.max_range_m:.2f} m")

    # -- virtual array -------------------------------------------------------------------------
    def _stops(self) -> np.ndarray:
        """Nominal slider offsets [n_stops, 2] in wavelengths (az, el), vertical-major order."""
        s = self.sar
        return np.array([(h * s.horizontal_step_wavelengths, v * s.vertical_step_wavelengths)
                         for v in range(s.vertical_stops) for h in range(s.horizontal_stops)], float)

    def _element_index(self) -> np.ndarray:
        """[A, 3] (stop, tx, rx) per virtual element: stop-major, then TDM order, then RX."""
        return np.array([(s, t, r) for s in range(len(self._stops()))
                         for t in self.array.tdm_order for r in range(len(self.array.rx))], int)

    def _grid_float(self) -> np.ndarray:
        tx = np.array(self.array.tx) * 0.5  # wavelengths
        rx = np.array(self.array.rx) * 0.5
        e = self._element_index()
        # moving the board by d moves the (tx + rx) virtual position by 2 d
        virt = tx[e[:, 1]] + rx[e[:, 2]] + 2.0 * self._stops()[e[:, 0]]
        return virt / self.array.grid_unit_wavelengths

    @property
    def num_antennas(self) -> int:
        return len(self._element_index())

    @cached_property
    def virtual_grid(self) -> np.ndarray:
        """[A, 2] integer (azimuth, elevation) cell of each virtual element, starting at 0."""
        idx = np.round(self._grid_float()).astype(np.int64)
        return idx - idx.min(axis=0)

    @cached_property
    def _positions(self) -> tuple[np.ndarray, np.ndarray]:
        lam = self.chirp.wavelength_m
        e = self._element_index()
        tx_w = np.array(self.array.tx)[e[:, 1]] * 0.5  # [A, 2] wavelengths (az, el)
        rx_w = np.array(self.array.rx)[e[:, 2]] * 0.5
        stop_w = self._stops()[e[:, 0]]
        n_stops = len(self._stops())
        jitter = np.zeros((n_stops, 3))
        if self.sar.jitter_std_m > 0:  # a fixed per-stop positioning error of the slider
            jitter = np.random.default_rng(self.sar.jitter_seed).normal(0.0, self.sar.jitter_std_m,
                                                                        size=(n_stops, 3))

        def to_xyz(az_el_w: np.ndarray) -> np.ndarray:
            # azimuth -> +x, elevation -> up = -y, the board in the z = 0 plane
            return np.stack([az_el_w[:, 0] * lam, -az_el_w[:, 1] * lam, np.zeros(len(az_el_w))], axis=1)

        tx_nominal, rx_nominal = to_xyz(tx_w + stop_w), to_xyz(rx_w + stop_w)
        # the sensor-frame origin is the centroid of the nominal virtual phase centres
        centre = ((tx_nominal + rx_nominal) / 2.0).mean(axis=0)
        return tx_nominal + jitter[e[:, 0]] - centre, rx_nominal + jitter[e[:, 0]] - centre

    @property
    def tx_positions_m(self) -> np.ndarray:
        """[A, 3] TX position behind each virtual element, sensor frame [m] (slider stop included)."""
        return self._positions[0].copy()

    @property
    def rx_positions_m(self) -> np.ndarray:
        """[A, 3] RX position behind each virtual element, sensor frame [m]."""
        return self._positions[1].copy()

    @property
    def virtual_positions_m(self) -> np.ndarray:
        """[A, 3] virtual element phase centres (tx + rx) / 2, sensor frame [m]."""
        tx, rx = self._positions
        return (tx + rx) / 2.0

    # -- serialisation ---------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON description: the configuration plus, under "derived", what outside tools need."""
        d = dataclasses.asdict(self)
        d["derived"] = {
            "bandwidth_hz": self.chirp.bandwidth_hz,
            "range_resolution_m": self.chirp.range_resolution_m,
            "max_range_m": self.chirp.max_range_m,
            "wavelength_m": self.chirp.wavelength_m,
            "num_antennas": self.num_antennas,
            "tx_positions_m": self.tx_positions_m.tolist(),
            "rx_positions_m": self.rx_positions_m.tolist(),
            "virtual_positions_m": self.virtual_positions_m.tolist(),
            "virtual_grid": self.virtual_grid.tolist(),
            "camera_intrinsics": self.camera.intrinsics.tolist(),
            "sensor_to_world": self.views.poses().tolist(),
            "if_model": "a * exp(j 2 pi (f0 tau + S tau t_n - S tau^2 / 2)), t_n = n / fs",
        }
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "rig") -> "Rig":
        """Build a rig from `to_dict()` output or a TOML table; unknown keys are errors."""
        kwargs: dict[str, Any] = {}
        section_types = {"chirp": Chirp, "array": ArrayLayout, "sar": Sar, "antenna": AntennaPattern,
                         "receiver": Receiver, "camera": Camera, "views": Views, "cube": CubeSpec}
        check_keys(data, [f.name for f in fields(cls)] + ["derived"], source, error=RigError)
        for key, value in data.items():
            if key == "derived":
                continue
            if key == "name":
                kwargs["name"] = str(value)
                continue
            typ = section_types[key]
            if not isinstance(value, dict):
                raise RigError(f"{source}: [{key}] must be a table, got {value!r}")
            check_keys(value, [f.name for f in fields(typ)], source, key, RigError)
            try:
                kwargs[key] = typ(**{k: _tuplify(v) for k, v in value.items()})
            except RigError as exc:
                raise RigError(f"{source}: {exc}") from None
            except TypeError as exc:
                raise RigError(f"{source}: [{key}] {exc}") from None
        try:
            return cls(**kwargs)
        except RigError as exc:
            raise RigError(f"{source}: {exc}") from None

    @classmethod
    def from_json(cls, text: str, source: str = "rig") -> "Rig":
        return cls.from_dict(json.loads(text), source=source)


def _tuplify(value: Any) -> Any:
    if isinstance(value, list):
        return tuple(_tuplify(v) for v in value)
    return value


#: the rig presets shipped in simulator/radar/presets/
RIG_PRESETS = PresetKind("rig", "rimr.simulator.radar", error=RigError)


def rig_presets() -> list[str]:
    """Names of the rig presets shipped with the package."""
    return RIG_PRESETS.names()


def load_rig(name_or_path: str | Path, overrides: dict[str, Any] | None = None) -> Rig:
    """Load a preset by name (see `rig_presets()`) or a TOML file; a file may name a `base` preset
    and override only some keys. `overrides` is merged last, e.g. {"camera": {"width": 64}}."""
    data, source = load(RIG_PRESETS, name_or_path, own_keys=("name",))
    if not is_file_reference(name_or_path):
        data.setdefault("name", str(name_or_path))
    if overrides:
        data = deep_merge(data, overrides)
    return Rig.from_dict(data, source=source)
