"""Procedural assets: car dimensions against real vehicles, part layout, glass on the body, wheels in
their arches, determinism, the shipped files, the L-box, the flag robot and `rimr-sim assets`."""
from __future__ import annotations

import io
import tomllib
from pathlib import Path

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from rimr.cli.sim import cli, main
from rimr.simulator.scene.cars import CAR_TYPES, car_types, glb_bytes, make_car
from rimr.simulator.errors import RimrError
from rimr.simulator.scene.lbox import LBOX_SIZE_M, make_flag_robot, make_lbox
from rimr.simulator.scene.meshio import load_mesh, read_sidecar

REPO = Path(__file__).resolve().parents[1]

#: envelopes of production cars of each class [m] (length, width w/o mirrors, height, wheelbase),
#: written independently of the generator's own ranges: e.g. sedan Camry 4.88 x 1.84 x 1.45, 2.83;
#: hatchback Golf 4.28 x 1.79 x 1.46, 2.63; suv RAV4 4.60 x 1.86 x 1.69, 2.69; pickup Hilux 5.33 x
#: 1.86 x 1.82, 3.09 .. F-150 5.89 x 2.03 x 1.96, 3.68; van Transit Custom 5.05 x 1.99 x 1.98, 2.93 ..
#: 3.30; coupe BMW 4 series 4.77 x 1.85 x 1.38, 2.85; wagon Passat 4.89 x 1.83 x 1.51, 2.79;
#: sports 911 4.52 x 1.85 x 1.30, 2.45
REAL = {
    "sedan": ((4.5, 5.0), (1.75, 1.90), (1.38, 1.52), (2.65, 2.95)),
    "hatchback": ((3.9, 4.45), (1.68, 1.82), (1.40, 1.55), (2.45, 2.70)),
    "suv": ((4.5, 5.0), (1.82, 1.98), (1.60, 1.85), (2.65, 2.95)),
    "pickup": ((5.3, 5.9), (1.80, 2.05), (1.75, 2.00), (3.0, 3.8)),
    "van": ((5.0, 5.4), (1.90, 2.10), (1.88, 2.12), (2.9, 3.5)),
    "coupe": ((4.4, 4.9), (1.78, 1.92), (1.30, 1.45), (2.6, 2.9)),
    "wagon": ((4.6, 5.0), (1.78, 1.90), (1.43, 1.55), (2.7, 2.95)),
    "sports": ((4.25, 4.6), (1.82, 1.97), (1.15, 1.30), (2.35, 2.65)),
}
PARTS = {"body", "glass_front", "glass_rear", "glass_side_l", "glass_side_r", "wheel_fl", "wheel_fr",
         "wheel_rl", "wheel_rr", "mirror_l", "mirror_r", "window_seals", "interior_dashboard", "interior_seats"}
SEEDS = (0, 1, 2)


def _cars(open_windows: bool = True):
    return [(t, s, make_car(t, s, open_windows=open_windows)) for t in car_types() for s in SEEDS]


@pytest.fixture(scope="module")
def cars():
    return _cars()


@pytest.fixture(scope="module")
def closed_cars():
    """The same cars with the body a closed shell behind the glass (no window openings)."""
    return _cars(open_windows=False)


def _wheel_centre(g: trimesh.Trimesh) -> np.ndarray:
    return g.bounds.mean(axis=0)


def test_types_match_the_brief():
    assert car_types() == ["sedan", "hatchback", "suv", "pickup", "van", "coupe", "wagon", "sports"]
    assert set(REAL) == set(CAR_TYPES)


def test_dimensions_inside_real_vehicle_ranges_and_equal_to_spec(cars):
    for t, seed, scene in cars:
        spec = scene.metadata["rimr_car"]
        body = scene.geometry["body"]
        length, width = body.extents[0], body.extents[1]
        height = max(g.bounds[1, 2] for g in scene.geometry.values())
        xf = _wheel_centre(scene.geometry["wheel_fl"])[0]
        xr = _wheel_centre(scene.geometry["wheel_rl"])[0]
        measured = (length, width, height, xf - xr)
        for value, (lo, hi), key in zip(measured, REAL[t], ("length", "width", "height", "wheelbase")):
            assert lo <= value <= hi, f"{t} seed {seed}: {key} {value:.3f} m outside [{lo}, {hi}]"
        np.testing.assert_allclose(measured, [spec["length_m"], spec["width_m"], spec["height_m"],
                                              spec["wheelbase_m"]], atol=1e-3, err_msg=f"{t} seed {seed}")
        # ground clearance: underbody between the arches
        r_arch = spec["wheel_radius_m"] + spec["arch_gap_m"]
        v = body.vertices
        mid = (v[:, 0] < xf - r_arch - 0.05) & (v[:, 0] > xr + r_arch + 0.05)
        assert abs(v[mid, 2].min() - spec["clearance_m"]) < 2e-3
        assert 0.09 <= spec["clearance_m"] <= 0.30
        # centred in x and y
        np.testing.assert_allclose(body.bounds.mean(axis=0)[:2], 0.0, atol=1e-6)


