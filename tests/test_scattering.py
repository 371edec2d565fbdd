"""Coherent scattering against known answers at every trace preset: the IF range peak of the tracer's
paths against references computed here, independently of the tracer (`po_reference`): direct PO
integrals on fine grids, image theory, closed forms. A known answer must hold at draft, default and
high alike: the physics may not depend on the ray density."""
import math

import numpy as np
import pytest
import trimesh

from rimr.simulator.geometry import look_at, transform_points
from rimr.simulator.radar.paths import PathSet
from rimr.simulator.radar.rig import load_rig
from rimr.simulator.radar.targets import PointTarget, point_targets
from rimr.simulator.scene.materials import get_material
from rimr.simulator.scene.meshio import Part
from rimr.simulator.scene.scene import Scene, SceneObject, make_ground, quad_part
from rimr.simulator.trace.tracer import trace_paths, trace_settings

import po_reference as ref
from corners import dihedral, trihedral, world_faces

RIG = load_rig("iwr6843isk")
EYE = np.array([0.0, 0.0, 1.0])
POSE = look_at(EYE, [10.0, 0.0, 1.0])  # boresight along world +x
PRESETS = ("draft", "default", "high")
LAM = ref.centre_wavelength(RIG)


def settings(preset, fov=25.0, **kw):
    kw.setdefault("edges", False)
    kw.setdefault("diffuse", False)
    return trace_settings(preset, az_fov_deg=(-fov, fov), el_fov_deg=(-fov, fov), **kw)


def rot_z(deg):
    t = math.radians(deg)
    return np.array([[math.cos(t), -math.sin(t), 0], [math.sin(t), math.cos(t), 0], [0, 0, 1]])


def plate_corners(dist, size, yaw=0.0):
    h = size / 2
    local = np.array([[0, -h, -h], [0, h, -h], [0, h, h], [0, -h, h]], float)
    return local @ rot_z(yaw).T + np.array([dist, 0.0, 1.0])


def plate(dist, size, yaw=0.0, material="metal", oid=0):
    return SceneObject(oid, "plate", (quad_part("plate", plate_corners(dist, size, yaw), material),))


def db(x, y):
    return 20.0 * math.log10(x / y)


def peak(paths, rig=RIG):
    return ref.range_peak(paths, rig)


# -- flat plates ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def broadside_reference():
    return peak(ref.plate_paths(RIG, POSE, plate_corners(5.0, 0.5), n=500))


def test_large_plate_at_5_m_matches_the_near_field_po_integral_at_every_preset(broadside_reference):
    got = {p: db(peak(trace_paths(Scene((plate(5.0, 0.5),)), RIG, POSE, settings(p))), broadside_reference)
           for p in PRESETS}
    assert all(abs(v) < 1.0 for v in got.values()), got
    assert max(got.values()) - min(got.values()) <= 1.0, got


def test_small_plate_in_its_far_field_matches_4_pi_a2_over_lambda2():
    a = 0.05 ** 2
    want = peak(point_targets([PointTarget(5.0, 0.0, 0.0, 4 * math.pi * a * a / LAM ** 2)], RIG))
    for p in PRESETS:
        got = db(peak(trace_paths(Scene((plate(5.0, 0.05),)), RIG, POSE, settings(p))), want)
        assert abs(got) < 1.0, (p, got)


@pytest.mark.parametrize("yaw", [5.0, 12.0, 20.0])
def test_turned_plate_matches_po_without_edge_terms(yaw):
    want = peak(ref.plate_paths(RIG, POSE, plate_corners(5.0, 0.5, yaw), n=700))
    for p in PRESETS:
        got = db(peak(trace_paths(Scene((plate(5.0, 0.5, yaw),)), RIG, POSE, settings(p))), want)
        assert abs(got) < 2.0, (p, yaw, got)


