"""Procedural cars with real-vehicle proportions, as named parts for ray tracing.

A car is a body lofted through rounded cross-sections (one every ~14 cm along its length, closed by flat
end caps), four revolved wheels sitting in wheel arches, glass sheets lying 4 mm proud of the body
(windscreen, side windows, rear window) framed by rubber seals, window openings cut in the body under
the glass, a dashboard and seats in the cabin and, optionally, two door mirrors. Every dimension is
drawn from a per-type range taken from production cars of that class (`CAR_TYPES`), so
`make_car(type, seed)` is deterministic and realistic.

Car frame: x forward (the front bumper at x = +length/2), y to the left, z up, centred in x and y, the
wheels standing on z = 0. Part names: "body", "glass_front", "glass_rear", "glass_side_l", "glass_side_r",
"window_seals", "wheel_fl", "wheel_fr", "wheel_rl", "wheel_rr", "mirror_l", "mirror_r",
"interior_dashboard", "interior_seats"; materials map by name prefix (`PART_MATERIALS`, longest prefix
wins, everything else is `DEFAULT_MATERIAL`). Parts named "interior*" are radar scene only, never
ground truth.
"""
from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, fields

import numpy as np
import trimesh
from scipy.interpolate import PchipInterpolator

from ..errors import RimrError
from .loft import fillet_polyline, loft, mirror_ring, resample_between, revolve_y, sheet, sheet_skirt

log = logging.getLogger(__name__)

#: radar material of every part not matched by `PART_MATERIALS`
DEFAULT_MATERIAL = "metal"
#: part-name prefix -> radar material (the sidecar's `materials` table)
PART_MATERIALS = {"glass": "glass", "wheel": "rubber", "window_seals": "rubber", "interior_seats": "upholstery",
                  "interior_dashboard": "plastic"}

#: glass sheets stand this far off the body surface [m]
GLASS_OFFSET_M = 0.004
#: the rubber seal round each sheet reaches this far below the smooth body surface, past the facets [m]
SEAL_DEPTH_M = 0.008
#: ... and flares out by this at its foot, past the window opening (which may reach `EDGE_SLACK_M`
#: beyond the glass edge) [m]
SEAL_FLARE_M = 0.004
#: distance between body cross-sections away from the ends and the arches [m]
STATION_SPACING_M = 0.14
#: sides of the wheel polygon
WHEEL_SEGMENTS = 20

_R = tuple[float, float]


@dataclass(frozen=True)
class TypeRanges:
    """Ranges (lo, hi) drawn uniformly for one car type. Heights named *_frac are fractions of the
    roof height; angles are from the horizontal [deg]; lengths [m]."""

    length_m: _R
    width_m: _R            #: body, without mirrors
    height_m: _R           #: ground to roof
    wheelbase_m: _R
    clearance_m: _R        #: ground to the underbody between the axles
    wheel_radius_m: _R
    tyre_width_m: _R
    front_overhang_frac: _R  #: front overhang / (length - wheelbase)
    hood_length_m: _R      #: front bumper to windscreen base
    windscreen_deg: _R
    backlight_deg: _R      #: rear window (cab back wall of a pickup)
    deck_length_m: _R      #: rear window base to rear end (trunk; pickup: bed and tailgate)
    belt_front_frac: _R    #: window sill at the windscreen base
    belt_rear_frac: _R     #: window sill at the rear (pickup: bed rails)
    hood_front_frac: _R    #: hood leading edge
    deck_frac: _R          #: rear window base (trunk lid, tailgate window sill)
    tumblehome_deg: _R     #: inward lean of the side windows from vertical
    doors: int = 4         #: 2: one side window per side; 4: a B-pillar splits it
    open_bed: bool = False