def test_parts_named_closed_and_sized(cars, closed_cars):
    for (t, seed, scene), (_, _, closed) in zip(cars, closed_cars):
        assert set(scene.geometry) == PARTS, t
        shell = closed.geometry["body"]
        assert shell.is_watertight and shell.is_winding_consistent and shell.volume > 0, t
        body = scene.geometry["body"]
        assert body.is_winding_consistent and not body.is_watertight, t  # open at the windows
        for name in ("wheel_fl", "wheel_fr", "wheel_rl", "wheel_rr", "mirror_l", "mirror_r",
                     "interior_dashboard", "interior_seats"):
            g = scene.geometry[name]
            assert g.is_winding_consistent and g.volume > 0, f"{t} {name}"
        for name in ("interior_dashboard", "interior_seats"):  # inside the cabin, clear of the shell
            assert shell.contains(scene.geometry[name].vertices).all(), f"{t} seed {seed} {name}"
        assert scene.geometry["glass_side_l"].vertices[:, 1].min() > 0.5
        assert scene.geometry["glass_side_r"].vertices[:, 1].max() < -0.5
        tris = sum(len(g.faces) for g in scene.geometry.values())
        assert 3000 < tris < 12000, f"{t}: {tris} triangles"
        # a pickup has an open bed: a vertical ray down behind the cab meets the bed floor well below
        # the rails; everyone else's rear deck is the top of the body there
        if t == "pickup":
            spec = scene.metadata["rimr_car"]
            x_bed = -spec["length_m"] / 2 + 0.6 * spec["deck_length_m"]
            loc, _, _ = body.ray.intersects_location([[x_bed, 0.0, 3.0]], [[0.0, 0.0, -1.0]])
            z_top = loc[:, 2].max()
            assert z_top < spec["deck_frac"] * spec["height_m"] - 0.2


def test_wheels_on_the_ground_at_the_wheelbase_and_in_their_arches(cars):
    for t, seed, scene in cars:
        spec = scene.metadata["rimr_car"]
        body = scene.geometry["body"]
        r, tw = spec["wheel_radius_m"], spec["tyre_width_m"]
        centres = {n: _wheel_centre(scene.geometry[n]) for n in ("wheel_fl", "wheel_fr", "wheel_rl", "wheel_rr")}
        for name, c in centres.items():
            g = scene.geometry[name]
            assert abs(g.bounds[0, 2]) < 1e-9, f"{t} {name} does not touch the ground"
            np.testing.assert_allclose(g.extents[[0, 2]], 2 * r, atol=1e-9)
            assert not body.contains(g.vertices).any(), f"{t} {name} cuts into the body"
            # right above the tread: the wheel-arch roof, within the arch gap
            y_tread = c[1] - np.sign(c[1]) * 0.3 * tw
            loc, _, _ = body.ray.intersects_location([[c[0], y_tread, 2 * r + 1e-3]], [[0.0, 0.0, 1.0]])
            assert len(loc) and loc[:, 2].min() - 2 * r < spec["arch_gap_m"] + 0.01, f"{t} {name}"
            # just outside the arch the sill hangs lower than the tyre top: the wheel sits inside the arch
            x_out = c[0] + np.sign(c[0]) * (r + spec["arch_gap_m"] + 0.03)
            loc, _, _ = body.ray.intersects_location([[x_out, y_tread, 0.0]], [[0.0, 0.0, 1.0]])
            assert loc[:, 2].min() < 2 * r - 0.1, f"{t} {name}"
        assert abs(centres["wheel_fl"][0] - centres["wheel_rl"][0] - spec["wheelbase_m"]) < 1e-9
        np.testing.assert_allclose(centres["wheel_fl"] * [1, -1, 1], centres["wheel_fr"], atol=1e-9)


def test_glass_lies_just_proud_of_the_body(closed_cars):
    """From every glass triangle, along its outward normal back into the car, the closed body shell
    is 0..12 mm behind the glass (4 mm nominal)."""
    for t, seed, scene in closed_cars:
        body = scene.geometry["body"]
        for name in ("glass_front", "glass_rear", "glass_side_l", "glass_side_r"):
            g = scene.geometry[name]
            n = g.face_normals
            origin = g.triangles_center + 0.05 * n
            loc, idx, _ = body.ray.intersects_location(origin, -n, multiple_hits=False)
            assert len(idx) == len(n), f"{t} {name}: glass not backed by body"
            gap = np.linalg.norm(loc - origin[idx], axis=1) - 0.05
            assert gap.min() > 0.0, f"{t} seed {seed} {name}: glass sunk {gap.min() * 1e3:.1f} mm into the body"
            assert gap.max() < 0.012, f"{t} seed {seed} {name}: glass {gap.max() * 1e3:.1f} mm off the body"
            # facing outward: the normal points away from the body's centre line
            assert np.mean(np.sum(n * (g.triangles_center - [0, 0, 0.5]), axis=1) > 0) > 0.95


