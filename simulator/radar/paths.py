"""The path set: every propagation path a scene returns, the input of IF synthesis.

A path leaves a TX, reaches its first scattering point, travels `interior_m` between scattering
points, leaves its last scattering point and reaches an RX. The first and last legs are computed per
virtual antenna from the exact TX / RX positions (near field); only the interior is shared. A point
scatterer has first == last and interior 0.

`kind` records how a path scattered (bit flags, `KIND_*`): a coherent physical-optics return
from a lit footprint, a diffuse return, an edge-diffraction term, and whether the path crossed a
slab (window glass) on the way. With `bounces` (scattering points) it lets a user split a cube into
single-bounce, multipath and diffraction parts.

All positions are in the sensor frame of the radar that observes the paths (x right, y down, z forward).
`amplitude` is the complex IF amplitude in sqrt(W) at the receiver input, including transmit power,
antenna gains, spreading loss, reflection coefficients and any speckle phase, but not the
propagation phase, which IF synthesis adds per antenna from the exact delay.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: `PathSet.kind` bits
KIND_PO, KIND_DIFFUSE, KIND_EDGE, KIND_SLAB = 1, 2, 4, 8
KIND_NAMES = {KIND_PO: "po", KIND_DIFFUSE: "diffuse", KIND_EDGE: "edge", KIND_SLAB: "slab"}


@dataclass(frozen=True)
class PathSet:
    first_m: np.ndarray  #: [P, 3] float64, first scattering point, sensor frame
    last_m: np.ndarray  #: [P, 3] float64, last scattering point, sensor frame
    interior_m: np.ndarray  #: [P] float64, path length between first and last point [m]
    amplitude: np.ndarray  #: [P] complex128, sqrt(W) at the receiver input
    object_id: np.ndarray  #: [P] int32, scene object of the last bounce (-1 = none / point target)
    triangle_id: np.ndarray  #: [P] int64, triangle of the last bounce (-1 = none)
    bounces: np.ndarray  #: [P] int8, number of scattering points (1 = direct return)
    kind: np.ndarray | None = None  #: [P] uint8 `KIND_*` bits; None = single-bounce PO (point targets)

    def __post_init__(self) -> None:
        n = len(self.amplitude)
        if self.kind is None:
            object.__setattr__(self, "kind", np.full(n, KIND_PO, np.uint8))
        conv = {"first_m": np.float64, "last_m": np.float64, "interior_m": np.float64,
                "amplitude": np.complex128, "object_id": np.int32, "triangle_id": np.int64,
                "bounces": np.int8, "kind": np.uint8}
        for name, dtype in conv.items():
            object.__setattr__(self, name, np.ascontiguousarray(getattr(self, name), dtype=dtype))
        for name in ("first_m", "last_m"):
            if getattr(self, name).shape != (n, 3):
                raise ValueError(f"PathSet.{name} has shape {getattr(self, name).shape}, expected ({n}, 3)")
        for name in ("interior_m", "object_id", "triangle_id", "bounces", "kind"):
            if getattr(self, name).shape != (n,):
                raise ValueError(f"PathSet.{name} has shape {getattr(self, name).shape}, expected ({n},)")
        if n and np.any(self.interior_m < 0):
            raise ValueError("PathSet.interior_m must be >= 0")

    def __len__(self) -> int:
        return len(self.amplitude)

    @classmethod
    def empty(cls) -> "PathSet":
        z3 = np.zeros((0, 3))
        return cls(z3, z3, np.zeros(0), np.zeros(0, complex), np.zeros(0, np.int32),
                   np.zeros(0, np.int64), np.zeros(0, np.int8), np.zeros(0, np.uint8))

    @classmethod
    def concat(cls, parts: list["PathSet"]) -> "PathSet":
        if not parts:
            return cls.empty()
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in _FIELDS))

    def select(self, mask: np.ndarray) -> "PathSet":
        """Subset by boolean mask or index array."""
        return PathSet(*(getattr(self, f)[mask] for f in _FIELDS))

    def total_length_m(self, tx_m: np.ndarray, rx_m: np.ndarray) -> np.ndarray:
        """[A, P] exact path length for TX / RX positions [A, 3] (near field, per antenna)."""
        tx = np.asarray(tx_m, float)[:, None, :]
        rx = np.asarray(rx_m, float)[:, None, :]
        return (np.linalg.norm(self.first_m[None] - tx, axis=-1) + self.interior_m[None]
                + np.linalg.norm(self.last_m[None] - rx, axis=-1))


_FIELDS = ("first_m", "last_m", "interior_m", "amplitude", "object_id", "triangle_id", "bounces", "kind")
