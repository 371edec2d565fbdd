"""Radar tracer against known answers: ranges, specular falloff, corner reflector, ground ghost,
occlusion, ray-density invariance, determinism; scenario presets."""
import math

import numpy as np
import pytest

from rimr.simulator.errors import RimrError
from rimr.simulator.geometry import look_at, transform_points
from rimr.simulator.radar.rig import load_rig
from rimr.simulator.scene.scene import Scene, SceneObject, box_part, make_ground, quad_part
from rimr.simulator.trace.tracer import TraceSettings, ray_fan, speckle_phase, trace_paths, trace_settings

RIG = load_rig("iwr6843isk")
EYE = np.array([0.0, 0.0, 1.0])
POSE = look_at(EYE, [10.0, 0.0, 1.0])  # boresight along world +x
NARROW = TraceSettings(angular_step_deg=0.1, az_fov_deg=(-15, 15), el_fov_deg=(-15, 15), power_floor_db=None)


def _rot_z(deg):
    t = math.radians(deg)
    return np.array([[math.cos(t), -math.sin(t), 0], [math.sin(t), math.cos(t), 0], [0, 0, 1]])


def plate(oid, dist, size, yaw_deg=0.0, material="metal", height=1.0):
    """Square plate in the world y-z plane at x = dist, normal toward the radar, turned by yaw."""
    h = size / 2
    corners = [[0, -h, -h], [0, h, -h], [0, h, h], [0, -h, h]]
    pose = np.eye(4)
    pose[:3, :3] = _rot_z(yaw_deg)
    pose[:3, 3] = [dist, 0, height]
    return SceneObject(oid, f"plate{oid}", (quad_part("plate", corners, material),), pose)


def trihedral(oid, dist, edge, yaw_deg):
    """Trihedral corner reflector, symmetry axis toward the radar, then turned by yaw about z."""
    a = edge
    parts = (quad_part("xy", [[0, 0, 0], [a, 0, 0], [a, a, 0], [0, a, 0]], "metal"),
             quad_part("yz", [[0, 0, 0], [0, a, 0], [0, a, a], [0, 0, a]], "metal"),
             quad_part("zx", [[0, 0, 0], [0, 0, a], [a, 0, a], [a, 0, 0]], "metal"))
    u, v = np.ones(3) / math.sqrt(3), np.array([-1.0, 0, 0])
    k = np.cross(u, v)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    rot = np.eye(3) + kx + kx @ kx * ((1 - u @ v) / (k @ k))  # Rodrigues: u -> v
    pose = np.eye(4)
    pose[:3, :3] = _rot_z(yaw_deg) @ rot
    pose[:3, 3] = [dist, 0, 1.0]
    return SceneObject(oid, "trihedral", parts, pose)


def total_power(paths, mask=None):
    p = np.abs(paths.amplitude) ** 2
    return float(p.sum() if mask is None else p[mask].sum())


def lengths(paths):
    return np.linalg.norm(paths.first_m, axis=1) + paths.interior_m + np.linalg.norm(paths.last_m, axis=1)


def range_profile(paths, n_fft=1024):
    from rimr.dataset.processing import range_axis_m, range_fft
    from rimr.simulator.radar.signal import synthesize_if
    x = synthesize_if(paths, RIG)
    return range_axis_m(RIG, n_fft), np.abs(range_fft(x, n_fft=n_fft)).mean(axis=0)


def test_plate_returns_at_its_range_in_the_radar_data():
    paths = trace_paths(Scene((plate(0, 4.0, 0.5),)), RIG, POSE, NARROW)
    assert len(paths) > 100 and np.all(paths.bounces == 1)
    p = np.abs(paths.amplitude) ** 2
    assert abs((p * lengths(paths) / 2).sum() / p.sum() - 4.0) < 0.005
    axis, prof = range_profile(paths)
    bin_m = RIG.chirp.range_resolution_m
    assert abs(axis[np.argmax(prof)] - 4.0) < bin_m / 4


def test_tilted_plate_is_at_least_20_db_weaker():
    facing = total_power(trace_paths(Scene((plate(0, 4.0, 0.5),)), RIG, POSE, NARROW))
    tilted = total_power(trace_paths(Scene((plate(0, 4.0, 0.5, yaw_deg=30.0),)), RIG, POSE, NARROW))
    assert tilted > 0  # the weak diffuse part is still there
    assert 10 * math.log10(facing / tilted) >= 20.0


