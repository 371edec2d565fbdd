"""Radar ray tracing by shooting and bouncing ray tubes with physical optics (SBR-PO) -> `PathSet`.

The model (docs/physics.md has the derivation and the checks):
- The radar's field of view is cut into cells of a grid in azimuth and elevation; each cell is a
  ray tube bounded by the four rays through its corners. Corner rays are shared by neighbouring
  tubes, so on a smooth surface the footprints of neighbouring tubes tile it without gaps or
  overlaps, whatever the ray density.
- Rays bounce specularly (and continue through window glass, a thin slab) up to `max_bounces`.
  Every ray carries its field vector: the antenna's polarisation at launch, then the complex
  TE / TM reflection or transmission coefficients of every interaction, and the unfolded length.
- A tube whose four corners hit one plane (within `plane_tol_wavelengths`) of one object and
  material is regular: its footprint there is the quad of the four hit points. It radiates toward
  the radar by the physical-optics integral over that footprint: the induced surface currents of
  the local plane wave (with the reflection coefficients), times the exact integral of the
  linear-phase footprint (area x sinc x sinc of the two-way path change across its edges), with the
  field of a tube of power P_t G_t dOmega / (4 pi) spread over its cross-section there. The sum
  over tubes is therefore the PO integral over the lit surface, and a plate, a sphere or a corner
  converges to its PO answer instead of growing with the number of rays.
- A tube whose corners disagree (an edge, a silhouette, a shadow line, a curved patch) is split
  into four and traced again, `refine_levels` times. At the finest level a curved tube counts as
  regular, and a tube across a boundary gives each surface it touches the share of the cell's
  footprint (projected on that surface's plane) of the corners that hit it.
- Rough surfaces lose coherent power as exp(-(2 k h cos)^2) and scatter it diffusely (Lambertian,
  a hashed speckle phase per surface cell): the power, not the amplitude, is per tube, so it too is
  independent of the ray step. A multi-bounce path that ends diffusely is also emitted reversed
  (diffuse first, then the same specular chain), its reciprocal twin.
- A return after two or more reflections, or through glass, needs its last leg to the radar free:
  one return ray per corner (tubes with mixed visibility refine like any boundary), and glass on
  that leg multiplies the field by its transmission.
- First-order edge diffraction of conductor edges is added by `simulator/edges.py`.

IF amplitudes are the complex conjugates of the physical amplitudes (the IF model's exp(+j k L)),
in sqrt(W) at the receiver input. The wavelength is the sweep centre's, f0 + B / 2.
Everything is deterministic: the same scene, rig and settings give the same bytes.
"""
from __future__ import annotations

import logging
import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np

from .backends import RayCaster, default_threads, resolve_caster
from ..constants import SPEED_OF_LIGHT_M_PER_S
from ..errors import RimrError
from ..geometry import invert_pose, transform_points
from ..radar.paths import KIND_DIFFUSE, KIND_PO, KIND_SLAB, PathSet
from ..radar.rig import Rig
from ..scene.scene import Scene
from . import kernels as kern
from .compaction import compact, prune
from .edges import edge_paths

log = logging.getLogger(__name__)

FOUR_PI = 4.0 * math.pi
SQ_DEG_SR = math.radians(1.0) ** 2  #: one square degree [sr]
#: bits of the interaction code in a ray key (one bit per interaction: 0 reflect, 1 transmit)
_CODE_BITS = 12
#: corner order of a cell: (0, 0), (1, 0), (1, 1), (0, 1) in (azimuth, elevation) steps
_CORNERS = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.int64)
#: tubes whose field has fallen below this (relative to the launch field) stop bouncing
_MIN_FIELD = 1e-3
#: terms weaker than this re the noise power per sample, normalised to one square degree of tubes,
#: are not kept before merging (far below anything `prune_db` keeps)
EARLY_FLOOR_DB = -100.0
#: rays per casting job on the tracer's threads
_CAST_BLOCK = 16384


@dataclass(frozen=True)
class TraceSettings:
    """Ray density, field of view, bounces, refinement and pruning of the SBR-PO tracer."""

    angular_step_deg: float = 0.25  #: tube grid pitch in azimuth and elevation [deg]
    az_fov_deg: tuple[float, float] = (-60.0, 60.0)  #: azimuth limits of the ray fan [deg]
    #: elevation limits [deg]; down to -90 so the fan reaches the ground at the radar's foot
    el_fov_deg: tuple[float, float] = (-90.0, 40.0)
    #: below this elevation the fan sees only the ground near the radar and uses a coarser pitch
    near_el_deg: float = -25.0
    near_step_factor: int = 3  #: pitch multiplier below near_el_deg
    max_bounces: int = 3  #: scattering points per path (1 = direct returns only)
    refine_levels: int = 2  #: at most this many times a tube is split into four
    #: a tube across a boundary is split while its footprint is wider than this [m]; then the
    #: boundary is placed inside it by bisection
    refine_size_m: float = 0.01
    plane_tol_wavelengths: float = 1.0 / 64.0  #: how far the surface may leave its tube's plane
    diffuse: bool = True  #: diffuse scattering of rough surfaces
    edges: bool = True  #: first-order edge diffraction of conductor edges
    #: after merging, the weakest paths are dropped while together they carry at most this power,
    #: re the noise power per sample [dB] (-40: the largest error in a cube cell is then about 10 dB
    #: under the cube's noise floor); None keeps every path
    prune_db: float | None = -40.0
    max_range_m: float | None = None  #: None = the chirp's unambiguous range
    speckle_cell_m: float = 0.005  #: surface cell that shares one speckle phase [m]
    offset_m: float = 1e-4  #: ray origins leave surfaces by this along the normal [m]

    def __post_init__(self) -> None:
        object.__setattr__(self, "az_fov_deg", tuple(float(v) for v in self.az_fov_deg))
        object.__setattr__(self, "el_fov_deg", tuple(float(v) for v in self.el_fov_deg))
        step = self.angular_step_deg
        if not (isinstance(step, (int, float)) and math.isfinite(step) and 0 < step <= 5):
            raise RimrError(f"trace: angular_step_deg must be in (0, 5], got {step!r}")
        lo, hi = self.az_fov_deg
        if not -90 <= lo < hi <= 90:
            raise RimrError(f"trace.az_fov_deg {self.az_fov_deg} must be increasing within [-90, 90]")
        lo, hi = self.el_fov_deg
        if not -90 <= lo < hi <= 90:
            raise RimrError(f"trace.el_fov_deg {self.el_fov_deg} must be increasing within [-90, 90]")
        if not isinstance(self.max_bounces, int) or not 1 <= self.max_bounces <= 10:
            raise RimrError(f"trace.max_bounces must be an integer in 1..10, got {self.max_bounces!r}")
        if not isinstance(self.refine_levels, int) or not 0 <= self.refine_levels <= 6:
            raise RimrError(f"trace.refine_levels must be an integer in 0..6, got {self.refine_levels!r}")
        if not isinstance(self.near_step_factor, int) or not 1 <= self.near_step_factor <= 8:
            raise RimrError(f"trace.near_step_factor must be an integer in 1..8, got {self.near_step_factor!r}")
        if not 0 < self.plane_tol_wavelengths <= 1:
            raise RimrError(f"trace.plane_tol_wavelengths must be in (0, 1], got {self.plane_tol_wavelengths!r}")
        if not (math.isfinite(self.refine_size_m) and self.refine_size_m > 0):
            raise RimrError(f"trace.refine_size_m must be positive, got {self.refine_size_m!r}")
        if self.speckle_cell_m <= 0 or self.offset_m <= 0:
            raise RimrError("trace.speckle_cell_m and trace.offset_m must be positive")

    @property
    def step_deg(self) -> float:
        return float(self.angular_step_deg)