#: per-type ranges, from production cars of each class (e.g. sedan: Camry, Accord, 3 series, A4;
#: hatchback: Golf, Focus, Civic 5d; suv: RAV4, CR-V, X3; pickup: Hilux, Ranger, F-150 crew cab;
#: van: Transit Custom, Vito, Sienna; coupe: 4 series, C-class coupe; wagon: Passat, A4 Avant, V60;
#: sports: 911, Cayman, Supra)
CAR_TYPES: dict[str, TypeRanges] = {
    "sedan": TypeRanges((4.60, 4.90), (1.78, 1.86), (1.40, 1.50), (2.70, 2.90), (0.13, 0.16),
                        (0.31, 0.34), (0.215, 0.245), (0.52, 0.58), (1.10, 1.28), (26, 30), (24, 30),
                        (0.85, 1.05), (0.63, 0.67), (0.67, 0.70), (0.51, 0.55), (0.69, 0.72), (18, 24)),
    "hatchback": TypeRanges((4.00, 4.35), (1.72, 1.80), (1.42, 1.50), (2.50, 2.65), (0.13, 0.16),
                            (0.30, 0.33), (0.195, 0.225), (0.56, 0.62), (0.95, 1.10), (27, 32), (50, 62),
                            (0.10, 0.16), (0.62, 0.66), (0.68, 0.71), (0.50, 0.55), (0.68, 0.71), (18, 24)),
    "suv": TypeRanges((4.60, 4.90), (1.86, 1.95), (1.65, 1.78), (2.70, 2.90), (0.19, 0.22),
                      (0.36, 0.39), (0.235, 0.265), (0.50, 0.56), (1.15, 1.30), (30, 35), (60, 72),
                      (0.12, 0.18), (0.59, 0.63), (0.61, 0.65), (0.53, 0.58), (0.61, 0.65), (14, 20)),
    "pickup": TypeRanges((5.30, 5.90), (1.85, 2.03), (1.80, 1.98), (3.10, 3.70), (0.22, 0.28),
                         (0.38, 0.42), (0.255, 0.285), (0.40, 0.48), (1.35, 1.60), (32, 38), (80, 86),
                         (1.55, 1.95), (0.60, 0.64), (0.63, 0.67), (0.56, 0.62), (0.63, 0.67), (12, 18),
                         open_bed=True),
    "van": TypeRanges((5.00, 5.40), (1.95, 2.05), (1.90, 2.10), (3.00, 3.40), (0.16, 0.19),
                      (0.33, 0.36), (0.205, 0.235), (0.46, 0.54), (0.75, 0.95), (35, 42), (80, 86),
                      (0.06, 0.10), (0.52, 0.56), (0.52, 0.56), (0.48, 0.54), (0.52, 0.56), (6, 10)),
    "coupe": TypeRanges((4.50, 4.80), (1.80, 1.88), (1.33, 1.42), (2.70, 2.85), (0.12, 0.14),
                        (0.32, 0.34), (0.225, 0.255), (0.50, 0.56), (1.25, 1.45), (23, 27), (18, 24),
                        (0.55, 0.75), (0.64, 0.68), (0.68, 0.71), (0.49, 0.54), (0.69, 0.72), (20, 26),
                        doors=2),
    "wagon": TypeRanges((4.70, 4.95), (1.80, 1.87), (1.45, 1.52), (2.75, 2.90), (0.13, 0.16),
                        (0.31, 0.34), (0.215, 0.245), (0.52, 0.58), (1.10, 1.25), (26, 30), (58, 70),
                        (0.12, 0.18), (0.63, 0.66), (0.66, 0.69), (0.50, 0.55), (0.66, 0.69), (18, 23)),
    "sports": TypeRanges((4.30, 4.55), (1.85, 1.95), (1.18, 1.28), (2.40, 2.60), (0.10, 0.12),
                         (0.33, 0.35), (0.245, 0.295), (0.45, 0.52), (1.25, 1.45), (21, 25), (15, 20),
                         (0.35, 0.55), (0.66, 0.70), (0.70, 0.73), (0.46, 0.52), (0.72, 0.76), (22, 28),
                         doors=2),
}

#: body colours for previews (RGBA 0..255); radar materials come from the part names
_PAINT = ((168, 20, 24), (28, 52, 120), (200, 200, 205), (30, 30, 32), (235, 235, 230), (60, 90, 60),
          (120, 120, 128), (190, 120, 20))


@dataclass(frozen=True)
class CarSpec:
    """One car's drawn dimensions (see `TypeRanges` for their meaning); SI units."""

    car_type: str
    length_m: float
    width_m: float
    height_m: float
    wheelbase_m: float
    clearance_m: float
    wheel_radius_m: float
    tyre_width_m: float
    front_overhang_frac: float
    hood_length_m: float
    windscreen_deg: float
    backlight_deg: float
    deck_length_m: float
    belt_front_frac: float
    belt_rear_frac: float
    hood_front_frac: float
    deck_frac: float
    tumblehome_deg: float
    roof_crown_m: float = 0.04
    wheel_inset_m: float = 0.02       #: tyre outer face inside the body side
    arch_gap_m: float = 0.04          #: tyre to wheel-arch clearance
    paint: tuple[int, int, int] = (200, 200, 205)
    mirrors: bool = True

    @property
    def front_overhang_m(self) -> float:
        return self.front_overhang_frac * (self.length_m - self.wheelbase_m)

    @property
    def axle_x_m(self) -> tuple[float, float]:
        """(front, rear) axle x in the car frame."""
        xf = self.length_m / 2 - self.front_overhang_m
        return xf, xf - self.wheelbase_m

    @property
    def track_half_m(self) -> float:
        """|y| of the wheel centres."""
        return self.width_m / 2 - self.wheel_inset_m - self.tyre_width_m / 2

    @property
    def ranges(self) -> TypeRanges:
        return CAR_TYPES[self.car_type]