def test_corner_reflector_returns_strongly_off_normal():
    on_axis = trace_paths(Scene((trihedral(0, 4.0, 0.3, 0.0),)), RIG, POSE, NARROW)
    off = trace_paths(Scene((trihedral(0, 4.0, 0.3, 20.0),)), RIG, POSE, NARROW)
    # a plate of the trihedral's projected aperture, turned by the same 20 degrees
    flat = trace_paths(Scene((plate(0, 4.0, 0.39, yaw_deg=20.0),)), RIG, POSE, NARROW)
    assert 10 * math.log10(total_power(on_axis) / total_power(off)) < 3.0
    assert 10 * math.log10(total_power(off) / total_power(flat)) > 20.0
    # the strength comes from triple bounces, and they come back at the corner's range
    assert total_power(off, off.bounces == 3) > 0.9 * total_power(off)


def test_box_on_ground_shows_double_bounce_ghost_at_the_crease_range():
    h, d = 1.25, 3.0  # radar height; distance from the radar to the box's front face
    pose = look_at([5.0, 0, h], [0, 0, h])
    box = SceneObject(0, "box", (box_part("body", (4.0, 1.8, 1.4), "metal", (0, 0, 0.7)),))
    settings = TraceSettings(angular_step_deg=0.1, az_fov_deg=(-25, 25), el_fov_deg=(-30, 25))
    with_ground = trace_paths(Scene((box, make_ground(1000, "asphalt", (24, 24)))), RIG, pose, settings)
    alone = trace_paths(Scene((box,)), RIG, pose, settings)
    direct = with_ground.bounces == 1
    ghost = with_ground.bounces == 2
    p = np.abs(with_ground.amplitude) ** 2
    first_z = transform_points(pose, with_ground.first_m)[:, 2]
    last_z = transform_points(pose, with_ground.last_m)[:, 2]
    # every double bounce touches the ground once
    assert np.all(np.minimum(np.abs(first_z[ghost]), np.abs(last_z[ghost])) < 1e-3)
    ghost_range = (p[ghost] * lengths(with_ground)[ghost] / 2).sum() / p[ghost].sum()
    crease = math.hypot(d, h)  # a dihedral's double bounce comes back from its crease
    assert abs(ghost_range - crease) < 0.03
    face = (p[direct & (with_ground.object_id == 0)] * lengths(with_ground)[direct & (with_ground.object_id == 0)]
            / 2).sum() / p[direct & (with_ground.object_id == 0)].sum()
    assert abs(face - d) < 0.01 and ghost_range > face + 0.2
    assert total_power(alone, alone.bounces > 1) == 0  # a convex box alone has no multipath
    axis, prof = range_profile(with_ground)
    _, prof_alone = range_profile(alone)
    i = np.argmin(np.abs(axis - crease))
    window = slice(i - 3, i + 4)
    assert 20 * np.log10(prof[window].max() / prof.max()) > -30.0  # a clear ghost peak
    assert 20 * np.log10(prof_alone[window].max() / prof_alone.max()) < -45.0  # absent without ground


def test_occluded_object_is_not_seen():
    blocker = plate(1, 3.0, 2.0)
    hidden = plate(0, 5.0, 0.5)
    paths = trace_paths(Scene((hidden, blocker)), RIG, POSE, NARROW)
    assert np.any(paths.object_id == 1)
    assert not np.any(paths.object_id == 0)
    seen = trace_paths(Scene((hidden,)), RIG, POSE, NARROW)
    assert np.any(seen.object_id == 0)


def test_total_power_does_not_depend_on_ray_density():
    scene = Scene((plate(0, 4.0, 0.5, yaw_deg=30.0, material="concrete"),))
    powers = [total_power(trace_paths(scene, RIG, POSE, TraceSettings(
        angular_step_deg=step, az_fov_deg=(-15, 15), el_fov_deg=(-15, 15), power_floor_db=None)))
        for step in (0.2, 0.1)]
    assert abs(powers[0] / powers[1] - 1) < 0.01


def test_ray_fan_covers_the_field_of_view_solid_angle():
    s = TraceSettings(angular_step_deg=1.0, az_fov_deg=(-60, 60), el_fov_deg=(-40, 40))
    dirs, omega = ray_fan(s)
    expected = math.radians(120) * (math.sin(math.radians(40)) * 2)
    assert abs(omega.sum() - expected) < 1e-9
    assert np.allclose(np.linalg.norm(dirs, axis=1), 1.0)
    assert np.all(np.abs(np.degrees(np.arcsin(-dirs[:, 1]))) <= 40 + 1e-9)


