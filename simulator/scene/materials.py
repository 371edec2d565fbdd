"""Radar materials at mmWave: permittivity, conductivity, roughness, and Fresnel reflection.

Values are typical 60 GHz figures (ITU-R P.2040 style fits eps' = a f^b, sigma = c f^d evaluated at
60 GHz where the recommendation lists the material; car-body steel is a good conductor). They are
starting points, not measurements of any particular object.

The scattering model the tracer uses per material (see `simulator/trace/tracer.py`):
- a specular lobe around the mirror direction: a von Mises-Fisher lobe (unit integral over the
  sphere, close to a Gaussian in the angle off the mirror direction) of width `lobe_width_rad`
  (the rms surface slope; never narrower than `MIN_LOBE_RAD`),
- a weak diffuse (Lambertian) part carrying `diffuse_fraction` of the reflected power,
- both scaled by the polarisation-averaged Fresnel power reflectance at the incidence angle.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..constants import VACUUM_PERMITTIVITY_F_PER_M

#: Narrowest specular lobe [rad]: even a smooth car panel is curved and finite (diffraction ~ lambda/D)
MIN_LOBE_RAD = math.radians(1.5)


@dataclass(frozen=True)
class Material:
    """One radar material. `roughness` is the rms surface slope [rad], which sets the lobe width."""

    name: str
    permittivity: float  #: real relative permittivity eps_r [-]
    conductivity_s_per_m: float  #: conductivity sigma [S/m]
    roughness: float  #: rms surface slope [rad]; the specular lobe width
    diffuse_fraction: float  #: share of the reflected power scattered diffusely [-]

    def __post_init__(self) -> None:
        if not (math.isfinite(self.permittivity) and self.permittivity >= 1.0):
            raise ValueError(f"material {self.name}: permittivity must be >= 1, got {self.permittivity!r}")
        if not (math.isfinite(self.conductivity_s_per_m) and self.conductivity_s_per_m >= 0):
            raise ValueError(f"material {self.name}: conductivity must be >= 0, got "
                             f"{self.conductivity_s_per_m!r}")
        if not (0 <= self.roughness < 1.0):
            raise ValueError(f"material {self.name}: roughness (rms slope, rad) must be in [0, 1), "
                             f"got {self.roughness!r}")
        if not (0 <= self.diffuse_fraction <= 1):
            raise ValueError(f"material {self.name}: diffuse_fraction must be in [0, 1], got "
                             f"{self.diffuse_fraction!r}")

    @property
    def lobe_width_rad(self) -> float:
        """Standard deviation of the specular lobe [rad]."""
        return max(self.roughness, MIN_LOBE_RAD)

    def complex_permittivity(self, freq_hz: float) -> complex:
        """eps_r - j sigma / (omega eps0) at `freq_hz` (exp(+j omega t) convention)."""
        omega = 2.0 * math.pi * freq_hz
        return complex(self.permittivity, -self.conductivity_s_per_m / (omega * VACUUM_PERMITTIVITY_F_PER_M))

    def reflectance(self, cos_incidence: np.ndarray, freq_hz: float) -> np.ndarray:
        """Polarisation-averaged Fresnel power reflectance for cos(theta_i) [...] -> [...] in [0, 1]."""
        return fresnel_reflectance(cos_incidence, self.complex_permittivity(freq_hz))


def fresnel_reflectance(cos_incidence: np.ndarray, eps: complex | np.ndarray) -> np.ndarray:
    """(|r_TE|^2 + |r_TM|^2) / 2 for a wave from air onto a half-space of complex permittivity `eps`.

    cos_incidence [...] (|cos|, clipped to [0, 1]); eps scalar or broadcastable to it.
    """
    c = np.clip(np.abs(np.asarray(cos_incidence, float)), 0.0, 1.0)
    eps = np.asarray(eps, complex)
    root = np.sqrt(eps - (1.0 - c ** 2))  # principal root: Re >= 0, the transmitted wave decays
    r_te = (c - root) / (c + root)
    r_tm = (eps * c - root) / (eps * c + root)
    return 0.5 * (np.abs(r_te) ** 2 + np.abs(r_tm) ** 2)


_REGISTRY: dict[str, Material] = {m.name: m for m in (
    # good conductor: car body steel / aluminium; mirror-like panels
    Material("metal", 1.0, 1.0e7, 0.03, 0.01),
    # windows, laminated glass (ITU-R P.2040: a=6.31, c=0.0036, d=1.3)
    Material("glass", 6.31, 0.74, 0.02, 0.01),
    # tyres: carbon-black loaded rubber, lossy and a little rough
    Material("rubber", 3.0, 0.6, 0.15, 0.15),
    # road surface: macrotexture of a few mm is rough at lambda = 5 mm
    Material("asphalt", 3.2, 0.3, 0.25, 0.3),
    # ITU-R P.2040: a=5.24, c=0.0462, d=0.7822
    Material("concrete", 5.24, 1.14, 0.15, 0.2),
    # cardboard / paper board (the L-box)
    Material("cardboard", 2.0, 0.05, 0.08, 0.2),
    # ITU-R P.2040 plasterboard: a=2.73, c=0.0085, d=0.9395
    Material("drywall", 2.73, 0.40, 0.05, 0.1),
    # ITU-R P.2040 wood: a=1.99, c=0.0047, d=1.0718
    Material("wood", 1.99, 0.38, 0.1, 0.2),
)}


def material_names() -> list[str]:
    """Names of the registered materials."""
    return sorted(_REGISTRY)


def get_material(name: str) -> Material:
    """The material called `name`; KeyError listing the known ones otherwise."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise KeyError(f"unknown material {name!r}; materials: {', '.join(material_names())}") from None