def car_types() -> list[str]:
    return list(CAR_TYPES)


def _check_type(car_type: str) -> TypeRanges:
    if car_type not in CAR_TYPES:
        raise RimrError(f"unknown car type {car_type!r} (known: {', '.join(CAR_TYPES)})")
    return CAR_TYPES[car_type]


def _roof_ends(s: CarSpec) -> tuple[float, float]:
    """Distances behind the front bumper of the windscreen top and of the rear window top [m]."""
    d_roof_f = s.hood_length_m + (s.height_m * (1 - s.belt_front_frac) - s.roof_crown_m) / np.tan(
        np.radians(s.windscreen_deg))
    d_roof_r = s.length_m - s.deck_length_m - (s.height_m * (1 - s.deck_frac) - s.roof_crown_m) / np.tan(
        np.radians(s.backlight_deg))
    return float(d_roof_f), float(d_roof_r)


#: the least roof between the windscreen and the rear window [m]
MIN_ROOF_M = 0.45


def sample_spec(car_type: str, rng: np.random.Generator, *, mirrors: bool = True) -> CarSpec:
    """Draw one car of `car_type` from its ranges (uniform, in the field order of `TypeRanges`),
    drawing again where hood, windscreen, rear window and deck leave less than `MIN_ROOF_M` of roof."""
    ranges = _check_type(car_type)
    for _ in range(100):
        values = {}
        for f in fields(TypeRanges):
            r = getattr(ranges, f.name)
            if isinstance(r, tuple):
                values[f.name] = round(float(rng.uniform(*r)), 4)
        values["roof_crown_m"] = round(float(rng.uniform(0.03, 0.05)), 4)
        values["wheel_inset_m"] = round(float(rng.uniform(0.01, 0.03)), 4)
        paint = _PAINT[int(rng.integers(len(_PAINT)))]
        spec = CarSpec(car_type, **values, paint=paint, mirrors=mirrors)
        if np.subtract(*_roof_ends(spec)[::-1]) >= MIN_ROOF_M:
            return spec
    raise RimrError(f"{car_type}: no draw in 100 left a roof of {MIN_ROOF_M} m; check CAR_TYPES")


# -- longitudinal profiles ---------------------------------------------------------------------
def _round_end(e: np.ndarray, radius: float) -> np.ndarray:
    """Quarter-circle ramp: 0 at an end (e = 0), 1 from e = radius on."""
    u = np.clip(e / radius, 0.0, 1.0)
    return np.sqrt(1.0 - (1.0 - u) ** 2)


def _corner_max_y(p0: np.ndarray, p1: np.ndarray, p2: np.ndarray, r: float) -> float:
    """Largest y of the 3-point fillet samples (tangent points and Bezier midpoint) at corner p1, as
    `fillet_polyline` places them."""
    la, lb = float(np.hypot(*(p1 - p0))), float(np.hypot(*(p2 - p1)))
    r = min(r, 0.45 * la, 0.45 * lb)
    y1 = p1[0] - r * (p1[0] - p0[0]) / la
    y2 = p1[0] + r * (p2[0] - p1[0]) / lb
    return max(y1, y2, 0.25 * y1 + 0.5 * p1[0] + 0.25 * y2)