#: presets: the same physics (bounce order, diffuse and edge terms) at every preset, and grids that nest
#: in one lattice and refine to the same finest tubes (0.0625 deg), so that they converge to one
#: answer; they differ in the coarse grid, which sets how well small or thin objects are found
TRACE_PRESETS = {
    "draft": TraceSettings(angular_step_deg=0.5, refine_levels=3),
    "default": TraceSettings(),
    "high": TraceSettings(angular_step_deg=0.125, refine_levels=1),
}


def trace_settings(preset: str = "default", **overrides) -> TraceSettings:
    """A preset (KeyError listing them if unknown) with field overrides."""
    if preset not in TRACE_PRESETS:
        raise KeyError(f"unknown trace preset {preset!r}; presets: {', '.join(TRACE_PRESETS)}")
    try:
        return replace(TRACE_PRESETS[preset], **overrides)
    except TypeError as exc:
        raise RimrError(f"trace settings: {exc}") from None


#: the scattering model's name and version in shard attributes (`scattering_model`)
MODEL = "sbr-po"
MODEL_VERSION = 1


def scattering_model(rig: Rig, settings: TraceSettings) -> dict:
    """What wrote a dataset's radar data: the model, its settings and the materials' parameters, for
    shard attributes (`rimr-sim inspect` prints it)."""
    from dataclasses import asdict
    from ..scene.materials import get_material, material_names
    return {"model": MODEL, "version": MODEL_VERSION, "frequency_hz": sweep_centre_frequency_hz(rig),
            "polarization_deg": rig.antenna.polarization_deg, "settings": asdict(settings),
            "materials": {n: get_material(n).to_dict() for n in material_names()},
            "doc": "docs/physics.md"}


def sweep_centre_frequency_hz(rig: Rig) -> float:
    """f0 + B / 2: the frequency at which the tracer evaluates scattering."""
    return rig.chirp.start_freq_hz + 0.5 * rig.chirp.bandwidth_hz


# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Band:
    """A product grid of tubes over [az0, az0 + n_az daz] x [el0, el0 + n_el del] (radians)."""

    az0: float
    el0: float
    d_az: float
    d_el: float
    n_az: int
    n_el: int

    def directions(self, level: int, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        """Sensor-frame unit directions [N, 3] of the grid corners (i, j) at refinement `level`."""
        f = 1.0 / (1 << level)
        az = self.az0 + i * (self.d_az * f)
        el = self.el0 + j * (self.d_el * f)
        c = np.cos(el)
        return np.stack([c * np.sin(az), -np.sin(el), c * np.cos(az)], axis=-1)

    def solid_angle(self, level: int, j: np.ndarray) -> np.ndarray:
        """Solid angle [N] of the cells in row j at `level` [sr]."""
        f = 1.0 / (1 << level)
        el = self.el0 + j * (self.d_el * f)
        return self.d_az * f * (np.sin(el + self.d_el * f) - np.sin(el))

    def cells(self) -> np.ndarray:
        """Level-0 cells [C, 2] (i, j), row-major by elevation."""
        j, i = np.meshgrid(np.arange(self.n_el), np.arange(self.n_az), indexing="ij")
        return np.stack([i.ravel(), j.ravel()], axis=1).astype(np.int64)


def fan_bands(settings: TraceSettings) -> list[Band]:
    """The tube grids of the field of view: the near-ground band (coarser) and the main band."""
    step = math.radians(settings.step_deg)
    az0, az1 = (math.radians(v) for v in settings.az_fov_deg)
    el0, el1 = (math.radians(v) for v in settings.el_fov_deg)
    split = min(max(math.radians(settings.near_el_deg), el0), el1)
    bands = []
    for lo, hi, s in ((el0, split, step * settings.near_step_factor), (split, el1, step)):
        if hi - lo <= 1e-12:
            continue
        n_az = max(1, int(math.ceil((az1 - az0) / s - 1e-9)))
        n_el = max(1, int(math.ceil((hi - lo) / s - 1e-9)))
        bands.append(Band(az0, lo, (az1 - az0) / n_az, (hi - lo) / n_el, n_az, n_el))
    return bands


# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Tables:
    """Per-triangle and per-material arrays the kernels read."""

    v0: np.ndarray
    normals: np.ndarray
    obj: np.ndarray
    mat: np.ndarray
    local: np.ndarray
    eps: np.ndarray
    thickness: np.ndarray
    rms: np.ndarray
    slab_tri: np.ndarray  #: [T] bool: the triangle is a slab (glass)


def _tables(scene: Scene, freq_hz: float) -> _Tables:
    soup = scene.soup
    mats = soup.materials
    return _Tables(np.ascontiguousarray(soup.triangles[:, 0], np.float64),
                   np.ascontiguousarray(soup.normals, np.float64),
                   np.ascontiguousarray(soup.object_id, np.int32),
                   np.ascontiguousarray(soup.material_index, np.int32),
                   np.ascontiguousarray(soup.local_triangle, np.int64),
                   np.array([m.complex_permittivity(freq_hz) for m in mats], np.complex128),
                   np.array([m.thickness_m for m in mats], np.float64),
                   np.array([m.rms_height_m for m in mats], np.float64),
                   np.array([m.is_slab for m in mats], bool)[soup.material_index])


@dataclass
class _View:
    """One radar view: the scene's caster and tables, the pose, and the radar constants."""

    caster: object
    tab: _Tables
    settings: TraceSettings
    rig: Rig
    eye: np.ndarray
    rot: np.ndarray
    w2s: np.ndarray
    k: float
    lam: float
    max_len: float
    floor_amp: float
    tx_peak: float
    rx_peak: float
    speckle_seed: np.uint64
    threads: int
    scene: Scene | None = None


@lru_cache(maxsize=4)
def _pool_for(threads: int, pid: int) -> ThreadPoolExecutor:
    return ThreadPoolExecutor(threads, thread_name_prefix="rimr-trace")


def _cast(view: _View, org: np.ndarray, dirs: np.ndarray, tmax: np.ndarray) -> np.ndarray:
    """Closest-hit triangle [N] int64 (-1 = miss) of rays with tmax [N]."""
    n = len(org)
    if n == 0:
        return np.zeros(0, np.int64)
    caster = view.caster
    if not caster.capabilities.prim_queries:
        return np.asarray(caster.intersect(org, dirs, tmax).triangle, np.int64)
    fast = caster.intersect_prim
    o32 = np.ascontiguousarray(org, np.float32)
    d32 = np.ascontiguousarray(dirs, np.float32)
    t32 = np.ascontiguousarray(np.maximum(tmax, 0.0), np.float32)
    if view.threads <= 1 or n <= _CAST_BLOCK:
        return np.asarray(fast(o32, d32, t32), np.int64)
    edges = list(range(0, n, _CAST_BLOCK)) + [n]
    parts = list(_pool_for(view.threads, os.getpid()).map(
        lambda ab: fast(o32[ab[0]:ab[1]], d32[ab[0]:ab[1]], t32[ab[0]:ab[1]].copy()), zip(edges[:-1], edges[1:])))
    return np.concatenate(parts).astype(np.int64)


def _lookup(keys: np.ndarray, want: np.ndarray) -> np.ndarray:
    """Index into the sorted `keys` of every entry of `want` (any shape), -1 where absent."""
    flat = want.ravel()
    pos = np.searchsorted(keys, flat)
    pos = np.minimum(pos, len(keys) - 1) if len(keys) else np.zeros_like(pos)
    ok = (keys[pos] == flat) if len(keys) else np.zeros(len(flat), bool)
    return np.where(ok, pos, -1).reshape(want.shape)


_POPCOUNT = np.array([bin(i).count("1") for i in range(1 << 10)], np.int64)


def _return_classes(view: _View, p: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Return-leg class of surface points p [N, 3] (normals n facing the arriving ray) toward the
    radar: RET_FREE, RET_GLASS (the first thing on the way is a slab) or RET_BLOCKED (an opaque
    surface, or the radar is behind the surface)."""
    out = np.full(len(p), kern.RET_BLOCKED, np.int8)
    if len(p) == 0:
        return out
    w = view.eye - p
    dist = np.linalg.norm(w, axis=1)
    w /= dist[:, None]
    front = np.einsum("ij,ij->i", w, n) > 0
    org = p + view.settings.offset_m * n
    prim = _cast(view, org[front], w[front], dist[front] - 2 * view.settings.offset_m)
    cls = np.where(prim < 0, kern.RET_FREE, np.where(view.tab.slab_tri[np.maximum(prim, 0)], kern.RET_GLASS,
                                                     kern.RET_BLOCKED)).astype(np.int8)
    out[front] = cls
    return out


def _glass_return(view: _View, cen: np.ndarray, vecs: list[np.ndarray]) -> None:
    """Multiply the radiated field vectors `vecs` ([N, 3] each, in place) of footprints at cen [N, 3]
    by the transmission of every slab on their way to the radar; zero where an opaque surface is
    on the way. At most four slabs are crossed."""
    tab, off = view.tab, view.settings.offset_m
    w = view.eye - cen
    dist = np.linalg.norm(w, axis=1)
    w /= dist[:, None]
    # leave the footprint's own surface toward the radar (the radar is on its lit side)
    org, left, live = cen + off * w, dist - off, np.arange(len(cen))
    for _ in range(4):
        if not len(live):
            return
        prim = _cast(view, org[live], w[live], left[live] - 2 * off)
        hit = prim >= 0
        if not hit.any():
            return
        idx, tri = live[hit], prim[hit]
        glass = tab.slab_tri[tri]
        for v in vecs:
            v[idx[~glass]] = 0.0
        idx, tri = idx[glass], tri[glass]
        nrm = tab.normals[tri]
        dn = np.einsum("ij,ij->i", w[idx], nrm)
        t = np.einsum("ij,ij->i", tab.v0[tri] - org[idx], nrm) / np.where(dn == 0, 1.0, dn)
        nrm = np.where((dn > 0)[:, None], -nrm, nrm)
        kern.transmit_slabs(vecs[0], vecs[1], idx, np.abs(dn), tab.mat[tri], np.ascontiguousarray(nrm), w,
                            tab.eps, tab.thickness, tab.rms, view.k)
        org[idx] = org[idx] + (t + off)[:, None] * w[idx]
        left[idx] = left[idx] - t - off
        live = idx


def _amplitudes(view: _View, cen: np.ndarray, f_po: np.ndarray, f_d: np.ndarray, curv: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """IF amplitudes (PO part, diffuse part) [N] of footprints at cen [N, 3] (world) radiating the
    vectors f_po, f_d: projected on the receive polarisation, times sqrt(G_r) lambda / (4 pi R)."""
    s = transform_points(view.w2s, cen)
    r = np.linalg.norm(s, axis=1)
    d_s = s / r[:, None]
    gain = view.rx_peak * view.rig.antenna.relative_gain(d_s)
    e_rx = view.rig.antenna.polarization(d_s) @ view.rot.T  # world
    scale = np.sqrt(gain) * view.lam / (FOUR_PI * r)
    a_po = np.einsum("ij,ij->i", e_rx, f_po) * scale
    a_d = np.einsum("ij,ij->i", e_rx, f_d) * scale
    # IF sign: the conjugate of the physical amplitude; the curvature phase is a path phase
    return np.conj(a_po) * np.exp(1j * curv), np.conj(a_d)


@dataclass
class _Tubes:
    """Live tubes of one level at one bounce."""

    cell: np.ndarray  #: [T] index into the level's cells
    code: np.ndarray  #: [T] interaction code (bit per interaction, 1 = transmitted)
    src: np.ndarray  #: [T, 3] image source of the incident wave (world)
    first: np.ndarray  #: [T, 3] first reflection point (world), NaN before it
    nv: np.ndarray  #: [T] reflection points so far

    def take(self, idx) -> "_Tubes":
        return _Tubes(self.cell[idx], self.code[idx], self.src[idx], self.first[idx], self.nv[idx])


def _reflect_points(src: np.ndarray, cen: np.ndarray, nq: np.ndarray) -> np.ndarray:
    d = np.einsum("ij,ij->i", src - cen, nq)
    return src - 2.0 * d[:, None] * nq


class _Emitter:
    """The point terms of one level, kept apart by cell until the level's refinement is known: a
    cell refined at a later bounce drops every term it made. Terms that the radar cannot tell
    apart are merged afterwards (`paths.compact`)."""

    def __init__(self) -> None:
        self.cols: list[tuple] = []

    def add(self, cell, b, first, point, lin, a_po, a_d, obj, local, nv, omega, slab) -> None:
        if len(cell):
            self.cols.append((cell, first, point, lin, a_po, a_d, obj, local, nv, omega, slab))

    def paths(self, view: _View, drop: np.ndarray) -> PathSet:
        if not self.cols:
            return PathSet.empty()
        cols = [np.concatenate(c) for c in zip(*self.cols)]
        keep = ~drop[cols[0]]
        _, first, point, lin, a_po, a_d, obj, local, nv, omega, slab = (c[keep] for c in cols)
        r_first = np.linalg.norm(first - view.eye, axis=1)
        r_out = np.linalg.norm(point - view.eye, axis=1)
        interior = np.where(nv == 0, 0.0, np.maximum(lin - r_first, 0.0))
        total = r_first + interior + r_out
        norm = SQ_DEG_SR / omega
        inside = total <= view.max_len
        po = inside & (np.abs(a_po) * norm >= view.floor_amp)
        dif = inside & (np.abs(a_d) ** 2 * norm >= view.floor_amp ** 2)
        slab_bit = np.where(slab, KIND_SLAB, 0).astype(np.uint8)
        bounces = (nv + 1).astype(np.int8)
        # reciprocity: a diffuse end gets its twin (diffuse first, then the same chain back); a
        # specular chain's PO estimate is shared half and half with its reversed path, whose own
        # (GO on the other surfaces, PO on the first) estimate does the same, so each ordering of
        # a multi-bounce pair carries the mean of the two estimates
        multi = po & (nv >= 1)
        half = np.where(multi, 0.5, 1.0)
        twin = dif & (nv >= 1)
        rows = [np.nonzero(po)[0], np.nonzero(multi)[0], np.nonzero(dif)[0], np.nonzero(twin)[0]]
        f = np.concatenate([first[rows[0]], point[rows[1]], first[rows[2]], point[rows[3]]])
        last = np.concatenate([point[rows[0]], first[rows[1]], point[rows[2]], first[rows[3]]])
        amp = np.concatenate([a_po[rows[0]] * half[rows[0]], 0.5 * a_po[rows[1]], a_d[rows[2]], a_d[rows[3]]])
        kind = np.concatenate([KIND_PO | slab_bit[rows[0]], KIND_PO | slab_bit[rows[1]], KIND_DIFFUSE | slab_bit[rows[2]],
                               KIND_DIFFUSE | slab_bit[rows[3]]]).astype(np.uint8)
        idx = np.concatenate(rows)
        # the radar's frame up to its rotation (origin at the radar, world axes); trace_paths turns
        # the merged paths into the sensor frame
        return PathSet(f - view.eye, last - view.eye, interior[idx], amp, obj[idx], local[idx], bounces[idx], kind)


#: a tube whose corner normals stay within this of its quad's normal [deg] is a curved patch (a smooth
#: surface, or a mesh's facets fine enough to stand for one); beyond it the facets meet at a crease,
#: which is cut like any boundary, so a coarse mesh returns its facets' PO whatever the tube size (a
#: curved patch across a crease would make up a glint whose strength follows the tube size)
SMOOTH_DEG = 4.0
#: a footprint whose corner phases spread over more than this [rad] is written as terms at its
#: (sub-cells') vertices and edges, the exact divided-difference form of its integral, so that each
#: term's phase follows the frequency across the sweep (inside a surface the terms of neighbours
#: cancel, and `paths.compact` merges them); otherwise as one term at its centroid
SPLIT_RAD = 1.5
#: sub-cells per footprint edge are chosen so that the path's quadratic part across one stays below
QUADRATIC_RAD = 0.1
#: inner corners are left out only where all four tubes' phases spread over more than this: far
#: from any stationary point, where the path is close to linear over them
INNER_SPREAD_RAD = 4.0 * math.pi
MAX_SUBCELLS = 4


def _quad_terms(view: _View, em: _Emitter, cell, b, cen, f_po, f_d, pts, lin4, ltot, spread, area, first4, src, obj,
                local, nv, omega, slab, inner=None, nrm4=None, nq=None) -> None:
    """Point terms of quad footprints (corners pts [T, 4, 3], incident lengths lin4 and two-way
    lengths ltot [T, 4], their phase spread [T] and area [T]): F_po projected and conjugated (IF
    sign) times the footprint's phase integral (`kernels.subcell_terms`: sub-cells that follow the
    path's curvature; one centroid term for a small phase spread, else vertex and edge terms whose
    phases follow the frequency, and which cancel between neighbours inside a surface), and the
    diffuse part at the centroid."""
    a_unit, a_d = _amplitudes(view, cen, f_po, f_d, np.zeros(len(cen)))
    scale = np.where(area > 0, a_unit / np.where(area > 0, area, 1.0), 0.0)
    off = (lin4 - np.linalg.norm(pts - src[:, None, :], axis=2)).mean(axis=1)
    ltot_c = np.linalg.norm(cen - src, axis=1) + off + np.linalg.norm(cen - view.eye, axis=1)
    if nq is None:
        ba = bb = np.zeros(len(pts))
        nq = np.zeros((len(pts), 3))
    else:
        ba, bb = kern.bulge(pts, nrm4, nq)
    w_out = view.eye - cen
    w_out /= np.linalg.norm(w_out, axis=1, keepdims=True)
    k_in = cen - src
    k_in /= np.linalg.norm(k_in, axis=1, keepdims=True)
    lift = np.abs(0.25 * (ba + bb)) * np.abs(np.einsum("ij,ij->i", nq, w_out - k_in))
    quad = view.k * (np.abs(ltot.mean(axis=1) - ltot_c) + lift)
    # sub-cells follow the path's and the surface's curvature where they matter: away from any
    # stationary point (a large spread) a flat footprint's terms nearly cancel its neighbours'
    flat = view.k * lift < QUADRATIC_RAD
    nsub = np.where((spread > INNER_SPREAD_RAD) & flat, 1,
                    np.clip(np.ceil(np.sqrt(quad / QUADRATIC_RAD)), 1, MAX_SUBCELLS)).astype(np.int64)
    vertex_form = spread > SPLIT_RAD
    if inner is None:
        inner = np.zeros((len(pts), 4), bool)
    integral, centre, lin_ref, t_i, t_p, t_l, coeff = kern.subcell_terms(
        pts, lin4, src, view.eye, view.k, nsub, vertex_form, inner & (nsub == 1)[:, None], SPLIT_RAD, nq, ba, bb)
    first_c = _first_point(first4, cen, nv)
    mono = np.where(vertex_form, 0.0, scale * integral)
    rows = np.nonzero((mono != 0) | (a_d != 0))[0]
    em.add(cell[rows], b, first_c[rows], centre[rows], lin_ref[rows], mono[rows], a_d[rows], obj[rows], local[rows],
           nv[rows], omega[rows], slab[rows])
    if len(t_i):
        first = np.where((nv[t_i] == 0)[:, None], t_p, first_c[t_i])
        em.add(cell[t_i], b, first, t_p, t_l, scale[t_i] * coeff, np.zeros(len(t_i), complex), obj[t_i], local[t_i],
               nv[t_i], omega[t_i], slab[t_i])


def _first_point(first4: np.ndarray, cen: np.ndarray, nv: np.ndarray) -> np.ndarray:
    """First reflection point of footprints: the mean of their corner rays' first points, or the
    footprint itself when it is the first."""
    out = cen.copy()
    later = nv > 0
    if later.any():
        out[later] = first4[later].mean(axis=1)
    return out


def _trace_level(view: _View, band: Band, level: int, cells: np.ndarray) -> tuple[PathSet, np.ndarray]:
    """Trace the cells [C, 2] of `band` at refinement `level` through all bounces.

    Returns the paths of the cells that did not need refining, and the cells that do."""
    st, tab = view.settings, view.tab
    final = level >= st.refine_levels
    ncol = (band.n_az << level) + 1
    corner_ij = cells[:, None, :] + _CORNERS[None]  # C 4 2
    corner_id = corner_ij[..., 1] * ncol + corner_ij[..., 0]  # C 4
    uniq = np.unique(corner_id)
    dirs_s = band.directions(level, uniq % ncol, uniq // ncol)
    omega = band.solid_angle(level, cells[:, 1])  # C
    cell_angle = max(band.d_az, band.d_el) / (1 << level)
    centre = band.directions(level, cells[:, 0] + 0.5, cells[:, 1] + 0.5)
    p_cell = (view.rig.receiver.tx_power_w * view.tx_peak * view.rig.antenna.relative_gain(centre) * omega
              / FOUR_PI)

    # rays of bounce 1: one per corner, interaction code 0
    key = uniq << _CODE_BITS
    org = np.broadcast_to(view.eye, dirs_s.shape).copy()
    dirs = dirs_s @ view.rot.T
    length = np.zeros(len(uniq))
    field = (view.rig.antenna.polarization(dirs_s) @ view.rot.T).astype(np.complex128)
    first_hit = np.full((len(uniq), 3), np.nan)  # each ray's first reflection point
    n_c = len(cells)
    tubes = _Tubes(np.arange(n_c), np.zeros(n_c, np.int64), np.broadcast_to(view.eye, (n_c, 3)).copy(),
                   np.full((n_c, 3), np.nan), np.zeros(n_c, np.int64))
    refine = np.zeros(n_c, bool)
    polys = _Polys.empty()
    em = _Emitter()
    plane_tol = st.plane_tol_wavelengths * view.lam
    for b in range(1, st.max_bounces + 1):
        if not len(tubes.cell) and not len(polys):
            break
        prim = _cast(view, org, dirs, view.max_len - length)
        valid, t, p, nrm, cos = kern.hits(prim, org, dirs, tab.v0, tab.normals)
        tri = np.where(valid, prim, 0)
        code = key & ((1 << _CODE_BITS) - 1)
        pc = _POPCOUNT[code]
        need = valid & ((b - pc >= 2) | (pc > 0))
        ret = np.full(len(key), kern.RET_FREE, np.int8)
        if need.any():
            ret[need] = _return_classes(view, p[need], nrm[need])
        ridx = _lookup(key, (corner_id[tubes.cell] << _CODE_BITS) | tubes.code[:, None])
        status, cen, eu, ev, nq, area = kern.classify_tubes(
            ridx, valid, tri, p, nrm, tab.obj, tab.mat, ret, plane_tol, math.cos(math.radians(10.0)),
            math.cos(math.radians(SMOOTH_DEG)))
        lin_ray = length + t
        boundary = status == kern.BOUNDARY
        if final:
            fine = boundary
        else:
            # a boundary tube is split while its footprint is wider than refine_size_m
            hit = np.where(ridx >= 0, valid[np.maximum(ridx, 0)], False)
            reach = np.where(hit, lin_ray[np.maximum(ridx, 0)], 0.0).max(axis=1)
            fine = boundary & (reach * cell_angle <= st.refine_size_m)
            refine[tubes.cell[boundary & ~fine]] = True
            # a curved tube is split like a boundary while wider than refine_size_m, so that every
            # preset takes a curved surface (or a mesh's facets and creases) as patches of one size,
            # and further while too curved for its sub-cells to follow
            shape = np.nonzero(status == kern.SHAPE)[0]
            if len(shape):
                r = ridx[shape]
                ba, bb = kern.bulge(p[r], nrm[r], nq[shape])
                bend = view.k * 2.0 * np.abs(0.25 * (ba + bb))
                wide = reach[shape] * cell_angle > st.refine_size_m
                refine[tubes.cell[shape[wide | (bend > MAX_SUBCELLS ** 2 * QUADRATIC_RAD)]]] = True
        # a curved tube (one object and material, normals within 45 degrees) is regular too: its
        # footprint is the curved patch that its corners' normals describe (`kernels.bulge`)
        good = (status == kern.REGULAR) | (status == kern.SHAPE)
        good &= ~refine[tubes.cell]
        sel = np.nonzero(good)[0]
        slab_t = _POPCOUNT[tubes.code] > 0
        if len(sel):
            r4 = ridx[sel]
            pts = p[r4]
            lin4 = lin_ray[r4]
            kin = dirs[r4].sum(axis=1)
            kin /= np.linalg.norm(kin, axis=1, keepdims=True)
            jin = field[r4].mean(axis=1)
            c0 = r4[:, 0]
            lead_tri = tri[c0]
            cen_s, area_s = cen[sel], area[sel]
            f_po, f_d = kern.tube_fields(
                cen_s, area_s, kin, jin, nq[sel], np.ones(len(sel)), tab.mat[lead_tri], tab.obj[lead_tri],
                tab.local[lead_tri], p_cell[tubes.cell[sel]], view.eye, tab.eps, tab.thickness,
                tab.rms, view.k, view.speckle_seed, 1.0 / st.speckle_cell_m, st.diffuse)
            _glass_back(view, ret[c0], cen_s, f_po, f_d)
            # corner rays inside a plane region whose four tubes all take the vertex form there
            ltot4 = lin4 + np.linalg.norm(pts - view.eye, axis=2)
            spread = view.k * (ltot4.max(axis=1) - ltot4.min(axis=1))
            vform = spread > INNER_SPREAD_RAD
            n_all = np.bincount(ridx[ridx >= 0], minlength=len(key))
            r_vf = r4[vform].ravel()
            n_vf = np.bincount(r_vf, minlength=len(key))
            nsum = np.stack([np.bincount(r_vf, np.repeat(nq[sel][vform][:, x], 4), len(key)) for x in range(3)], 1)
            inner = (n_all == 4) & (n_vf == 4) & (np.linalg.norm(nsum, axis=1) > 4.0 - 1e-9)
            _quad_terms(view, em, tubes.cell[sel], b, cen_s, f_po, f_d, pts, lin4, ltot4, spread, area_s,
                        first_hit[r4], tubes.src[sel], tab.obj[lead_tri], tab.local[lead_tri], tubes.nv[sel],
                        omega[tubes.cell[sel]], slab_t[sel], inner[r4], nrm[r4], nq[sel])
        # polygon tubes: the boundary tubes of the finest size, and those carried on from earlier bounces
        if len(polys):
            polys = _poly_step(view, em, band, level, cells, polys, _poly_hits(view, polys, b), b, p_cell, omega)
        if fine.any():
            part = np.nonzero(fine & ~refine[tubes.cell])[0]
            if len(part):
                new = _quads_to_polys(tubes, part, ridx, cells, org, dirs, length, field, first_hit)
                new = _poly_step(view, em, band, level, cells, new, _quad_hits_as_poly(part, ridx, valid, t, p, nrm,
                                                                                       cos, tri, ret), b, p_cell, omega)
                polys = _concat_polys(polys, new)
        if b == st.max_bounces or (not len(sel) and not len(polys)):
            break
        # children: the reflected tube, and the transmitted one on a slab
        glass = tab.slab_tri[tri[ridx[sel, 0]]]
        parent = np.concatenate([sel, sel[glass]])
        branch = np.concatenate([np.zeros(len(sel), np.int64), np.ones(int(glass.sum()), np.int64)])
        src = tubes.src[parent].copy()
        refl = branch == 0
        cen_p = np.concatenate([cen[sel], cen[sel][glass]])
        nq_p = np.concatenate([nq[sel], nq[sel][glass]])
        src[refl] = _reflect_points(src[refl], cen_p[refl], nq_p[refl])
        first = tubes.first[parent].copy()
        starts = refl & (tubes.nv[parent] == 0)
        first[starts] = cen_p[starts]
        children = _Tubes(tubes.cell[parent], (tubes.code[parent] << 1) | branch, src, first,
                          tubes.nv[parent] + refl)
        # the rays they need: every corner of every child, spawned from the parent corner ray
        want = np.unique(((corner_id[children.cell] << _CODE_BITS) | children.code[:, None]).ravel())
        parent_key = ((want >> _CODE_BITS) << _CODE_BITS) | ((want & ((1 << _CODE_BITS) - 1)) >> 1)
        pr = _lookup(key, parent_key)
        ok = pr >= 0
        ok[ok] = valid[pr[ok]]
        want, pr = want[ok], pr[ok]
        br = want & 1
        starts_ray = (br == 0) & ((b - 1 - pc[pr]) == 0)  # a reflection with none before it
        first_hit = np.where(starts_ray[:, None], p[pr], first_hit[pr])
        org, dirs, length, field = kern.spawn(pr, br, org, dirs, length, field, t, p, nrm, cos, tri, tab.mat,
                                              tab.eps, tab.thickness, tab.rms, view.k, st.offset_m)
        key = want
        # tubes whose field has faded stop here
        cidx = _lookup(key, (corner_id[children.cell] << _CODE_BITS) | children.code[:, None])
        strong = np.all(cidx >= 0, axis=1)
        mag = np.zeros(len(cidx))
        mag[strong] = np.abs(field[cidx[strong]]).max(axis=(1, 2))
        tubes = children.take(np.nonzero(strong & (mag >= _MIN_FIELD))[0])
    return em.paths(view, refine), cells[refine]


def _glass_back(view: _View, ret_lead: np.ndarray, cen: np.ndarray, f_po: np.ndarray, f_d: np.ndarray) -> None:
    """Glass on the way back to the radar (in place), for footprints whose return leg meets a slab."""
    via_glass = ret_lead == kern.RET_GLASS
    if via_glass.any():
        g = np.nonzero(via_glass)[0]
        vp, vd = f_po[g], f_d[g]
        _glass_return(view, cen[g], [vp, vd])
        f_po[g], f_d[g] = vp, vd


#: bisection steps that place a boundary inside a finest-level tube (to 1/64 of its width)
BISECTION_STEPS = 6
#: most vertices a polygon tube may have (a convex polygon cut by a line gains at most one)
MAX_VERTICES = 8


@dataclass
class _Polys:
    """Polygon tubes: the lit parts of finest-level tubes that a boundary crosses. Each vertex is a
    ray (its grid coordinates in the level's cell grid and its state for the coming bounce); the
    polygon's power is its share `frac` of its cell's (by area in the grid)."""

    cell: np.ndarray  #: [P]
    code: np.ndarray  #: [P]
    src: np.ndarray  #: [P, 3]
    nv: np.ndarray  #: [P] reflection points so far
    nvert: np.ndarray  #: [P]
    g: np.ndarray  #: [P, V, 2] grid coordinates of the vertices
    org: np.ndarray  #: [P, V, 3]
    dirs: np.ndarray  #: [P, V, 3]
    length: np.ndarray  #: [P, V]
    field: np.ndarray  #: [P, V, 3] complex
    first: np.ndarray  #: [P, V, 3] first reflection point of each vertex ray (NaN before it)

    @staticmethod
    def empty() -> "_Polys":
        v = MAX_VERTICES
        z = np.zeros(0, np.int64)
        return _Polys(z, z, np.zeros((0, 3)), z, z, np.zeros((0, v, 2)), np.zeros((0, v, 3)), np.zeros((0, v, 3)),
                      np.zeros((0, v)), np.zeros((0, v, 3), complex), np.zeros((0, v, 3)))

    def __len__(self) -> int:
        return len(self.cell)


@dataclass
class _PolyHits:
    """The hits of polygon tubes' vertex rays at one bounce (flattened [P, V] arrays)."""

    valid: np.ndarray
    t: np.ndarray
    p: np.ndarray
    nrm: np.ndarray
    cos: np.ndarray
    tri: np.ndarray
    ret: np.ndarray


def _poly_hits(view: _View, polys: _Polys, b: int) -> _PolyHits:
    tab = view.tab
    n, v = polys.g.shape[:2]
    used = np.arange(v)[None, :] < polys.nvert[:, None]
    org, dirs, length = polys.org[used], polys.dirs[used], polys.length[used]
    prim = _cast(view, org, dirs, view.max_len - length)
    ok, t, p, nrm, cos = kern.hits(prim, org, dirs, tab.v0, tab.normals)
    tri = np.where(ok, prim, 0)
    pc = _POPCOUNT[np.repeat(polys.code, polys.nvert)]
    need = ok & ((b - pc >= 2) | (pc > 0))
    ret = np.full(len(ok), kern.RET_FREE, np.int8)
    if need.any():
        ret[need] = _return_classes(view, p[need], nrm[need])

    def full(x, fill):
        out = np.full((n, v) + x.shape[1:], fill, x.dtype)
        out[used] = x
        return out
    return _PolyHits(full(ok, False), full(t, 0.0), full(p, 0.0), full(nrm, 0.0), full(cos, 0.0), full(tri, 0),
                     full(ret, kern.RET_BLOCKED))


def _poly_step(view, em, band, level, cells, polys: _Polys, h: _PolyHits, b: int, p_cell, omega) -> _Polys:
    """One bounce of polygon tubes whose vertex hits are `h`: a polygon whose vertices all hit one
    surface (object, material, plane, return-leg class) is lit whole; otherwise every run of
    vertices on one surface becomes a polygon of its own, closed by the two points where its
    edges leave that surface, found by bisection along the polygon's own chain of interactions.
    Lit polygons radiate (`kernels.polygon_fields`, exact for a phase linear on the
    triangles of its fan) and, below the last bounce, continue as the polygons of their vertex
    rays' reflections (and transmissions through a slab)."""
    tab, st = view.tab, view.settings
    tol = st.plane_tol_wavelengths * view.lam
    if not len(polys):
        return _Polys.empty()
    # split every polygon into runs of vertices on one surface
    runs = kern.polygon_runs(polys.nvert, h.valid, h.tri, h.p, h.nrm, h.ret, tab.obj, tab.mat, tol,
                             math.cos(math.radians(45.0)))
    r_poly, r_start, r_len, r_whole = runs
    if not len(r_poly):
        return _Polys.empty()
    n_r = len(r_poly)
    v = MAX_VERTICES
    g = np.zeros((n_r, v, 2))
    hp = np.zeros((n_r, v, 3))
    hl = np.zeros((n_r, v))
    hn = np.zeros((n_r, v, 3))
    hc = np.zeros((n_r, v))
    htri = np.zeros((n_r, v), np.int64)
    org = np.zeros((n_r, v, 3))
    dirs = np.zeros((n_r, v, 3))
    length = np.zeros((n_r, v))
    field = np.zeros((n_r, v, 3), complex)
    first = np.full((n_r, v, 3), np.nan)
    nvert = np.where(r_whole, polys.nvert[r_poly], np.minimum(r_len + 2, v))
    keep_run = r_whole | (r_len + 2 <= v)
    # the run's own vertices (after the entry point when it is cut)
    kq = np.nonzero(keep_run)[0]
    lens = r_len[kq]
    q_rep = np.repeat(kq, lens)
    j = np.arange(len(q_rep)) - np.repeat(np.cumsum(lens) - lens, lens)
    pi_rep = r_poly[q_rep]
    src_v = (r_start[q_rep] + j) % polys.nvert[pi_rep]
    dst = np.where(r_whole[q_rep], 0, 1) + j
    g[q_rep, dst], hp[q_rep, dst] = polys.g[pi_rep, src_v], h.p[pi_rep, src_v]
    hl[q_rep, dst] = polys.length[pi_rep, src_v] + h.t[pi_rep, src_v]
    hn[q_rep, dst], hc[q_rep, dst], htri[q_rep, dst] = h.nrm[pi_rep, src_v], h.cos[pi_rep, src_v], h.tri[pi_rep, src_v]
    org[q_rep, dst], dirs[q_rep, dst] = polys.org[pi_rep, src_v], polys.dirs[pi_rep, src_v]
    length[q_rep, dst] = polys.length[pi_rep, src_v]
    field[q_rep, dst], first[q_rep, dst] = polys.field[pi_rep, src_v], polys.first[pi_rep, src_v]
    cut = np.nonzero(keep_run & ~r_whole)[0]
    if len(cut):
        # the two edges where the run ends: (vertex before -> first of the run), (last -> vertex after)
        i = r_poly[cut]
        nv_i = polys.nvert[i]
        first_v = r_start[cut]
        last_v = (r_start[cut] + r_len[cut] - 1) % nv_i
        before = (first_v - 1) % nv_i
        after = (last_v + 1) % nv_i
        ga = np.stack([polys.g[i, first_v], polys.g[i, last_v]], axis=1)  # C 2 2: on the surface
        gb = np.stack([polys.g[i, before], polys.g[i, after]], axis=1)  # off it
        lead_p = h.p[i, first_v]
        lead_n = h.nrm[i, first_v]
        lead_tri = h.tri[i, first_v]
        best = _bisect(view, band, level, ga, gb, polys.code[i], b, lead_p, lead_n, lead_tri, tol)
        bg, bstate, bhit = best
        q_in, q_out = 0, (r_len[cut] + 1)
        rows = cut
        for side, pos in ((0, np.zeros(len(cut), np.int64)), (1, r_len[cut] + 1)):
            g[rows, pos] = bg[:, side]
            org[rows, pos], dirs[rows, pos], length[rows, pos] = bstate[0][:, side], bstate[1][:, side], bstate[2][:, side]
            field[rows, pos], first[rows, pos] = bstate[3][:, side], bstate[4][:, side]
            hp[rows, pos], hl[rows, pos], hn[rows, pos] = bhit[0][:, side], bhit[1][:, side], bhit[2][:, side]
            hc[rows, pos], htri[rows, pos] = bhit[3][:, side], bhit[4][:, side]
    sel = np.nonzero(keep_run)[0]
    if not len(sel):
        return _Polys.empty()
    g, hp, hl, hn, hc, htri = g[sel], hp[sel], hl[sel], hn[sel], hc[sel], htri[sel]
    org, dirs, length, field, first, nvert = org[sel], dirs[sel], length[sel], field[sel], first[sel], nvert[sel]
    pi = r_poly[sel]
    cell, code, src, nv = polys.cell[pi], polys.code[pi], polys.src[pi], polys.nv[pi]
    ret_lead = h.ret[pi, np.where(r_whole[sel], 0, r_start[sel])]
    # radiate: the polygon of hit points on the lead vertex's plane
    used = np.arange(v)[None, :] < nvert[:, None]
    frac = np.abs(_shoelace(g, nvert, cells[cell].astype(np.float64)))
    area = kern.polygon_areas(hp, nvert)
    ok = (frac > 0) & (area > 0)
    w = used.astype(np.float64)
    kin = (dirs * w[..., None]).sum(axis=1)
    kin /= np.maximum(np.linalg.norm(kin, axis=1, keepdims=True), 1e-300)
    jin = (field * w[..., None]).sum(axis=1) / nvert[:, None]
    nq = hn[:, 0]
    lead = htri[:, 0]
    a_full = np.where(ok, area / np.where(frac > 0, frac, 1.0), 0.0)
    cen_s, f_po, f_d, lin_c = kern.polygon_fields(
        hp, nvert, hl, a_full, kin, jin, nq, tab.mat[lead], tab.obj[lead], tab.local[lead], p_cell[cell], src, view.eye,
        tab.eps, tab.thickness, tab.rms, view.k, view.speckle_seed, 1.0 / st.speckle_cell_m, st.diffuse)
    _glass_back(view, ret_lead, cen_s, f_po, f_d)
    a_po, a_d = _amplitudes(view, cen_s, f_po, f_d, np.zeros(len(cen_s)))
    first_c = np.where((nv == 0)[:, None], cen_s,
                       np.nansum(np.where(used[..., None], first, 0.0), axis=1) / nvert[:, None])
    slab = _POPCOUNT[code] > 0
    em.add(cell[ok], b, first_c[ok], cen_s[ok], lin_c[ok], a_po[ok], a_d[ok], tab.obj[lead[ok]], tab.local[lead[ok]],
           nv[ok], omega[cell[ok]], slab[ok])
    if b == st.max_bounces:
        return _Polys.empty()
    # continue: the reflected polygon, and the transmitted one on a slab
    glass = tab.slab_tri[lead] & ok
    parent = np.concatenate([np.nonzero(ok)[0], np.nonzero(glass)[0]])
    branch = np.concatenate([np.zeros(int(ok.sum()), np.int64), np.ones(int(glass.sum()), np.int64)])
    if not len(parent):
        return _Polys.empty()
    nvp = nvert[parent]
    usedp = np.arange(v)[None, :] < nvp[:, None]
    rows, cols = np.nonzero(usedp)
    pr = parent[rows]
    flat = lambda x: x[pr, cols]
    br = branch[rows]
    o2, d2, l2, j2 = kern.spawn(np.arange(len(rows)), br, flat(org), flat(dirs), flat(length), flat(field), flat(hl) -
                                flat(length), flat(hp), flat(hn), flat(hc), flat(htri), tab.mat, tab.eps,
                                tab.thickness, tab.rms, view.k, st.offset_m)
    starts = (br == 0) & (nv[pr] == 0)
    f2 = np.where(starts[:, None], flat(hp), flat(first))
    shape = (len(parent), v)
    out = _Polys(cell[parent], (code[parent] << 1) | branch, src[parent].copy(), nv[parent] + (branch == 0), nvp,
                 g[parent], np.zeros(shape + (3,)), np.zeros(shape + (3,)), np.zeros(shape), np.zeros(shape + (3,), complex),
                 np.full(shape + (3,), np.nan))
    refl = branch == 0
    out.src[refl] = _reflect_points(out.src[refl], cen_s[parent][refl], nq[parent][refl])
    for arr, val in ((out.org, o2), (out.dirs, d2), (out.length, l2), (out.field, j2), (out.first, f2)):
        arr[rows, cols] = val
    strong = np.abs(out.field).max(axis=(1, 2)) >= _MIN_FIELD
    return _take_polys(out, np.nonzero(strong)[0])


def _concat_polys(a: _Polys, b: _Polys) -> _Polys:
    if not len(a):
        return b
    if not len(b):
        return a
    return _Polys(*(np.concatenate([getattr(a, f), getattr(b, f)]) for f in _POLY_FIELDS))


_POLY_FIELDS = ("cell", "code", "src", "nv", "nvert", "g", "org", "dirs", "length", "field", "first")


def _take_polys(p: _Polys, idx) -> _Polys:
    return _Polys(*(getattr(p, f)[idx] for f in _POLY_FIELDS))


def _shoelace(g: np.ndarray, nvert: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Signed area of polygons g [P, V, 2] (first nvert vertices) in grid units."""
    v = g.shape[1]
    idx = np.arange(v)
    nxt = np.where(idx[None, :] + 1 < nvert[:, None], idx[None, :] + 1, 0)
    used = idx[None, :] < nvert[:, None]
    x, y = g[..., 0] - origin[:, None, 0], g[..., 1] - origin[:, None, 1]
    xn, yn = np.take_along_axis(x, nxt, 1), np.take_along_axis(y, nxt, 1)
    return 0.5 * np.where(used, x * yn - xn * y, 0.0).sum(axis=1)


def _bisect(view, band, level, ga, gb, code, b, lead_p, lead_n, lead_tri, tol):
    """Where the segments ga -> gb [C, 2, 2] (grid coordinates; ga on the surface of the lead hit,
    gb off it) leave that surface at bounce b: bisection with rays traced along `code`. Returns the
    last grid point found on the surface [C, 2, 2], its ray's state (org, dirs, length, field, first)
    and its hit (point, incident length, normal, cos, triangle)."""
    c = len(ga)
    lo = np.zeros((c, 2))
    hi = np.ones((c, 2))
    code2 = np.repeat(code, 2)
    lp, ln, lt = np.repeat(lead_p, 2, axis=0), np.repeat(lead_n, 2, axis=0), np.repeat(lead_tri, 2)
    # the state and hit at the surface end start as those of ga (traced once)
    state, hit, on = _chain_hits(view, band, level, ga.reshape(-1, 2), code2, b, lp, ln, lt, tol)
    for _ in range(BISECTION_STEPS):
        mid = 0.5 * (lo + hi)
        ij = ga + (gb - ga) * mid[..., None]
        s2, h2, on2 = _chain_hits(view, band, level, ij.reshape(-1, 2), code2, b, lp, ln, lt, tol)
        on2 = on2.reshape(c, 2)
        lo = np.where(on2, mid, lo)
        hi = np.where(on2, hi, mid)
        upd = on2.ravel()
        state = tuple(np.where(upd.reshape((-1,) + (1,) * (x.ndim - 1)), y, x) for x, y in zip(state, s2))
        hit = tuple(np.where(upd.reshape((-1,) + (1,) * (x.ndim - 1)), y, x) for x, y in zip(hit, h2))
    g_best = ga + (gb - ga) * lo[..., None]
    shape = lambda x: x.reshape((c, 2) + x.shape[1:])
    return g_best, tuple(shape(x) for x in state), tuple(shape(x) for x in hit)


def _chain_hits(view, band, level, ij, code, b, lead_p, lead_n, lead_tri, tol):
    """Trace rays launched through the fractional grid points ij [N, 2] of `band` at `level` along
    the interaction codes `code` [N] to their bounce-b hits. Returns their state before that hit
    (origin, direction, length, field, first reflection point), the hit (point, incident length,
    normal, cos, triangle) and whether it lies on the surface of the lead hit (point lead_p,
    normal lead_n, triangle lead_tri)."""
    tab, st = view.tab, view.settings
    n = len(ij)
    dirs_s = band.directions(level, ij[:, 0], ij[:, 1])
    org = np.broadcast_to(view.eye, (n, 3)).copy()
    dirs = dirs_s @ view.rot.T
    length = np.zeros(n)
    field = (view.rig.antenna.polarization(dirs_s) @ view.rot.T).astype(np.complex128)
    first = np.full((n, 3), np.nan)
    alive = np.arange(n)
    s_org, s_dirs, s_len = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n)
    s_field, s_first = np.zeros((n, 3), complex), np.full((n, 3), np.nan)
    h_p, h_l, h_n, h_c, h_t = np.zeros((n, 3)), np.zeros(n), np.zeros((n, 3)), np.zeros(n), np.zeros(n, np.int64)
    on = np.zeros(n, bool)
    nrefl = np.zeros(n, np.int64)
    for i in range(1, b + 1):
        if not len(alive):
            break
        prim = _cast(view, org, dirs, view.max_len - length)
        v, th, hp, hn, hc = kern.hits(prim, org, dirs, tab.v0, tab.normals)
        tr = np.where(v, prim, 0)
        if i == b:
            lt = lead_tri[alive]
            same = (v & (tab.obj[tr] == tab.obj[lt]) & (tab.mat[tr] == tab.mat[lt])
                    & (np.einsum("ij,ij->i", hn, lead_n[alive]) > math.cos(math.radians(45.0)))
                    & (np.abs(np.einsum("ij,ij->i", hp - lead_p[alive], lead_n[alive])) <= tol))
            s_org[alive], s_dirs[alive], s_len[alive], s_field[alive], s_first[alive] = org, dirs, length, field, first
            h_p[alive], h_l[alive], h_n[alive], h_c[alive], h_t[alive] = hp, length + th, hn, hc, tr
            on[alive] = same
            break
        keep = np.nonzero(v)[0]
        branch = (code[alive[keep]] >> (b - 1 - i)) & 1
        starts = (branch == 0) & (nrefl[alive[keep]] == 0)
        first = np.where(starts[:, None], hp[keep], first[keep])
        nrefl[alive[keep]] += branch == 0
        alive = alive[keep]
        org, dirs, length, field = kern.spawn(keep, branch, org, dirs, length, field, th, hp, hn, hc, tr, tab.mat,
                                              tab.eps, tab.thickness, tab.rms, view.k, st.offset_m)
    return (s_org, s_dirs, s_len, s_field, s_first), (h_p, h_l, h_n, h_c, h_t), on


def _quads_to_polys(tubes, part, ridx, cells, org, dirs, length, field, first_hit) -> _Polys:
    """Finest-level tubes across a boundary as polygon tubes of their four corner rays."""
    v = MAX_VERTICES
    n = len(part)
    r4 = ridx[part]
    g = np.zeros((n, v, 2))
    g[:, :4] = cells[tubes.cell[part]][:, None, :] + _CORNERS[None]
    pad = lambda x: np.concatenate([x[r4], np.zeros((n, v - 4) + x.shape[1:], x.dtype)], axis=1)
    first = pad(first_hit)
    first[:, 4:] = np.nan
    return _Polys(tubes.cell[part], tubes.code[part], tubes.src[part], tubes.nv[part], np.full(n, 4, np.int64), g,
                  pad(org), pad(dirs), pad(length), pad(field), first)


def _quad_hits_as_poly(part, ridx, valid, t, p, nrm, cos, tri, ret) -> _PolyHits:
    v = MAX_VERTICES
    r4 = ridx[part]
    pad = lambda x, fill: np.concatenate([x[r4], np.full((len(part), v - 4) + x.shape[1:], fill, x.dtype)], axis=1)
    return _PolyHits(pad(valid, False), pad(t, 0.0), pad(p, 0.0), pad(nrm, 0.0), pad(cos, 0.0), pad(tri, 0),
                     pad(ret, kern.RET_BLOCKED))


#: objects smaller than this radius are looked for: tubes wider than a quarter of it that may see
#: one are split before tracing (a corner reflector smaller than a tube falls between its corners)
SMALL_OBJECT_M = 0.5
#: ... down to a quarter of its angular radius, at most this many levels
SMALL_OBJECT_LEVELS = 6


def _small_objects(view: _View) -> np.ndarray:
    """[K, 5] (sensor-frame unit direction, angular radius, radius) of the scene's small objects."""
    rows = []
    for o in view.scene.objects:
        tri = o.world_triangles().reshape(-1, 3)
        lo, hi = tri.min(axis=0), tri.max(axis=0)
        centre, radius = 0.5 * (lo + hi), 0.5 * float(np.linalg.norm(hi - lo))
        dist = float(np.linalg.norm(centre - view.eye))
        if radius >= SMALL_OBJECT_M or dist <= radius:
            continue
        d = (centre - view.eye) @ view.rot / dist
        rows.append([*d, math.asin(radius / dist), radius / dist])
    return np.array(rows).reshape(-1, 5)


def _too_coarse(band: Band, level: int, cells: np.ndarray, small: np.ndarray) -> np.ndarray | None:
    """Cells that may see a small object and are wider (in angle) than a quarter of its angular
    radius."""
    if not len(small) or not len(cells):
        return None
    cell = max(band.d_az, band.d_el) / (1 << level)
    centre = band.directions(level, cells[:, 0] + 0.5, cells[:, 1] + 0.5)
    out = np.zeros(len(cells), bool)
    for d0, d1, d2, ang, rel in small:
        if cell <= 0.25 * rel:
            continue
        near = centre @ np.array([d0, d1, d2]) >= math.cos(ang + cell)
        out |= near
    return out


def _children(cells: np.ndarray) -> np.ndarray:
    """The four sub-cells of each cell [C, 2] at the next level."""
    return (2 * cells[:, None, :] + _CORNERS[None]).reshape(-1, 2)


# ---------------------------------------------------------------------------------------------
def trace_paths(scene: Scene, rig: Rig, sensor_to_world: np.ndarray, settings: TraceSettings | None = None,
                backend: "str | RayCaster | None" = None) -> PathSet:
    """Every return the radar at `sensor_to_world` [4, 4] sees in `scene`, in its sensor frame.

    `backend`: a ray caster built for this scene (reuse it across views), a backend name, or None
    (Embree).
    """
    settings = settings or TraceSettings()
    caster = resolve_caster(scene, backend)
    pose = np.asarray(sensor_to_world, float)
    if pose.shape != (4, 4):
        raise RimrError(f"sensor_to_world must be 4x4, got {pose.shape}")
    freq = sweep_centre_frequency_hz(rig)
    lam = SPEED_OF_LIGHT_M_PER_S / freq
    noise_w = rig.receiver.noise_power_w(rig.chirp.sample_rate_hz)
    floor_w = noise_w * 10.0 ** (EARLY_FLOOR_DB / 10.0)
    view = _View(caster, _tables(scene, freq), settings, rig, np.ascontiguousarray(pose[:3, 3]),
                 np.ascontiguousarray(pose[:3, :3]), invert_pose(pose), 2.0 * math.pi / lam, lam,
                 2.0 * (settings.max_range_m or rig.chirp.max_range_m), math.sqrt(floor_w),
                 10.0 ** (rig.antenna.tx_gain_dbi / 10.0), 10.0 ** (rig.antenna.rx_gain_dbi / 10.0),
                 np.uint64(scene.speckle_seed & 0xFFFFFFFFFFFFFFFF), default_threads(), scene)
    parts = []
    small = _small_objects(view)
    for band in fan_bands(settings):
        cells = band.cells()
        for level in range(max(settings.refine_levels, SMALL_OBJECT_LEVELS) + 1):
            forced = _too_coarse(band, level, cells, small) if level < SMALL_OBJECT_LEVELS else None
            if forced is not None and forced.any():
                ahead, cells = cells[forced], cells[~forced]
            else:
                ahead = cells[:0]
            if level > settings.refine_levels:  # only cells split for small objects get this far
                paths, refine = _trace_level(view, band, level, cells) if len(cells) else (PathSet.empty(), cells)
                refine = cells[:0]
            else:
                paths, refine = _trace_level(view, band, level, cells)
            parts.append(paths)
            cells = np.concatenate([ahead, refine])
            if not len(cells):
                break
            cells = _children(cells)
    if settings.edges:
        parts.append(edge_paths(view, _cast))
    paths = compact(PathSet.concat(parts), lam)
    if settings.prune_db is not None:
        paths = prune(paths, noise_w * 10.0 ** (settings.prune_db / 10.0))
    rot = view.rot  # world -> sensor of a direction: v @ rot
    paths = PathSet(paths.first_m @ rot, paths.last_m @ rot, paths.interior_m, paths.amplitude, paths.object_id,
                    paths.triangle_id, paths.bounces, paths.kind)
    log.debug("traced %d paths", len(paths))
    return paths