def test_edge_terms_move_a_turned_plates_edge_returns_as_the_half_plane_does():
    """With edge terms the two vertical edges of a plate turned by 20 degrees (V polarisation, E along
    them) change from PO as the exact half-plane coefficient does: (sec(phi) - 1) / tan(phi), phi
    = 70 and 110 degrees: -3.1 and +3.1 dB; the range peak is the stronger edge."""
    yaw = 20.0
    po = peak(ref.plate_paths(RIG, POSE, plate_corners(5.0, 0.5, yaw), n=700))
    phi = math.radians(90 + yaw)
    want = 20 * math.log10(abs((1 / math.cos(phi) - 1) / math.tan(phi)))
    for p in PRESETS:
        with_edges = peak(trace_paths(Scene((plate(5.0, 0.5, yaw),)), RIG, POSE, settings(p, edges=True)))
        assert abs(db(with_edges, po) - want) < 1.0, (p, db(with_edges, po), want)


@pytest.mark.parametrize("turn", [12.0, 30.0])
def test_a_crease_between_facets_returns_their_po_at_every_tube_size(turn):
    """Two 6 x 40 cm facets meet at a vertical crease that bisects the line of sight, each facet
    turned turn / 2 away from it, so that no facet faces the radar (a coarse mesh's rounded nose):
    the return is the two facets' PO, at every preset and at a finer boundary size. (A tube taken as
    one curved patch across the crease would invent a glint that grows with the tube size.)"""
    h, w, half = 0.2, 0.06, math.radians(turn / 2)
    corners = []
    for side in (1.0, -1.0):  # the crease at (4, 0), facets receding from the radar
        edge = np.array([4.0 + w * math.sin(half), side * w * math.cos(half)])
        q = [[4.0, 0.0, 1.0 - h], [*edge, 1.0 - h], [*edge, 1.0 + h], [4.0, 0.0, 1.0 + h]]
        corners.append(np.array(q if side > 0 else q[::-1], float))
    want = peak(PathSet.concat([ref.plate_paths(RIG, POSE, c, n=600) for c in corners]))
    obj = SceneObject(0, "crease", tuple(quad_part(f"f{i}", c, "metal") for i, c in enumerate(corners)))
    got = {p: db(peak(trace_paths(Scene((obj,)), RIG, POSE, settings(p))), want) for p in PRESETS}
    # off normal, as for the turned plates: 2 dB of PO, and the presets within 1 dB of each other
    assert all(abs(v) < 2.0 for v in got.values()), got
    assert max(got.values()) - min(got.values()) < 1.0, got
    # the cut along the crease converges to PO as the boundary tubes shrink
    fine = db(peak(trace_paths(Scene((obj,)), RIG, POSE, settings("default", refine_size_m=0.003))), want)
    assert abs(fine) < 0.5, (fine, got)


def test_received_power_falls_as_r_to_the_fourth():
    # a 5 cm plate is in its own far field beyond 2 m: its RCS stays, so P ~ R^-4
    powers = [peak(trace_paths(Scene((plate(r, 0.05),)), RIG, POSE, settings("default", fov=10.0))) ** 2
              for r in (2.0, 4.0, 8.0)]
    for (r0, p0), (r1, p1) in zip(zip((2.0, 4.0), powers), zip((4.0, 8.0), powers[1:])):
        assert abs(10 * math.log10(p0 / p1) - 40 * math.log10(r1 / r0)) < 0.5


def test_a_plate_peaks_in_its_range_bin():
    from rimr.dataset.processing import range_axis_m, range_fft
    from rimr.simulator.radar.signal import synthesize_if
    paths = trace_paths(Scene((plate(4.0, 0.3),)), RIG, POSE, settings("default"))
    x = synthesize_if(paths, RIG)
    prof = np.abs(range_fft(x, n_fft=1024)).mean(axis=0)
    assert abs(range_axis_m(RIG, 1024)[np.argmax(prof)] - 4.0) < RIG.chirp.range_resolution_m / 4