def test_same_inputs_same_bytes_and_speckle_is_shared_between_views():
    scene = Scene((plate(0, 4.0, 0.5, yaw_deg=30.0, material="concrete"),), speckle_seed=11)
    a = trace_paths(scene, RIG, POSE, NARROW)
    b = trace_paths(scene, RIG, POSE, NARROW)
    assert a.amplitude.tobytes() == b.amplitude.tobytes() and a.last_m.tobytes() == b.last_m.tobytes()
    cells = np.array([[1, 2, 3], [1, 2, 3], [1, 2, 4]])
    ph = speckle_phase(11, np.array([0, 0, 0]), np.array([5, 5, 5]), cells)
    assert ph[0] == ph[1] and ph[0] != ph[2] and np.all((ph >= 0) & (ph < 2 * math.pi))
    # a second radar elsewhere sees the same surface cells with the same phase (diffuse only here)
    diffuse = TraceSettings(angular_step_deg=0.1, az_fov_deg=(-15, 15), el_fov_deg=(-15, 15),
                            power_floor_db=None, diffuse_fraction=1.0)
    other = look_at([0.0, 0.8, 1.2], [4.0, 0.0, 1.0])
    phases = []
    for pose in (POSE, other):
        paths = trace_paths(scene, RIG, pose, diffuse)
        cell = np.floor(transform_points(pose, paths.last_m) / diffuse.speckle_cell_m + 0.5).astype(int)
        phases.append({(t, *c): ph for t, c, ph in zip(paths.triangle_id, cell, np.angle(paths.amplitude))})
    shared = set(phases[0]) & set(phases[1])
    assert len(shared) > 20
    diff = np.array([np.angle(np.exp(1j * (phases[0][k] - phases[1][k]))) for k in shared])
    assert np.max(np.abs(diff)) < 1e-9


def test_thread_count_does_not_change_the_bytes(monkeypatch):
    box = SceneObject(0, "box", (box_part("body", (4.0, 1.8, 1.4), "metal", (0, 0, 0.7)),))
    scene = Scene((box, make_ground(1000, "asphalt", (24, 24))))
    pose = look_at([5.0, 0, 1.25], [0, 0, 1.25])
    settings = TraceSettings(angular_step_deg=0.25, az_fov_deg=(-30, 30), el_fov_deg=(-30, 20))
    runs = []
    for threads in ("1", "2"):
        monkeypatch.setenv("RIMR_RAY_THREADS", threads)
        runs.append(trace_paths(scene, RIG, pose, settings))
    assert len(runs[0]) > 2 * 32768 // 4  # several ray blocks
    for field in ("first_m", "last_m", "interior_m", "amplitude", "triangle_id", "bounces"):
        assert getattr(runs[0], field).tobytes() == getattr(runs[1], field).tobytes()


def test_settings_presets_and_validation():
    assert trace_settings("draft").max_bounces == 2
    assert trace_settings("high", seed=3).seed == 3
    with pytest.raises(KeyError, match="draft"):
        trace_settings("ultra")
    with pytest.raises(RimrError, match="max_bounces"):
        TraceSettings(max_bounces=0)
    with pytest.raises(RimrError, match="el_fov_deg"):
        TraceSettings(el_fov_deg=(10, -10))


def test_scenarios_build_deterministic_scenes():
    from rimr.simulator.scene.meshio import from_trimesh
    from rimr.simulator.scene.scenarios import GROUND_ID, build_scene, load_scenario, scenario_names
    import trimesh
    assert {"cars", "lbox-lab", "free-space"} <= set(scenario_names())
    with pytest.raises(KeyError, match="free-space"):
        load_scenario("moon")
    car = from_trimesh(trimesh.creation.box((4.2, 1.8, 1.4)), name="boxcar", category="car")
    rig = load_rig("3drimr-2snap")
    cfg = load_scenario("cars")
    s1, p1 = build_scene(cfg, car, 42, rig, orientation=6)
    s2, p2 = build_scene(cfg, car, 42, rig, orientation=6)
    assert np.array_equal(p1, p2) and s1.speckle_seed == s2.speckle_seed
    yaw = math.degrees(math.atan2(p1[1, 0], p1[0, 0]))
    assert abs(yaw - 30.0) <= 5.0 + 1e-9
    assert GROUND_ID in s1.ids("ground") and s1.target_ids == (0,)
    free, _ = build_scene(load_scenario("free-space"), car, 42, rig)
    assert free.ids("ground") == ()
    with pytest.raises(RimrError, match="unknown key"):
        load_scenario("cars", {"gravity": 9.8})


