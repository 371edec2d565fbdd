"""Radar tracer mechanics: presets, fan, determinism and threads, occlusion, incoherent power,
image theory, scenarios. The coherent known answers (plates, spheres, corners, ground, glass) are in
test_scattering.py."""
import math

import numpy as np
import pytest

from rimr.simulator.errors import RimrError
from rimr.simulator.geometry import look_at
from rimr.simulator.radar.paths import KIND_DIFFUSE, KIND_EDGE, KIND_PO
from rimr.simulator.radar.rig import load_rig
from rimr.simulator.scene.scene import Scene, SceneObject, box_part, make_ground, quad_part
from rimr.simulator.trace.tracer import (TraceSettings, fan_bands, scattering_model, sweep_centre_frequency_hz,
                                         trace_paths, trace_settings)

RIG = load_rig("iwr6843isk")
EYE = np.array([0.0, 0.0, 1.0])
POSE = look_at(EYE, [10.0, 0.0, 1.0])  # boresight along world +x
NARROW = TraceSettings(angular_step_deg=0.1, az_fov_deg=(-15, 15), el_fov_deg=(-15, 15), prune_db=None, edges=False)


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


def coherent(paths):
    """The paths' sum at the sweep centre for the array's phase centre."""
    k = 2 * math.pi * sweep_centre_frequency_hz(RIG) / 299_792_458.0
    length = np.linalg.norm(paths.first_m, axis=1) + paths.interior_m + np.linalg.norm(paths.last_m, axis=1)
    return np.sum(paths.amplitude * np.exp(1j * k * length))


def test_tilted_plate_is_at_least_20_db_weaker():
    facing = abs(coherent(trace_paths(Scene((plate(0, 4.0, 0.5),)), RIG, POSE, NARROW)))
    tilted = abs(coherent(trace_paths(Scene((plate(0, 4.0, 0.5, yaw_deg=30.0),)), RIG, POSE, NARROW)))
    assert tilted > 0 and 20 * math.log10(facing / tilted) >= 20.0


def test_corner_reflector_returns_strongly_off_normal():
    """Turned 15 degrees, a square trihedral's triple bounce drops as image-theory PO says (a few
    dB: its 3 dB beamwidth is about 30 degrees) and stays far above a plate of its aperture."""
    import po_reference as ref
    from corners import trihedral, world_faces

    def corner(yaw):
        return trihedral(4.0, 0.1, yaw_deg=yaw)

    def drop(peaks):
        return 20 * math.log10(peaks[0] / peaks[1])
    faces = [world_faces(corner(y)) for y in (0.0, 15.0)]
    want = drop([ref.range_peak(ref.corner_paths(RIG, POSE, f, 3, n=300), RIG) for f in faces])
    traced = [trace_paths(Scene((corner(y),)), RIG, POSE, NARROW) for y in (0.0, 15.0)]
    got = drop([ref.range_peak(p.select(p.bounces == 3), RIG) for p in traced])
    assert 1.0 < want < 6.0 and abs(got - want) < 1.0, (got, want)
    flat = trace_paths(Scene((plate(0, 4.0, 0.13, yaw_deg=15.0),)), RIG, POSE, NARROW)
    assert 20 * math.log10(ref.range_peak(traced[1], RIG) / ref.range_peak(flat, RIG)) > 20.0


def test_large_metal_plate_returns_like_its_image_source():
    """A mirror much larger than its Fresnel zone sends back what a radar at its mirror image
    (distance 2d) would receive: Friis, Pt Gt Gr lambda^2 / ((4 pi)^2 (2d)^2)."""
    d = 3.0
    settings = TraceSettings(angular_step_deg=0.2, az_fov_deg=(-35, 35), el_fov_deg=(-35, 35), edges=False,
                             diffuse=False)
    paths = trace_paths(Scene((plate(0, d, 4.0),)), RIG, POSE, settings)
    a = RIG.antenna
    g = 10 ** ((a.tx_gain_dbi + a.rx_gain_dbi) / 10)
    lam = 299_792_458.0 / sweep_centre_frequency_hz(RIG)
    expected = RIG.receiver.tx_power_w * g * lam ** 2 / ((4 * math.pi) ** 2 * (2 * d) ** 2)
    # the plate's edges add their own (far weaker) returns; the Fresnel zone is a few cm wide
    assert abs(10 * math.log10(abs(coherent(paths)) ** 2 / expected)) < 0.5


def test_occluded_object_is_not_seen():
    blocker = plate(1, 3.0, 2.0)
    hidden = plate(0, 5.0, 0.5)
    paths = trace_paths(Scene((hidden, blocker)), RIG, POSE, NARROW)
    assert np.any(paths.object_id == 1) and not np.any(paths.object_id == 0)
    assert np.any(trace_paths(Scene((hidden,)), RIG, POSE, NARROW).object_id == 0)