# -- curved surfaces ---------------------------------------------------------------------------------
@pytest.mark.parametrize("radius", [0.1, 0.2, 0.3])
def test_metal_sphere_returns_pi_a2(radius):
    mesh = trimesh.creation.icosphere(subdivisions=6, radius=radius)
    pose = np.eye(4)
    pose[:3, 3] = [5.0, 0.0, 1.0]
    obj = SceneObject(0, "sphere", (Part("sphere", np.asarray(mesh.vertices), np.asarray(mesh.faces), "metal"),), pose)
    nearest = 5.0 - radius
    want = peak(point_targets([PointTarget(nearest, 0.0, 0.0, ref.sphere_rcs(radius, nearest))], RIG))
    for p in PRESETS:
        got = db(peak(trace_paths(Scene((obj,)), RIG, POSE, settings(p, fov=10.0))), want)
        assert abs(got) < 1.0, (radius, p, got)


# -- corner reflectors -------------------------------------------------------------------------------
@pytest.mark.parametrize("edge", [0.02, 0.05, 0.1])
def test_trihedral_far_field_rcs_and_the_size_to_the_fourth_law(edge):
    want = peak(point_targets([PointTarget(5.0, 0.0, 0.0, 12 * math.pi * edge ** 4 / LAM ** 2)], RIG))
    for p in PRESETS:
        got = db(peak(trace_paths(Scene((trihedral(5.0, edge),)), RIG, POSE, settings(p, fov=8.0))), want)
        assert abs(got) < 2.0, (edge, p, got)


def test_dihedral_far_field_rcs():
    a = 0.05
    want = peak(point_targets([PointTarget(5.0, 0.0, 0.0, 8 * math.pi * a ** 4 / LAM ** 2)], RIG))
    for p in PRESETS:
        got = db(peak(trace_paths(Scene((dihedral(5.0, a),)), RIG, POSE, settings(p, fov=8.0))), want)
        assert abs(got) < 2.0, (p, got)


@pytest.mark.parametrize("kind,edge", [("trihedral", 0.2), ("trihedral", 0.3), ("dihedral", 0.3)])
def test_large_corners_match_near_field_image_theory_po(kind, edge):
    obj = trihedral(5.0, edge) if kind == "trihedral" else dihedral(5.0, edge)
    order = 3 if kind == "trihedral" else 2
    want = peak(ref.corner_paths(RIG, POSE, world_faces(obj), order, n=600))
    far = peak(point_targets([PointTarget(5.0, 0.0, 0.0, (12 if order == 3 else 8) * math.pi * edge ** 4 / LAM ** 2)],
                             RIG))
    assert db(want, far) < -10.0  # at 5 m these corners are deep in their near field
    for p in PRESETS:
        paths = trace_paths(Scene((obj,)), RIG, POSE, settings(p, fov=8.0))
        got = db(peak(paths.select(paths.bounces == order)), want)
        assert abs(got) < 2.0, (kind, edge, p, got)


# -- the ground ----------------------------------------------------------------------------------
def wall_on_ground(d, width=1.0, height=0.5):
    w = width / 2
    corners = np.array([[d, -w, 0], [d, w, 0], [d, w, height], [d, -w, height]], float)
    return corners, SceneObject(0, "wall", (quad_part("wall", corners, "metal"),))


