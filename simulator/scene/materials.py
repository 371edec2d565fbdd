"""Radar materials at mmWave: permittivity, conductivity, surface roughness, slab thickness.

What the tracer does with them (`simulator/trace/tracer.py`, docs/physics.md):
- A surface reflects coherently with the Fresnel coefficients r_TE, r_TM of a half space of complex
  permittivity eps' - j sigma / (omega eps0), or, for a material with a thickness (window glass),
  with the reflection R and transmission T of a homogeneous slab in air; rays continue through it.
- Roughness is a Gaussian height distribution of rms h. The coherent reflection is scaled by
  rho = exp(-2 (k h cos theta)^2) (Kirchhoff / Ament); the power it loses, |r|^2 (1 - rho^2), is
  scattered diffusely with a Lambertian pattern (cos theta_s / pi per steradian) and a random phase.
  So a rough road is a mirror at grazing incidence and a diffuse scatterer seen from above.
- Perfect conductors (car bodies) are metal; only they get edge-diffraction terms.

Values are typical 60 GHz figures. Permittivity and conductivity follow ITU-R P.2040 fits
(eps' = a f^b, sigma = c f^d, f in GHz) where the recommendation lists the material; others are
mid-range values from the mmWave literature. Roughness heights are estimates of the surfaces'
texture. They are starting points, not measurements of any particular object.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..constants import VACUUM_PERMITTIVITY_F_PER_M

#: conductivity above which a material counts as a perfect conductor for edge diffraction [S/m]
CONDUCTOR_S_PER_M = 1.0e5


@dataclass(frozen=True)
class Material:
    """One radar material."""

    name: str
    permittivity: float  #: real relative permittivity eps_r [-]
    conductivity_s_per_m: float  #: conductivity sigma [S/m]
    rms_height_m: float  #: rms height of the surface texture [m]; sets the coherent / diffuse split
    thickness_m: float = 0.0  #: > 0: a slab of this thickness in air (reflects and transmits) [m]

    def __post_init__(self) -> None:
        if not (math.isfinite(self.permittivity) and self.permittivity >= 1.0):
            raise ValueError(f"material {self.name}: permittivity must be >= 1, got {self.permittivity!r}")
        if not (math.isfinite(self.conductivity_s_per_m) and self.conductivity_s_per_m >= 0):
            raise ValueError(f"material {self.name}: conductivity must be >= 0, got "
                             f"{self.conductivity_s_per_m!r}")
        if not (math.isfinite(self.rms_height_m) and 0 <= self.rms_height_m < 0.05):
            raise ValueError(f"material {self.name}: rms_height_m must be in [0, 0.05) m, got "
                             f"{self.rms_height_m!r}")
        if not (math.isfinite(self.thickness_m) and 0 <= self.thickness_m < 0.1):
            raise ValueError(f"material {self.name}: thickness_m must be in [0, 0.1) m, got "
                             f"{self.thickness_m!r}")

    @property
    def is_slab(self) -> bool:
        return self.thickness_m > 0.0

    @property
    def is_conductor(self) -> bool:
        return self.conductivity_s_per_m >= CONDUCTOR_S_PER_M

    def complex_permittivity(self, freq_hz: float) -> complex:
        """eps_r - j sigma / (omega eps0) at `freq_hz` (exp(+j omega t) convention)."""
        omega = 2.0 * math.pi * freq_hz
        return complex(self.permittivity, -self.conductivity_s_per_m / (omega * VACUUM_PERMITTIVITY_F_PER_M))

    def to_dict(self) -> dict:
        return {"permittivity": self.permittivity, "conductivity_s_per_m": self.conductivity_s_per_m,
                "rms_height_m": self.rms_height_m, "thickness_m": self.thickness_m}


def fresnel_reflectance(cos_incidence: np.ndarray, eps: complex | np.ndarray) -> np.ndarray:
    """(|r_TE|^2 + |r_TM|^2) / 2 for a wave from air onto a half-space of complex permittivity `eps`
    (the polarisation-averaged power reflectance; reports and tests)."""
    c = np.clip(np.abs(np.asarray(cos_incidence, float)), 0.0, 1.0)
    eps = np.asarray(eps, complex)
    root = np.sqrt(eps - (1.0 - c ** 2))  # principal root: Re >= 0, the transmitted wave decays
    r_te = (c - root) / (c + root)
    r_tm = (eps * c - root) / (eps * c + root)
    return 0.5 * (np.abs(r_te) ** 2 + np.abs(r_tm) ** 2)


_REGISTRY: dict[str, Material] = {m.name: m for m in (
    # good conductor: bare car body steel / aluminium sheet
    Material("metal", 1.0, 1.0e7, 2e-6),
    # painted car body: a 0.1 mm clear-coat layer over steel is a conductor with a smooth skin
    Material("paint", 1.0, 1.0e7, 5e-6),
    # bumpers, trim: polypropylene-like plastic, tan delta ~ 0.004
    Material("plastic", 2.4, 0.03, 2e-5),
    # windows: soda-lime glass (ITU-R P.2040 a=6.31, c=0.0036, d=1.3), a 4 mm slab
    Material("glass", 6.31, 0.74, 1e-6, thickness_m=0.004),
    # tyres: carbon-black loaded rubber, lossy, tread texture of about a millimetre
    Material("rubber", 3.0, 0.6, 1e-3),
    # road surface: asphalt macrotexture of about half a millimetre rms
    Material("asphalt", 3.2, 0.3, 5e-4),
    # ITU-R P.2040: a=5.24, c=0.0462, d=0.7822
    Material("concrete", 5.24, 1.14, 3e-4),
    # cardboard / paper board (the L-box), treated as a thick board
    Material("cardboard", 2.0, 0.05, 1e-4),
    # ITU-R P.2040 plasterboard: a=2.73, c=0.0085, d=0.9395
    Material("drywall", 2.73, 0.40, 1e-4),
    # ITU-R P.2040 wood: a=1.99, c=0.0047, d=1.0718
    Material("wood", 1.99, 0.38, 2e-4),
    # car seats and dashboard: foam and fabric over a frame, low permittivity, rough
    Material("upholstery", 1.6, 0.1, 1e-3),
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