class _Profiles:
    """Heights and widths along the car as functions of d, the distance behind the front bumper."""

    def __init__(self, s: CarSpec) -> None:
        L, H = s.length_m, s.height_m
        self.s, self.L, self.open_bed = s, L, s.ranges.open_bed
        self.fo, self.ro = s.front_overhang_m, L - s.wheelbase_m - s.front_overhang_m
        self.d_axles = (self.fo, self.fo + s.wheelbase_m)
        self.arch_r = s.wheel_radius_m + s.arch_gap_m
        belt_c, belt_r = s.belt_front_frac * H, s.belt_rear_frac * H
        hood_f, deck_h = s.hood_front_frac * H, s.deck_frac * H
        self.d_cowl, self.d_deck = s.hood_length_m, L - s.deck_length_m
        self.d_roof_f, self.d_roof_r = _roof_ends(s)
        if self.d_roof_r - self.d_roof_f < 0.3:
            raise RimrError(f"{s.car_type}: roof shorter than 0.3 m ({self.d_roof_r - self.d_roof_f:.2f}); "
                            "hood, windscreen and deck do not fit the length")
        nose = min(0.15, 0.12 * self.d_cowl)
        self.top = PchipInterpolator(
            [0.0, nose, self.d_cowl, self.d_roof_f, self.d_roof_r, self.d_deck, L],
            [hood_f - 0.08, hood_f, belt_c + 0.02, H, H - 0.015, deck_h, deck_h - 0.04])
        self.belt = PchipInterpolator([0.0, self.d_cowl, L], [hood_f - 0.05, belt_c, belt_r])
        clr = s.clearance_m
        self.bottom = PchipInterpolator(
            [0.0, 0.6 * self.fo, self.fo + 0.4, L - self.ro - 0.3, L - 0.5 * self.ro, L],
            [clr + 0.16, clr + 0.03, clr, clr, clr + 0.06, clr + 0.20])
        self.rail, self.tailgate_d = deck_h, L - 0.05
        arch_top = 2 * s.wheel_radius_m + s.arch_gap_m
        self.bed_floor = max(deck_h - 0.50, arch_top + 0.04)
        self.r_plan = (min(0.40, self.fo - self.arch_r - 0.05), min(0.30, self.ro - self.arch_r - 0.05))
        self.half_w, self.w_in = s.width_m / 2, s.track_half_m - s.tyre_width_m / 2 - 0.04
        self.tan_tumble = np.tan(np.radians(s.tumblehome_deg))

    def arch(self, d: float) -> float:
        """Height of the wheel-arch opening at d (0 outside the arches)."""
        z = 0.0
        for da in self.d_axles:
            dx = d - da
            if abs(dx) < self.arch_r:
                z = max(z, self.s.wheel_radius_m + np.sqrt(self.arch_r ** 2 - dx ** 2))
        return z

    def belt_at(self, d: float) -> float:
        z = float(self.belt(d))
        arch_top = 2 * self.s.wheel_radius_m + self.s.arch_gap_m + 0.07  # fenders clear the arches
        for da in self.d_axles:
            z = max(z, arch_top - 0.4 * max(0.0, abs(d - da) - 0.8 * self.arch_r))
        return z

    def edge_at(self, d: float) -> tuple[float, float]:
        """(belt z, roof/hood edge z) with the end rounding applied."""
        v = min(_round_end(np.float64(d), 0.12), _round_end(np.float64(self.L - d), 0.10))
        drop = 0.05 * (1.0 - v)
        zb = self.belt_at(d)
        ze = max(float(self.top(d)) - self.s.roof_crown_m, zb + 0.02)
        return zb - drop, ze - drop

    def in_bed(self, d: float) -> bool:
        return self.open_bed and self.d_deck < d < self.tailgate_d

    def section(self, d: float) -> tuple[np.ndarray, np.ndarray]:
        """Control polygon [10, 2] (y >= 0 half, bottom centre to top centre) and corner sizes [10]."""
        s = self.s
        plan = min(_round_end(np.float64(d), self.r_plan[0]), _round_end(np.float64(self.L - d), self.r_plan[1]))
        w = self.half_w * (0.86 + 0.14 * plan)
        z_b = float(self.bottom(d)) + 0.04 * (1.0 - min(_round_end(np.float64(d), 0.1),
                                                         _round_end(np.float64(self.L - d), 0.1)))
        z_low = max(z_b, self.arch(d))
        z_belt, z_edge = self.edge_at(d)
        z_belt = max(z_belt, z_low + 0.10)
        z_edge = max(z_edge, z_belt + 0.02)
        tuck = 0.04
        w_in = min(self.w_in, w - tuck - 0.06)
        z_mid = z_low + 0.55 * (z_belt - z_low)
        if self.in_bed(d):
            rail = max(self.rail, z_belt + 0.04)
            wall = w - 0.06
            top = [(w - 0.03, rail), (wall, rail), (wall, self.bed_floor), (0.0, self.bed_floor)]
            top_r = [0.02, 0.01, 0.02]
        else:
            crown = s.roof_crown_m if z_edge - z_belt > 0.1 else 0.02
            w_roof = w - 0.01 - max(0.04, (z_edge - z_belt) * self.tan_tumble)
            top = [(w_roof, z_edge), (0.62 * w_roof, z_edge + 0.62 * crown),
                   (0.3 * w_roof, z_edge + 0.91 * crown), (0.0, z_edge + crown)]
            top_r = [0.08, 0.15, 0.12]
        ctrl = np.array([(0.0, z_b), (w_in, z_b), (w_in + 0.02, z_low), (w - tuck, z_low), (w, z_mid),
                         (w - 0.01, z_belt)] + top)
        radii = np.array([0.0, 0.01, 0.01, 0.06, 0.15, 0.06] + top_r + [0.0])
        for _ in range(4):  # the fillet cuts the widest corner: push it out until the body is w wide
            ctrl[4, 0] += w - _corner_max_y(ctrl[3], ctrl[4], ctrl[5], radii[4])
        return ctrl, radii


#: points per corner (both tangent points included) and interior points per straight piece of the
#: 10-point section polygon of `_Profiles.section`
_CORNER_PTS = np.array([0, 2, 2, 3, 3, 3, 4, 2, 2, 0])
_LINE_PTS = np.array([0, 0, 0, 1, 1, 6, 1, 0, 1])


