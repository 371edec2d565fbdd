"""Point scatterers (corner-reflector stand-ins) -> PathSet with radar-equation amplitudes.

A point target at range R (from the sensor-frame origin, the centroid of the virtual array) with
radar cross-section sigma returns the power

    P_r = P_t G_t G_r lambda^2 sigma / ((4 pi)^3 R^4),

with the two-way antenna gain of `rig.antenna` toward the target and lambda at the centre of the
sampled sweep, f0 + B/2. The PathSet amplitude is sqrt(P_r) in sqrt(W), real and positive (a
trihedral corner reflector does not change the phase); IF synthesis adds the propagation phase from
the exact per-antenna distances, so the point is a true near-field scatterer.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..constants import SPEED_OF_LIGHT_M_PER_S
from ..errors import RimrError
from ..geometry import spherical_to_sensor
from .paths import PathSet
from .rig import Rig


@dataclass(frozen=True)
class PointTarget:
    range_m: float
    azimuth_deg: float
    elevation_deg: float
    rcs_m2: float = 1.0

    def __post_init__(self) -> None:
        for name in ("range_m", "azimuth_deg", "elevation_deg", "rcs_m2"):
            if not math.isfinite(getattr(self, name)):
                raise RimrError(f"target {name} must be finite, got {getattr(self, name)!r}")
        if self.range_m <= 0:
            raise RimrError(f"target range must be > 0 m, got {self.range_m}")
        if not -90.0 < self.azimuth_deg < 90.0:
            raise RimrError(f"target azimuth must be in (-90, 90) deg, got {self.azimuth_deg}")
        if not -90.0 < self.elevation_deg < 90.0:
            raise RimrError(f"target elevation must be in (-90, 90) deg, got {self.elevation_deg}")
        if self.rcs_m2 <= 0:
            raise RimrError(f"target RCS must be > 0 m^2, got {self.rcs_m2}")

    @classmethod
    def parse(cls, text: str) -> "PointTarget":
        """Parse "R_M,AZ_DEG,EL_DEG[,RCS_M2]" as given on the command line."""
        parts = [p.strip() for p in text.split(",")]
        if len(parts) not in (3, 4):
            raise RimrError(f"--target {text!r}: expected R_M,AZ_DEG,EL_DEG[,RCS_M2]")
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise RimrError(f"--target {text!r}: every field must be a number") from None
        try:
            return cls(*values)
        except RimrError as exc:
            raise RimrError(f"--target {text!r}: {exc}") from None


def sweep_centre_wavelength_m(rig: Rig) -> float:
    """Wavelength at the centre of the sampled sweep, f0 + B/2 [m]."""
    c = rig.chirp
    return SPEED_OF_LIGHT_M_PER_S / (c.start_freq_hz + 0.5 * c.bandwidth_hz)


def received_power_w(rig: Rig, range_m, rcs_m2, directions: np.ndarray) -> np.ndarray:
    """Radar-equation received power [W] for point targets; directions [..., 3] sensor frame."""
    lam = sweep_centre_wavelength_m(rig)
    r = np.asarray(range_m, np.float64)
    gain = rig.antenna.two_way_gain(directions)
    return rig.receiver.tx_power_w * gain * lam ** 2 * np.asarray(rcs_m2, np.float64) / (
        (4.0 * np.pi) ** 3 * r ** 4)


def point_targets(targets: list[PointTarget], rig: Rig) -> PathSet:
    """One single-bounce path per target, sensor frame, amplitude sqrt(P_r) (see module doc)."""
    if not targets:
        return PathSet.empty()
    r = np.array([t.range_m for t in targets])
    az = np.radians([t.azimuth_deg for t in targets])
    el = np.radians([t.elevation_deg for t in targets])
    rcs = np.array([t.rcs_m2 for t in targets])
    pts = spherical_to_sensor(r, az, el)  # K 3
    amp = np.sqrt(received_power_w(rig, r, rcs, pts / r[:, None]))
    k = len(targets)
    return PathSet(first_m=pts, last_m=pts, interior_m=np.zeros(k), amplitude=amp.astype(complex),
                   object_id=np.full(k, -1), triangle_id=np.full(k, -1), bounces=np.ones(k))


def check_in_range(targets: list[PointTarget], rig: Rig) -> None:
    """Refuse targets beyond the rig's unambiguous range (they would alias to a wrong range)."""
    for t in targets:
        if t.range_m >= rig.chirp.max_range_m:
            raise RimrError(f"--target at {t.range_m} m is beyond the max range "
                            f"{rig.chirp.max_range_m:.2f} m of rig {rig.name!r}")