def test_windows_open_into_the_cabin_and_leave_no_gap(cars):
    """Rays from outside at the cabin: none reaches an interior part without crossing glass (no gap
    between the window openings and the glass), while most rays through the glass fly on past where
    the body used to be (the openings cover the windows)."""
    rng = np.random.default_rng(0)
    for t, seed, scene in cars:
        if seed:
            continue
        names = list(scene.geometry)
        whole = trimesh.util.concatenate([scene.geometry[n] for n in names])
        owner = np.repeat(np.arange(len(names)), [len(scene.geometry[n].faces) for n in names])
        seats = scene.geometry["interior_seats"]
        aim = seats.sample(3000, seed=1) if "seed" in seats.sample.__code__.co_varnames else seats.sample(3000)
        d = rng.normal(size=(len(aim), 3))
        d[:, 2] = np.abs(d[:, 2]) * 0.5  # from above the horizon, as a radar or camera would
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        origin = aim + 6.0 * d
        tri = whole.ray.intersects_first(origin, -d)
        first = np.array([names[owner[i]] if i >= 0 else "" for i in tri])
        assert not np.isin(first, ["interior_seats", "interior_dashboard"]).any(), \
            f"{t}: an interior part seen through a gap beside the glass"
        body = scene.geometry["body"]
        for name in ("glass_front", "glass_rear", "glass_side_l"):
            g = scene.geometry[name]
            n, c = g.face_normals, g.triangles_center
            loc, idx, _ = body.ray.intersects_location(c - 0.001 * n, -n, multiple_hits=False)
            gap = np.full(len(c), np.inf)
            gap[idx] = np.linalg.norm(loc - c[idx], axis=1)
            backed = np.average(gap < 0.015, weights=g.area_faces)
            assert backed < (0.35 if "side" in name else 0.10), f"{t} {name}: {backed:.0%} of the glass backed by body"


def test_deterministic_and_seed_dependent():
    for t in ("sedan", "pickup"):
        sa, sc = make_car(t, 7), make_car(t, 8)
        a, b, c = glb_bytes(sa), glb_bytes(make_car(t, 7)), glb_bytes(sc)
        assert a == b
        assert a != c
        assert np.abs(sa.geometry["body"].extents - sc.geometry["body"].extents).max() > 1e-3


def test_glb_round_trip_keeps_names_and_sizes():
    scene = make_car("wagon", 3)
    back = trimesh.load(io.BytesIO(glb_bytes(scene)), file_type="glb", force="scene")
    assert list(back.geometry) == list(scene.geometry)
    for name, g in scene.geometry.items():
        np.testing.assert_allclose(back.geometry[name].bounds, g.bounds, atol=1e-5)
        assert len(back.geometry[name].faces) == len(g.faces)
    assert back.metadata["rimr_car"]["car_type"] == "wagon"


def test_unknown_type_is_a_one_line_error():
    with pytest.raises(RimrError, match="unknown car type 'truck'.*sedan"):
        make_car("truck", 0)


def test_shipped_cars_and_lbox_are_what_the_generator_makes_now(tmp_path):
    runner = CliRunner()
    res = runner.invoke(cli, ["assets", "cars", "--count", "8", "--seed", "0", "--out", str(tmp_path / "cars")])
    assert res.exit_code == 0, res.output
    res = runner.invoke(cli, ["assets", "lbox", "--out", str(tmp_path / "lbox")])
    assert res.exit_code == 0, res.output
    for sub in ("cars", "lbox"):
        made = sorted(p.name for p in (tmp_path / sub).iterdir())
        shipped = REPO / "assets" / sub
        for name in made:
            assert (shipped / name).read_bytes() == (tmp_path / sub / name).read_bytes(), \
                f"assets/{sub}/{name} differs from what the generator makes now; regenerate it"
    assert sorted(p.stem for p in (REPO / "assets" / "cars").glob("*.glb")) == sorted(car_types())
    for p in (REPO / "assets" / "cars").glob("*.glb"):
        assert p.stat().st_size < 300_000


def test_shipped_cars_load_through_the_sidecar():
    folder = REPO / "assets" / "cars"
    entries = read_sidecar(folder)
    assert [e["category"] for e in entries.values()] == car_types()
    asset = load_mesh(folder / "pickup.glb")
    mats = {p.name: p.material for p in asset.parts}
    assert mats["body"] == "metal" and mats["glass_front"] == "glass" and mats["wheel_rr"] == "rubber"
    assert mats["mirror_l"] == "metal"
    lbox = load_mesh(REPO / "assets" / "lbox" / "lbox.glb")
    assert {p.material for p in lbox.parts} == {"cardboard"}
    np.testing.assert_allclose(lbox.extents_m, LBOX_SIZE_M, atol=1e-3)