def _fillet(ctrl: np.ndarray, radii: np.ndarray, scale: int = 1) -> np.ndarray:
    return fillet_polyline(ctrl, radii, _CORNER_PTS, _LINE_PTS, scale)


def _glass(p: _Profiles, ds: np.ndarray, kind: str, n_u: int) -> np.ndarray:
    """[len(ds), n_u (side) or 2 n_u - 1 (top), 3] glass grid on the smooth body surface at stations
    ds. kind: 'top' (across the roof line, full width) or 'side' (left side, sill to roof edge)."""
    rows = []
    for d in ds:
        ctrl, radii = p.section(d)
        half = _fillet(ctrl, radii, scale=6)
        i5 = np.searchsorted(half[:, 1], ctrl[4, 1])  # from the widest point upward
        part = half[i5:]
        z_belt, z_edge = ctrl[5, 1], ctrl[6, 1]
        if kind == "side":  # on the straight side piece, clear of the sill and roof-edge fillets
            seg5, seg6 = np.linalg.norm(ctrl[6] - ctrl[5]), np.linalg.norm(ctrl[7] - ctrl[6])
            r5 = min(radii[5], 0.45 * seg5, 0.45 * np.linalg.norm(ctrl[5] - ctrl[4]))
            r6 = min(radii[6], 0.45 * seg5, 0.45 * seg6)
            dz = (z_edge - z_belt) / seg5
            z0, z1 = max(z_belt + 0.05, z_belt + r5 * dz + 0.005), min(z_edge - 0.035, z_edge - r6 * dz - 0.01)
            yz = resample_between(part, np.maximum.accumulate(part[:, 1]), z0, z1, n_u)
            rows.append(np.column_stack([np.full(n_u, p.L / 2 - d), yz]))
        else:
            y_max = ctrl[6, 0] - 0.08  # A/C pillars
            key = -np.minimum.accumulate(part[:, 0])
            yz = resample_between(part, key, -y_max, 0.0, n_u)
            full = np.concatenate([yz * [-1.0, 1.0], yz[-2::-1]])  # -y_max .. 0 .. y_max
            rows.append(np.column_stack([np.full(len(full), p.L / 2 - d), full]))
    return np.stack(rows)


def _wheel(radius: float, width: float) -> trimesh.Trimesh:
    """Tyre with rounded shoulders and a recessed rim, axis y, outer face at +y, centred at 0."""
    w, sh, rim = width / 2, 0.035, radius - 0.11
    prof = np.array([(0.0, w - 0.03), (0.35 * rim, w - 0.03), (rim, w - 0.01), (rim + 0.012, w),
                     (radius - sh, w), (radius - 0.3 * sh, w - 0.3 * sh), (radius, w - sh),
                     (radius, -w + sh), (radius - 0.3 * sh, -w + 0.3 * sh), (radius - sh, -w),
                     (rim, -w), (0.0, -w + 0.02)])
    return revolve_y(prof, WHEEL_SEGMENTS)


def _stations(p: _Profiles, extra: list[float]) -> np.ndarray:
    """Cross-section positions d [N]: even spacing, refined at the rounded ends and the arches, with
    pairs 2 mm apart where the outline steps (arch edges, pickup cab back, tailgate), plus `extra`."""
    L = p.L
    ramp = 1 - np.cos(np.linspace(0, np.pi / 2, 4)[1:-1])
    keys = [0.0, L, *(0.12 * ramp), *(L - 0.10 * ramp), p.d_cowl, p.d_roof_f, p.d_roof_r, *extra]
    for da in p.d_axles:
        keys += [da + sg * (p.arch_r + e) for sg in (-1, 1) for e in (-0.001, 0.001)]
        keys += list(da + p.arch_r * 0.93 * np.sin(np.linspace(-np.pi / 2, np.pi / 2, 7)[1:-1]))
    if p.open_bed:
        keys += [p.d_deck - 0.001, p.d_deck + 0.001, p.tailgate_d - 0.001, p.tailgate_d + 0.001]
    else:
        keys.append(p.d_deck)
    keys = np.array(keys)
    even = np.linspace(0, L, int(round(L / STATION_SPACING_M)) + 1)
    far = np.min(np.abs(even[:, None] - keys[None, :]), axis=1) > 0.04
    return np.unique(np.round(np.concatenate([keys, even[far]]), 6))