@pytest.mark.parametrize("d", [3.0, 5.0])
def test_plate_on_asphalt_two_bounce_return_matches_image_theory_for_v_and_h(d):
    """The car-side / road dihedral: the ground's Fresnel coefficients (with its roughness) make V
    fall well below H near the Brewster angle of asphalt (grazing 29 degrees here at 3 m)."""
    asphalt = get_material("asphalt")
    h = 1.25
    pose = look_at([0, 0, h], [10, 0, h])
    corners, wall = wall_on_ground(d)
    ratios = {}
    for pol in (90.0, 0.0):
        rig = load_rig("iwr6843isk", overrides={"antenna": {"polarization_deg": pol}})
        freq = rig.chirp.start_freq_hz + 0.5 * rig.chirp.bandwidth_hz
        want = peak(ref.corner_paths(rig, pose, [corners], 2, n=500,
                                     ground=(asphalt.complex_permittivity(freq), asphalt.rms_height_m)), rig)
        for p in PRESETS:
            st = trace_settings(p, edges=False, diffuse=False, az_fov_deg=(-20, 20), el_fov_deg=(-30, 10))
            paths = trace_paths(Scene((wall, make_ground(1000, "asphalt", (30, 30), (5, 0)))), rig, pose, st)
            got = peak(paths.select(paths.bounces == 2), rig)
            assert abs(db(got, want)) < 2.0, (d, pol, p, db(got, want))
            ratios.setdefault(p, {})[pol] = got
        ratios.setdefault("reference", {})[pol] = want
    v_below_h = {k: db(v[0.0], v[90.0]) for k, v in ratios.items()}
    for p in PRESETS:
        assert abs(v_below_h[p] - v_below_h["reference"]) < 1.0, v_below_h
    assert v_below_h["reference"] > (10.0 if d == 3.0 else 5.0)


def test_reciprocal_multi_bounce_pairs_agree():
    h = 1.25
    pose = look_at([0, 0, h], [10, 0, h])
    _, wall = wall_on_ground(4.0)
    k = 2 * math.pi / LAM
    for p in PRESETS:
        st = trace_settings(p, edges=False, diffuse=True, az_fov_deg=(-20, 20), el_fov_deg=(-30, 10))
        paths = trace_paths(Scene((wall, make_ground(1000, "asphalt", (30, 30), (5, 0)))), RIG, pose, st)
        two = paths.bounces == 2
        length = np.linalg.norm(paths.first_m, axis=1) + paths.interior_m + np.linalg.norm(paths.last_m, axis=1)
        z_first = transform_points(pose, paths.first_m)[:, 2]
        z_last = transform_points(pose, paths.last_m)[:, 2]
        sums = []
        for sel in (two & (np.abs(z_first) < 1e-3), two & (np.abs(z_last) < 1e-3)):
            sums.append(np.sum(paths.amplitude[sel] * np.exp(1j * k * length[sel])))
        assert abs(db(abs(sums[0]), abs(sums[1]))) < 0.1, (p, sums)


def test_ground_ghost_of_a_box_at_the_crease_range():
    h, d = 1.25, 3.0
    pose = look_at([5.0, 0, h], [0, 0, h])
    from rimr.simulator.scene.scene import box_part
    box = SceneObject(0, "box", (box_part("body", (4.0, 1.8, 1.4), "metal", (0, 0, 0.7)),))
    st = trace_settings("default", edges=False, az_fov_deg=(-25, 25), el_fov_deg=(-30, 25))
    paths = trace_paths(Scene((box, make_ground(1000, "asphalt", (24, 24)))), RIG, pose, st)
    # a dihedral's double bounce comes from its crease: the two-bounce paths' range profile peaks in
    # the crease's range bin (a power-weighted mean of the point terms' lengths would count terms
    # that cancel between neighbours)
    from rimr.dataset import processing
    from rimr.simulator.radar.signal import synthesize_if
    cube = processing.radar_cube(synthesize_if(paths.select(paths.bounces == 2), RIG), RIG)
    rng = processing.range_axis_m(RIG)
    ghost = rng[np.argmax(cube.max(axis=(0, 1)))]
    assert abs(ghost - math.hypot(d, h)) <= 0.5 * (rng[1] - rng[0]) + 1e-9