def test_lbox_lab_has_walls_floor_and_a_flag_robot_that_moves():
    from rimr.simulator.scene.meshio import from_trimesh
    from rimr.simulator.scene.scenarios import CLUTTER_ID0, build_scene, load_scenario
    from rimr.simulator.scene import lbox
    asset = from_trimesh(lbox.make_lbox(), name="lbox", category="lbox", material="cardboard")
    rig = load_rig("3drimr-2snap")
    cfg = load_scenario("lbox-lab")
    scenes = [build_scene(cfg, asset, seed, rig)[0] for seed in (1, 2)]
    for scene in scenes:
        assert len(scene.ids("wall")) == 4 and len(scene.ids("ground")) == 1
        robot = scene.by_id(CLUTTER_ID0)
        assert robot.role == "clutter" and {p.material for p in robot.parts} >= {"metal", "cardboard"}
        assert np.hypot(*robot.pose[:2, 3]) >= cfg.distractor_radius_m[0] - 1e-9
        assert {p.material for p in scene.by_id(0).parts} == {"cardboard"}
    assert not np.allclose(scenes[0].by_id(CLUTTER_ID0).pose, scenes[1].by_id(CLUTTER_ID0).pose)
    # the robot shows up in the radar returns of some view (a distractor, not ground truth)
    scene = scenes[0]
    seen = [np.any(trace_paths(scene, RIG, pose, TraceSettings(angular_step_deg=0.5, max_bounces=1)).object_id
                   == CLUTTER_ID0) for pose in rig.views.poses()]
    assert any(seen)


def test_large_metal_plate_returns_like_its_image_source():
    """A mirror much larger than the lobe footprint sends back what a radar at the mirror image
    (distance 2d) would receive: Friis, Pt Gt Gr lambda^2 R / ((4 pi)^2 (2d)^2)."""
    d = 3.0
    settings = TraceSettings(angular_step_deg=0.2, az_fov_deg=(-30, 30), el_fov_deg=(-30, 30),
                             power_floor_db=None, diffuse_fraction=0.0)
    paths = trace_paths(Scene((plate(0, d, 4.0),)), RIG, POSE, settings)
    a = RIG.antenna
    g = 10 ** ((a.tx_gain_dbi + a.rx_gain_dbi) / 10)
    from rimr.simulator.scene.materials import get_material
    refl = float(get_material("metal").reflectance(np.array(1.0), RIG.chirp.start_freq_hz))
    expected = RIG.receiver.tx_power_w * g * RIG.chirp.wavelength_m ** 2 * refl / ((4 * math.pi) ** 2 * (2 * d) ** 2)
    # the returns come from within a few lobe widths of boresight, where the pattern is within 1 %
    assert abs(10 * math.log10(total_power(paths) / expected)) < 0.1


def test_scenario_from_a_toml_file(tmp_path):
    from rimr.simulator.scene.scenarios import load_scenario
    path = tmp_path / "wet-road.toml"
    path.write_text('base = "cars"\nground_material = "concrete"\nyaw_step_deg = 10.0\n')
    cfg = load_scenario(path)
    assert (cfg.name, cfg.ground_material, cfg.yaw_step_deg, cfg.ground) == ("wet-road", "concrete", 10.0, True)
    path.write_text('base = "cars"\nground_material = "lava"\n')
    with pytest.raises(RimrError, match="lava"):
        load_scenario(path)
    path.write_text("base = \n")
    with pytest.raises(RimrError, match="not valid TOML"):
        load_scenario(path)


def test_ground_speckle_is_shared_between_views():
    """The ground lies on z = 0; speckle cells are centred on multiples of the cell size, so a ground
    point's cell does not hang on the last bit of its z and two radars see the same phase."""
    scene = Scene((make_ground(1000, "asphalt", (12, 12)),), speckle_seed=3)
    diffuse = TraceSettings(angular_step_deg=0.2, az_fov_deg=(-20, 20), el_fov_deg=(-40, -5),
                            power_floor_db=None, diffuse_fraction=1.0, max_bounces=1)
    poses = [look_at([3.0, 0.0, 1.25], [0.0, 0.0, 0.0]), look_at([0.0, 3.0, 1.25], [0.0, 0.0, 0.0])]
    phases = []
    for pose in poses:
        paths = trace_paths(scene, RIG, pose, diffuse)
        world = transform_points(pose, paths.last_m)
        assert np.max(np.abs(world[:, 2])) < 1e-6  # ground returns only
        cell = np.floor(world / diffuse.speckle_cell_m + 0.5).astype(int)
        phases.append({(t, *c): ph for t, c, ph in zip(paths.triangle_id, cell, np.angle(paths.amplitude))})
    shared = set(phases[0]) & set(phases[1])
    assert len(shared) > 20
    diff = np.array([np.angle(np.exp(1j * (phases[0][k] - phases[1][k]))) for k in shared])
    assert np.max(np.abs(diff)) < 1e-9