def _glass_spans(p: _Profiles) -> dict[str, list[tuple[float, float]]]:
    """d intervals of the windows: windscreen, left side window(s) where the greenhouse is tall
    (a B-pillar on four doors, a C-pillar on sedans), rear window."""
    d = np.linspace(p.d_cowl, p.d_deck, 120)
    g = np.array([np.subtract(*p.edge_at(x)[::-1]) for x in d])
    d_a, d_c = d[g > 0.5 * g.max()][[0, -1]] + [0.06, -0.10 if p.s.ranges.doors == 4 else -0.06]
    if p.s.car_type in ("sedan", "coupe", "sports"):
        d_c = min(d_c, p.d_roof_r + 0.25 * (p.d_deck - p.d_roof_r))
    if p.s.ranges.doors == 4:
        mid = d_a + 0.48 * (d_c - d_a)
        side = [(d_a, mid - 0.05), (mid + 0.05, d_c)]
    else:
        side = [(d_a, d_c)]

    def at_height(d0: float, d1: float, z: float) -> float:  # the roof line is monotone in between
        dd = np.linspace(d0, d1, 400)
        zz = p.top(dd)
        return float(np.interp(z, zz, dd) if zz[-1] > zz[0] else np.interp(z, zz[::-1], dd[::-1]))

    def tall(d0: float, d1: float) -> np.ndarray:  # where the glass rises 6 cm clear of the sill crease
        dd = np.linspace(d0, d1, 120)
        return dd[np.array([np.subtract(*p.edge_at(x)[::-1]) for x in dd]) > 0.06]

    s = p.s
    z_hi = s.height_m - s.roof_crown_m - 0.05
    front = (max(at_height(p.d_cowl, p.d_roof_f, s.belt_front_frac * s.height_m + 0.07),
                 tall(p.d_cowl, p.d_roof_f)[0]), at_height(p.d_cowl, p.d_roof_f, z_hi))
    rear = (at_height(p.d_roof_r, p.d_deck, z_hi),
            min(at_height(p.d_roof_r, p.d_deck, s.deck_frac * s.height_m + 0.05), tall(p.d_roof_r, p.d_deck)[-1]))
    spans = {"glass_front": [front], "glass_side_l": side, "glass_rear": [rear]}
    return {k: [(round(float(a), 6), round(float(b), 6)) for a, b in v] for k, v in spans.items()}


def _mirror(p: _Profiles, side: int, d: float) -> trimesh.Trimesh:
    """Door mirror head at d, just above the sill, its inner face 1 cm into the body side."""
    ctrl, radii = p.section(d)
    half = _fillet(ctrl, radii, scale=6)
    z = ctrl[5, 1] + 0.07
    i = np.searchsorted(half[:, 1], z)
    y0 = half[i, 0] - 0.01
    size = np.array([0.10, 0.19, 0.12])
    box = trimesh.creation.box(size)
    box.apply_translation([p.L / 2 - d, side * (y0 + size[1] / 2), z])
    return trimesh.Trimesh(box.vertices, box.faces, process=False)


def _visual(mesh: trimesh.Trimesh, name: str, rgba) -> trimesh.Trimesh:
    mat = trimesh.visual.material.PBRMaterial(name=name, baseColorFactor=list(rgba),
                                              metallicFactor=0.5, roughnessFactor=0.5)
    mesh.visual = trimesh.visual.TextureVisuals(material=mat)
    return mesh


def _spaced(d: np.ndarray, min_gap_m: float) -> np.ndarray:
    """Stations d [N] thinned to at least `min_gap_m` apart, both ends kept (glass normals come from
    neighbouring rows; rows a millimetre apart, as at the arch edges, would fold the sheet)."""
    keep = [d[0]]
    for x in d[1:-1]:
        if x - keep[-1] >= min_gap_m and d[-1] - x >= min_gap_m:
            keep.append(x)
    return np.array(keep + [d[-1]])


#: slack of `_ray_hits_within` round each triangle [m]: a body vertex exactly below a glass edge (the
#: sheets end on body stations) counts as under the glass whichever way rounding falls
EDGE_SLACK_M = 0.0015


def _ray_hits_within(origins: np.ndarray, dirs: np.ndarray, mesh: trimesh.Trimesh, max_t: float) -> np.ndarray:
    """[N] bool: the ray origins[i] + t dirs[i] meets a triangle of `mesh`, grown by `EDGE_SLACK_M`
    in its plane, for some 0 <= t <= max_t (Moller-Trumbore in float64, every ray against every
    triangle)."""
    tri = mesh.triangles
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    twice_area = np.linalg.norm(np.cross(e1, e2), axis=1)
    # barycentric slack per edge: EDGE_SLACK_M over the height onto that edge
    tol_u, tol_v, tol_w = (EDGE_SLACK_M * np.linalg.norm(e, axis=1) / twice_area for e in (e2, e1, e2 - e1))
    pv = np.cross(dirs[:, None, :], e2[None])
    det = np.einsum("tk,ntk->nt", e1, pv)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    tv = origins[:, None, :] - tri[None, :, 0]
    u = np.einsum("ntk,ntk->nt", tv, pv) * inv
    qv = np.cross(tv, e1[None])
    v = np.einsum("nk,ntk->nt", dirs, qv) * inv
    t = np.einsum("tk,ntk->nt", e2, qv) * inv
    hit = ok & (u >= -tol_u) & (v >= -tol_v) & (1 - u - v >= -tol_w) & (t >= 0) & (t <= max_t)
    return hit.any(axis=1)