def test_diffuse_power_does_not_depend_on_ray_density():
    scene = Scene((plate(0, 4.0, 0.5, yaw_deg=30.0, material="concrete"),), speckle_seed=5)
    powers = []
    for step in (0.4, 0.2, 0.1):
        paths = trace_paths(scene, RIG, POSE, TraceSettings(angular_step_deg=step, az_fov_deg=(-15, 15),
                                                            el_fov_deg=(-15, 15), prune_db=None, edges=False))
        diffuse = (paths.kind & KIND_DIFFUSE) != 0
        powers.append(np.sum(np.abs(paths.amplitude[diffuse]) ** 2))
    assert max(powers) / min(powers) < 1.05, powers


def test_fan_covers_the_field_of_view_and_reaches_the_radars_foot():
    s = TraceSettings(angular_step_deg=1.0)
    bands = fan_bands(s)
    assert [round(math.degrees(b.el0)) for b in bands] == [-90, -25]
    omega = sum(b.solid_angle(0, np.arange(b.n_el)).sum() * b.n_az for b in bands)
    expected = math.radians(120) * (math.sin(math.radians(40)) + 1.0)
    assert abs(omega - expected) < 1e-9
    dirs = np.concatenate([b.directions(0, *np.meshgrid(np.arange(b.n_az + 1), np.arange(b.n_el + 1)))
                           .reshape(-1, 3) for b in bands])
    assert np.allclose(np.linalg.norm(dirs, axis=1), 1.0) and dirs[:, 1].max() > 0.999  # straight down


def test_ground_at_the_radars_foot_returns_at_the_radars_height():
    scene = Scene((make_ground(1000, "asphalt", (12, 12)),), speckle_seed=1)
    pose = look_at([0, 0, 1.25], [5, 0, 1.25])
    paths = trace_paths(scene, RIG, pose, trace_settings("draft", edges=False, diffuse=False))
    near = np.linalg.norm(paths.last_m, axis=1) < 1.3
    assert near.any()  # the specular return from below the radar, at 1.25 m
    length = np.linalg.norm(paths.first_m, axis=1) + paths.interior_m + np.linalg.norm(paths.last_m, axis=1)
    strongest = np.argmax(np.abs(paths.amplitude) * near)
    assert abs(length[strongest] / 2 - 1.25) < 0.05


def test_same_inputs_same_bytes_and_threads_do_not_change_them(monkeypatch):
    box = SceneObject(0, "box", (box_part("body", (4.0, 1.8, 1.4), "metal", (0, 0, 0.7)),))
    scene = Scene((box, make_ground(1000, "asphalt", (24, 24))), speckle_seed=9)
    pose = look_at([5.0, 0, 1.25], [0, 0, 1.25])
    settings = trace_settings("draft", az_fov_deg=(-30, 30), el_fov_deg=(-40, 20))
    runs = []
    for threads in ("1", "2", "2"):
        monkeypatch.setenv("RIMR_RAY_THREADS", threads)
        runs.append(trace_paths(scene, RIG, pose, settings))
    assert len(runs[0]) > 1000
    for field in ("first_m", "last_m", "interior_m", "amplitude", "triangle_id", "bounces", "kind"):
        assert getattr(runs[0], field).tobytes() == getattr(runs[1], field).tobytes() == \
            getattr(runs[2], field).tobytes()
    kinds = np.bitwise_or.reduce(runs[0].kind)
    assert kinds & KIND_PO and kinds & KIND_DIFFUSE and kinds & KIND_EDGE
    other = trace_paths(Scene(scene.objects, speckle_seed=10), RIG, pose, settings)
    assert other.amplitude.tobytes() != runs[0].amplitude.tobytes()  # a new speckle draw


def test_settings_presets_model_record_and_validation():
    assert [trace_settings(p).angular_step_deg for p in ("draft", "default", "high")] == [0.5, 0.25, 0.125]
    # the presets share their physics (so they converge to one answer) and differ in discretisation
    physics = ("max_bounces", "diffuse", "edges", "prune_db", "max_range_m", "az_fov_deg", "el_fov_deg")
    for p in ("draft", "high"):
        assert all(getattr(trace_settings(p), f) == getattr(trace_settings("default"), f) for f in physics), p
    assert trace_settings("draft").max_bounces == 3  # a trihedral's triple bounce at every preset
    assert trace_settings("high", edges=False).edges is False
    model = scattering_model(RIG, trace_settings("default"))
    assert model["model"] == "sbr-po" and model["settings"]["angular_step_deg"] == 0.25
    assert model["materials"]["glass"]["thickness_m"] > 0 and abs(model["frequency_hz"] - 61.875e9) < 1e6
    with pytest.raises(KeyError, match="draft"):
        trace_settings("ultra")
    with pytest.raises(RimrError, match="max_bounces"):
        TraceSettings(max_bounces=0)
    with pytest.raises(RimrError, match="el_fov_deg"):
        TraceSettings(el_fov_deg=(10, -10))
    with pytest.raises(RimrError, match="refine_size_m"):
        TraceSettings(refine_size_m=0.0)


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
    seen = [np.any(trace_paths(scene, RIG, pose, TraceSettings(angular_step_deg=0.5, max_bounces=1, edges=False)).object_id
                   == CLUTTER_ID0) for pose in rig.views.poses()]
    assert any(seen)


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