# -- glass ----------------------------------------------------------------------------------
@pytest.mark.parametrize("angle", [0.0, 45.0])
def test_slab_coefficients_match_the_characteristic_matrix(angle):
    from rimr.simulator.trace.po import slab_te_tm
    glass = get_material("glass")
    freq = RIG.chirp.start_freq_hz + 0.5 * RIG.chirp.bandwidth_hz
    k = 2 * math.pi * freq / ref.C
    eps = glass.complex_permittivity(freq)
    c = math.cos(math.radians(angle))
    r_te, r_tm, t_te, t_tm = slab_te_tm(c, eps, glass.thickness_m, k)
    for pol, r, t in (("TE", r_te, t_te), ("TM", r_tm, t_tm)):
        r_ref, t_ref = ref.slab_transfer_matrix(c, eps, glass.thickness_m, k, pol)
        assert abs(db(abs(r), abs(r_ref))) < 0.1 and abs(db(abs(t), abs(t_ref))) < 0.1, (pol, r, r_ref, t, t_ref)
        assert abs(r) ** 2 + abs(t) ** 2 < 1.0  # a lossy slab absorbs


def test_a_plate_behind_a_window_returns_through_it_twice():
    from rimr.simulator.trace.po import slab_te_tm
    glass = get_material("glass")
    freq = RIG.chirp.start_freq_hz + 0.5 * RIG.chirp.bandwidth_hz
    _, _, t, _ = slab_te_tm(1.0, glass.complex_permittivity(freq), glass.thickness_m, 2 * math.pi * freq / ref.C)
    pane = plate(4.0, 1.2, material="glass", oid=1)
    k = 2 * math.pi / LAM
    for p in PRESETS:
        alone = trace_paths(Scene((plate(5.0, 0.5),)), RIG, POSE, settings(p))
        behind = trace_paths(Scene((plate(5.0, 0.5), pane)), RIG, POSE, settings(p))
        sums = []
        for paths in (alone, behind.select((behind.object_id == 0) & (behind.bounces == 1))):
            length = np.linalg.norm(paths.first_m, axis=1) + paths.interior_m + np.linalg.norm(paths.last_m, axis=1)
            sums.append(np.sum(paths.amplitude * np.exp(1j * k * length)))
        assert abs(db(abs(sums[1]), abs(sums[0])) - 20 * math.log10(abs(t) ** 2)) < 0.1, p


def test_the_point_terms_of_a_triangle_are_its_integral_with_bounded_coefficients():
    """A footprint triangle next to a boundary is written as point terms whose phases follow the
    antenna and the frequency (`kernels._tri_terms`). At the sweep centre they sum to the exact
    integral; no coefficient exceeds 2 A / (split^2 / 2), also with two vertices nearly in phase
    (two huge opposite terms there cancel at one antenna only and smear a glint across the cube)."""
    from rimr.simulator.trace import kernels
    from rimr.simulator.trace.po import triangle_phase_integral
    split, area = 1.5, 1.0
    rng = np.random.default_rng(3)
    cases = [(2.28, 0.77, 2.27), (0.0, 1.49, 1.50), (0.0, 0.74, 1.51), (0.0, 1.51, 3.02)]
    cases += [tuple(rng.uniform(0.0, s, 3)) for s in rng.choice([1.6, 2.0, 3.0, 6.0, 20.0], 2000)]
    for ph in cases:
        ph = np.asarray(ph, float)
        out = [np.empty(8, np.int64), np.empty(8, np.int8), np.empty(8, np.int64), np.empty(8, np.int64),
               np.empty(8, np.complex128), np.zeros((8, 3)), np.zeros(8)]
        n = kernels._tri_terms(*out, 0, 0, 1.0, np.zeros((3, 3)), np.zeros(3), ph, 0, 1, 2, area, split, 1.0)
        kind, i, j, c = out[1][:n], out[2][:n], out[3][:n], out[4][:n]
        at = np.where(kind == kernels.TERM_VERTEX, ph[i],
                      np.where(kind == kernels.TERM_EDGE, 0.5 * (ph[i] + ph[j]), ph.mean()))
        got = np.sum(c * np.exp(1j * at))
        assert abs(got - triangle_phase_integral(area, *ph)) < 1e-9, ph
        assert np.abs(c).max() <= 2.0 * area / (0.5 * split ** 2) + 1e-12, (ph, np.abs(c).max())