#: a body vertex whose outward normal meets glass within this distance lies under the glass [m]
UNDER_GLASS_M = 0.012


def _under_glass(points: np.ndarray, normals: np.ndarray, glass: list[trimesh.Trimesh]) -> np.ndarray:
    """[N] bool: the outward normal at each body point meets a glass sheet within `UNDER_GLASS_M`."""
    under = np.zeros(len(points), bool)
    for g in glass:
        lo, hi = g.bounds[0] - UNDER_GLASS_M, g.bounds[1] + UNDER_GLASS_M
        near = np.flatnonzero(np.all((points >= lo) & (points <= hi), axis=1))
        under[near] |= _ray_hits_within(points[near], normals[near], g, UNDER_GLASS_M)
    return under


def _cut_windows(body: trimesh.Trimesh, glass: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    """The body with its faces under the glass removed, so that the windows open into the cabin.

    A face goes when its corners, its edge midpoints and its centre all lie under a sheet: the
    corners alone would also take a pillar spanned by one row of faces between two sheets. The rim
    faces stay, reaching under the glass edges, so no gap opens beside the glass."""
    cand = np.flatnonzero(_under_glass(body.vertices, body.vertex_normals, glass)[body.faces].all(axis=1))
    tri = body.triangles[cand]
    probes = np.concatenate([tri.mean(axis=1), 0.5 * (tri + np.roll(tri, -1, axis=1)).reshape(-1, 3)])
    nrm = np.concatenate([body.face_normals[cand], np.repeat(body.face_normals[cand], 3, axis=0)])
    inside = _under_glass(probes, nrm, glass)
    gone = inside[:len(cand)] & inside[len(cand):].reshape(-1, 3).all(axis=1)
    keep = np.ones(len(body.faces), bool)
    keep[cand[gone]] = False
    return trimesh.Trimesh(body.vertices, body.faces[keep], process=False)


def _box(lo, hi) -> trimesh.Trimesh:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    b = trimesh.creation.box(hi - lo)
    b.apply_translation((lo + hi) / 2)
    return trimesh.Trimesh(b.vertices, b.faces, process=False)


def _interior(p: _Profiles) -> dict[str, trimesh.Trimesh]:
    """Dashboard and seats as closed boxes inside the cabin: the dashboard below the windscreen, two
    front seats, and a rear bench where the cabin is long enough for one (car frame, x = L/2 - d)."""
    s, x = p.s, (lambda d: p.L / 2 - d)
    floor = s.clearance_m + 0.12
    w_cab = p.w_in - 0.05                          # half width clear of the wheel arches and the sides
    roof = lambda d: float(p.top(d)) - 0.10        # headroom under the roof skin
    d_dash = p.d_cowl + 0.03
    dash = _box([x(d_dash + 0.32), -w_cab, floor + 0.40], [x(d_dash), w_cab, p.edge_at(d_dash)[0] - 0.06])
    seats, d_seat = [], p.d_cowl + 1.00           # front hip point behind the windscreen base
    end = p.d_deck - 0.05                         # cab back wall, parcel shelf or tailgate
    rows = [(d_seat, [(-w_cab + 0.02, -0.08), (0.08, w_cab - 0.02)])]
    if d_seat + 0.85 + 0.40 < end:
        rows.append((d_seat + 0.85, [(-w_cab + 0.02, w_cab - 0.02)]))
    for d, spans in rows:
        top = min(roof(d + 0.38), floor + 0.95)
        for y0, y1 in spans:
            seats.append(_box([x(d + 0.25), y0, floor + 0.18], [x(d - 0.25), y1, floor + 0.32]))  # cushion
            seats.append(_box([x(d + 0.38), y0, floor + 0.32], [x(d + 0.25), y1, top]))           # backrest
    return {"interior_dashboard": dash, "interior_seats": trimesh.util.concatenate(seats)}


def build_car(spec: CarSpec, *, open_windows: bool = True) -> trimesh.Scene:
    """The car described by `spec` as a scene of named parts (car frame, see the module docstring);
    `open_windows=False` keeps the body a closed shell behind the glass (for checking the layout)."""
    p = _Profiles(spec)
    spans = _glass_spans(p)
    ends = [e for sp in spans.values() for span in sp for e in span]
    d = _stations(p, ends)
    mids = [0.5 * (a + b) for sp in spans.values() for a, b in sp if np.sum((d > a) & (d < b)) < 1]
    d = _stations(p, ends + mids)
    rings = [mirror_ring(_fillet(*p.section(x))) for x in d[::-1]]  # rear to front: x increasing
    paint, glass_rgba = (*spec.paint, 255), (40, 60, 80, 200)
    parts = {"body": _visual(loft(rings, spec.length_m / 2 - d[::-1]), "metal", paint)}
    # glass rows on body stations: the sheet follows the faceted body, not just the smooth profile
    seals = []
    for name, sp in spans.items():
        kind, n_u, out = ("side", 4, np.array([0.0, 1.0, 0.0])) if "side" in name else ("top", 6, np.zeros(3))
        rows = [_spaced(d[(d >= a) & (d <= b)], 0.02) for a, b in sp]
        grids = [_glass(p, r, kind, n_u) for r in rows]
        parts[name] = _visual(trimesh.util.concatenate([sheet(g, GLASS_OFFSET_M, out) for g in grids]),
                              "glass", glass_rgba)
        seals.extend(sheet_skirt(g, GLASS_OFFSET_M, SEAL_DEPTH_M, out, SEAL_FLARE_M) for g in grids)
    left = parts["glass_side_l"]
    parts["glass_side_r"] = _visual(trimesh.Trimesh(left.vertices * [1.0, -1.0, 1.0], left.faces[:, ::-1],
                                                    process=False), "glass", glass_rgba)
    parts["glass_rear"] = parts.pop("glass_rear")
    side = [sk for sk in seals if sk.vertices[:, 1].min() > 0.3]  # the left side windows' seals
    seals += [trimesh.Trimesh(sk.vertices * [1.0, -1.0, 1.0], sk.faces[:, ::-1], process=False) for sk in side]
    if open_windows:
        glass = [parts[n] for n in parts if n.startswith("glass")]
        parts["body"] = _visual(_cut_windows(parts["body"], glass), "metal", paint)
    parts["window_seals"] = _visual(trimesh.util.concatenate(seals), "rubber", (15, 15, 15, 255))
    inside = _interior(p)
    parts["interior_dashboard"] = _visual(inside["interior_dashboard"], "plastic", (20, 20, 22, 255))
    parts["interior_seats"] = _visual(inside["interior_seats"], "upholstery", (70, 70, 75, 255))
    for tag, x in zip("fr", spec.axle_x_m):
        for side_tag, sgn in (("l", 1.0), ("r", -1.0)):
            w = _wheel(spec.wheel_radius_m, spec.tyre_width_m)
            v = w.vertices * [1.0, sgn, 1.0] + [x, sgn * spec.track_half_m, spec.wheel_radius_m]
            f = w.faces if sgn > 0 else w.faces[:, ::-1]
            parts[f"wheel_{tag}{side_tag}"] = _visual(trimesh.Trimesh(v, f, process=False), "rubber",
                                                      (25, 25, 25, 255))
    if spec.mirrors:
        for side_tag, sgn in (("l", 1), ("r", -1)):
            parts[f"mirror_{side_tag}"] = _visual(_mirror(p, sgn, spans["glass_side_l"][0][0] + 0.04),
                                                  "metal", paint)
    scene = trimesh.Scene()
    for name, mesh in parts.items():
        scene.add_geometry(mesh, geom_name=name, node_name=name)
    scene.metadata["rimr_car"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(spec).items()}
    log.debug("car %s: %d triangles", spec.car_type, sum(len(g.faces) for g in scene.geometry.values()))
    return scene


def make_car(car_type: str, seed: int | list[int] = 0, *, mirrors: bool = True,
             open_windows: bool = True) -> trimesh.Scene:
    """A car of `car_type` (one of `CAR_TYPES`) drawn with `numpy.random.default_rng(seed)`."""
    return build_car(sample_spec(car_type, np.random.default_rng(seed), mirrors=mirrors),
                     open_windows=open_windows)


#: vertex grid of the exported files [m]: far above float64 noise, so libm or BLAS differences
#: between machines cannot change a byte
GLB_GRID_M = 1e-5


def glb_bytes(scene: trimesh.Scene) -> bytes:
    """A scene of named parts (identity transforms, as built here) as a binary glTF, byte-identical
    for identical scenes: vertices on a `GLB_GRID_M` grid, parts in insertion order, no normals
    (they come from the faces on loading), no timestamps."""
    out = trimesh.Scene()
    for name, g in scene.geometry.items():
        v = np.round(g.vertices / GLB_GRID_M) * GLB_GRID_M
        out.add_geometry(trimesh.Trimesh(v, g.faces, visual=g.visual, process=False), geom_name=name,
                         node_name=name)
    out.metadata.update(scene.metadata)
    return trimesh.exchange.gltf.export_glb(out, include_normals=False)
