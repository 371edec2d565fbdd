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
    from ._compact_kernel import reduce_groups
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