def test_lbox_is_the_papers_box():
    g = make_lbox().geometry["lbox"]
    np.testing.assert_allclose(g.extents, [0.95, 0.73, 0.59], atol=1e-3)
    np.testing.assert_allclose(g.bounds.mean(axis=0)[:2], 0.0, atol=1e-9)
    assert abs(g.bounds[0, 2]) < 1e-12
    assert g.is_watertight and g.is_winding_consistent
    # the L: full block minus the front step's missing corner (55 % of the length, upper half)
    expected = 0.95 * 0.73 * 0.59 * (1 - 0.55 * 0.5)
    assert abs(g.volume - expected) < 1e-9
    with pytest.raises(RimrError, match="L-box"):
        make_lbox(step_length_frac=1.2)


def test_flag_robot_sizes_and_parts():
    for seed in range(5):
        scene = make_flag_robot(np.random.default_rng(seed))
        assert {"robot", "pole", "flag", "wheel_fl", "wheel_fr", "wheel_rl", "wheel_rr"} == set(scene.geometry)
        robot = trimesh.util.concatenate([scene.geometry[n] for n in scene.geometry if n in
                                          ("robot", "wheel_fl", "wheel_fr", "wheel_rl", "wheel_rr")])
        assert 0.36 <= robot.extents[0] <= 0.44 and 0.28 <= robot.extents[1] <= 0.40
        assert 0.22 <= robot.extents[2] <= 0.27 and abs(robot.bounds[0, 2]) < 1e-9
        pole = scene.geometry["pole"]
        assert 1.5 <= pole.extents[2] <= 1.8
        assert abs(pole.bounds[0, 2] - scene.geometry["robot"].bounds[1, 2]) < 1e-9  # stands on the robot
        flag = scene.geometry["flag"]
        normal = flag.face_normals[np.argmax(flag.area_faces)]
        assert abs(normal[2]) < 1e-9 and np.ptp(flag.vertices @ normal) < 0.01  # a flat, upright panel
        assert 0.27 <= flag.extents[2] <= 0.33
        assert 0.36 * np.cos(np.radians(30)) - 1e-9 <= np.hypot(flag.extents[0], flag.extents[1]) <= 0.45
        assert flag.bounds[1, 2] <= pole.bounds[1, 2] + 1e-9
    a, b = make_flag_robot(np.random.default_rng(1)), make_flag_robot(np.random.default_rng(1))
    assert glb_bytes(a) == glb_bytes(b)


def test_cli_cars_types_naming_overwrite(tmp_path):
    runner = CliRunner()
    out = tmp_path / "more"
    res = runner.invoke(cli, ["assets", "cars", "--count", "3", "--seed", "5", "--types", "suv,van", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in out.iterdir()) == ["meshes.toml", "suv_0000.glb", "suv_0002.glb", "van_0001.glb"]
    side = tomllib.loads((out / "meshes.toml").read_text())
    assert side["van_0001"] == {"file": "van_0001.glb", "category": "van", "scale_to_m": 1.0, "up": "z",
                                "forward": "x", "material": "metal",
                                "materials": {"glass": "glass", "wheel": "rubber", "window_seals": "rubber",
                                              "interior_seats": "upholstery", "interior_dashboard": "plastic"}}
    assert "--types suv,van" in (out / "meshes.toml").read_text()
    # a non-empty folder is refused, nothing touched
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    res = runner.invoke(cli, ["assets", "cars", "--count", "1", "--out", str(out)])
    assert res.exit_code != 0 and isinstance(res.exception, RimrError) and "--overwrite" in str(res.exception)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    # --overwrite replaces the meshes, drops ones the old sidecar listed, keeps other files
    (out / "README.md").write_text("notes")
    res = runner.invoke(cli, ["assets", "cars", "--count", "2", "--seed", "5", "--types", "suv,van",
                              "--out", str(out), "--overwrite"])
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in out.iterdir()) == ["README.md", "meshes.toml", "suv.glb", "van.glb"]


@pytest.mark.parametrize("args, words", [
    (["--count", "0"], "--count must be >= 1"),
    (["--types", "sedan,truck"], "unknown car type(s) truck"),
    (["--seed", "-1"], "--seed must be >= 0"),
])
def test_cli_bad_arguments_are_one_line_errors(tmp_path, capsys, args, words):
    out = tmp_path / "x"
    with pytest.raises(SystemExit) as exc:
        main(["assets", "cars", "--out", str(out), *args])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0], err
    assert not out.exists()
