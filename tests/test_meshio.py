"""Mesh loading: formats, sidecar units/axes/materials, overrides, size checks, bad files."""
from pathlib import Path

import numpy as np
import pytest
import trimesh

from rimr.simulator.errors import RimrError
from rimr.simulator.scene.materials import fresnel_reflectance, get_material, material_names
from rimr.simulator.scene.meshio import assign_material, axes_rotation, list_meshes, load_mesh, read_sidecar

CARS = Path(__file__).resolve().parents[1] / "assets" / "cars"


def _file_car(tmp_path, name="car.obj"):
    """A 4.5 x 1.8 x 1.4 m box in millimetres, stored y-up, length along file z, offset from 0."""
    box = trimesh.creation.box((1800.0, 1400.0, 4500.0))  # file x = width, y = height, z = length
    box.apply_translation((100.0, 900.0, -50.0))
    path = tmp_path / name
    box.export(path)
    return path


def test_sidecar_units_and_axes_normalise_to_world(tmp_path):
    path = _file_car(tmp_path)
    (tmp_path / "meshes.toml").write_text(
        '[boxcar]\nfile = "car.obj"\ncategory = "sedan"\nscale_to_m = 0.001\nup = "y"\nforward = "z"\n')
    asset = load_mesh(path)
    assert asset.name == "boxcar" and asset.category == "sedan"
    assert np.allclose(asset.extents_m, [4.5, 1.8, 1.4], atol=1e-9)
    lo, hi = asset.bounds_m
    assert np.allclose((lo + hi)[:2], 0.0, atol=1e-9) and abs(lo[2]) < 1e-12
    assert list_meshes(tmp_path) == [path]


def test_axes_rotation_is_proper_and_maps_forward_and_up():
    for up, fwd in (("y", "z"), ("z", "y"), ("-x", "z"), ("z", "-x")):
        r = axes_rotation(up, fwd)
        assert np.isclose(np.linalg.det(r), 1.0) and np.allclose(r @ r.T, np.eye(3))
        sign = lambda a: -1.0 if a.startswith("-") else 1.0  # noqa: E731
        unit = lambda a: sign(a) * np.eye(3)["xyz".index(a[-1])]  # noqa: E731
        assert np.allclose(r @ unit(fwd), [1, 0, 0]) and np.allclose(r @ unit(up), [0, 0, 1])
    with pytest.raises(RimrError, match="different axes"):
        axes_rotation("z", "-z")


@pytest.mark.parametrize("ext", ["stl", "ply", "off", "glb"])
def test_formats_load_the_same_object(tmp_path, ext):
    box = trimesh.creation.box((4.0, 1.7, 1.5))
    path = tmp_path / f"box.{ext}"
    box.export(path)
    # glTF's default axes are y up / z forward; state ours so that every format reads alike
    asset = load_mesh(path, category="car", up="z", forward="x")
    assert np.allclose(asset.extents_m, [4.0, 1.7, 1.5], atol=1e-5)


def test_caller_overrides_beat_the_sidecar_and_size_check_hints_the_scale(tmp_path):
    path = _file_car(tmp_path)
    (tmp_path / "meshes.toml").write_text('[boxcar]\nfile = "car.obj"\ncategory = "sedan"\nup = "y"\n'
                                          'forward = "z"\n')
    with pytest.raises(RimrError, match=r"car.obj: 4500.0 m long for a sedan .*scale_to_m = 0.001 \(mm\)"):
        load_mesh(path)
    assert load_mesh(path, scale_to_m=0.001).extents_m[0] == pytest.approx(4.5)
    generic = load_mesh(path, scale_to_m=0.001, category="sculpture", forward="x")  # 1.8 m long
    assert generic.extents_m[0] == pytest.approx(1.8)


def test_materials_by_longest_prefix_from_sidecar(tmp_path):
    scene = trimesh.Scene()
    scene.add_geometry(trimesh.creation.box((4.0, 1.8, 1.2)), node_name="body", geom_name="body")
    scene.add_geometry(trimesh.creation.box((1.0, 1.6, 0.3)), node_name="glass_front", geom_name="gf")
    scene.add_geometry(trimesh.creation.box((1.0, 1.6, 0.3)), node_name="glass_tinted_rear", geom_name="gr")
    scene.add_geometry(trimesh.creation.cylinder(0.3, 0.2), node_name="wheel_fl", geom_name="w")
    scene.export(tmp_path / "parts.glb")
    (tmp_path / "meshes.toml").write_text(
        '[parts]\nfile = "parts.glb"\ncategory = "car"\nup = "z"\nforward = "x"\nmaterial = "metal"\n'
        'materials = { glass = "glass", glass_tinted = "concrete", wheel = "rubber" }\n')
    asset = load_mesh(tmp_path / "parts.glb")
    got = {p.name: p.material for p in asset.parts}
    assert got == {"body": "metal", "glass_front": "glass", "glass_tinted_rear": "concrete", "wheel_fl": "rubber"}
    assert assign_material(("X", "Windows"), "metal", {"window": "glass"}) == "glass"
    with pytest.raises(RimrError, match="unknown material 'unobtainium'"):
        load_mesh(tmp_path / "parts.glb", material="unobtainium")


def test_bad_files_name_the_file(tmp_path):
    with pytest.raises(RimrError, match="missing.obj: mesh file not found"):
        load_mesh(tmp_path / "missing.obj")
    broken = tmp_path / "broken.glb"
    broken.write_bytes(b"glTF\x02\x00\x00\x00garbage")
    with pytest.raises(RimrError, match="broken.glb"):
        load_mesh(broken)
    empty = tmp_path / "empty.obj"
    empty.write_text("# nothing here\n")
    with pytest.raises(RimrError, match="empty.obj"):
        load_mesh(empty)
    (tmp_path / "meshes.toml").write_text('[x]\nfile = "a.obj"\ncolour = "red"\n')
    with pytest.raises(RimrError, match=r"meshes.toml: unknown key\(s\) \['colour'\] in \[x\] \(known: "):
        read_sidecar(tmp_path)


def test_shipped_cars_load_with_their_sidecar():
    files = list_meshes(CARS)
    assert sorted(f.name for f in files) == sorted(f.name for f in CARS.glob("*.glb")) and len(files) == 8
    for path in files:
        asset = load_mesh(path)
        length, width, height = asset.extents_m
        assert 3.5 <= length <= 6.5 and 1.6 < width < length and 1.0 < height < 2.2, path.name
        assert abs(asset.bounds_m[0, 2]) < 1e-9
        assert {p.material for p in asset.parts} == {"metal", "glass", "rubber", "upholstery", "plastic"}


def test_a_car_in_centimetres_is_refused_with_the_scale_hint(tmp_path):
    """A car mesh stored in cm (as many downloaded models are): its sidecar's scale_to_m makes it a car;
    without the scale it is 400 m long and the message says what is missing."""
    from rimr.simulator.scene.cars import glb_bytes, make_car
    scene = make_car("sedan", seed=0)
    length = scene.metadata["rimr_car"]["length_m"]
    for geometry in scene.geometry.values():  # the parts sit at identity transforms
        geometry.apply_scale(100.0)
    (tmp_path / "car_cm.glb").write_bytes(glb_bytes(scene))
    (tmp_path / "meshes.toml").write_text('[car_cm]\nfile = "car_cm.glb"\ncategory = "sedan"\nscale_to_m = 0.01\n'
                                          'up = "z"\nforward = "x"\n')
    asset = load_mesh(tmp_path / "car_cm.glb")
    assert asset.extents_m[0] == pytest.approx(length, rel=1e-6)
    with pytest.raises(RimrError, match=rf"car_cm.glb: {100 * length:.1f} m long for a sedan .*scale_to_m = 0.01 \(cm\)"):
        load_mesh(tmp_path / "car_cm.glb", scale_to_m=1.0)


def test_car_front_points_along_x():
    asset = load_mesh(CARS / "sedan.glb")
    centre = {p.name: p.vertices.mean(axis=0) for p in asset.parts}
    assert centre["wheel_fl"][0] > 0.8 and centre["wheel_fl"][1] > 0.5  # front left: +x, +y (y left)
    assert centre["wheel_rr"][0] < -0.8 and centre["wheel_rr"][1] < -0.5


def test_fresnel_known_values_and_registry():
    # normal incidence: ((n - 1) / (n + 1))^2 for a lossless dielectric, both polarisations alike
    assert fresnel_reflectance(1.0, 4.0) == pytest.approx(1 / 9, rel=1e-12)
    # Brewster angle for eps = 4: r_TM = 0, so the average is |r_TE|^2 / 2
    cb = np.cos(np.arctan(2.0))
    r_te = (cb - np.sqrt(4 - (1 - cb ** 2))) / (cb + np.sqrt(4 - (1 - cb ** 2)))
    assert fresnel_reflectance(cb, 4.0) == pytest.approx(r_te ** 2 / 2, rel=1e-12)
    assert fresnel_reflectance(1e-6, 4.0) == pytest.approx(1.0, abs=1e-5)  # grazing
    metal = get_material("metal")
    assert metal.is_conductor and fresnel_reflectance(1.0, metal.complex_permittivity(60e9)) > 0.99
    assert {"metal", "glass", "rubber", "asphalt", "concrete", "cardboard"} <= set(material_names())
    with pytest.raises(KeyError, match="cardboard"):
        get_material("kryptonite")


# -- bad files, OBJ names, categories, upright, axes hints, material precedence, interior parts ---------
def test_an_obj_keeps_its_object_group_and_material_names_without_its_mtl(tmp_path):
    (tmp_path / "car.obj").write_text(
        "mtllib missing.mtl\no body\nv -2 -0.9 0\nv 2 -0.9 0\nv 2 0.9 0\nv -2 0.9 1.4\nusemtl Paint\nf 1 2 3 4\n"
        "o wheel_fl\nv 1 0.8 0\nv 1.5 0.8 0\nv 1 0.8 0.5\nusemtl Tire\nf -3 -2 -1\n"
        "g glass_front\nusemtl Clear\nf 5 6 7\n")
    asset = load_mesh(tmp_path / "car.obj", check_size=False)
    assert [p.names for p in asset.parts] == [("body", "Paint"), ("wheel_fl", "Tire"),
                                             ("wheel_fl", "glass_front", "Clear")]
    assert [len(p.faces) for p in asset.parts] == [2, 1, 1]  # the quad is a fan of two triangles


@pytest.mark.parametrize("text, words", [
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nv nan 1 1\nf 1 2 3\nf 1 2 4\n", "has a non-finite vertex (vertex 3"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 2 9\n", "line 5: face index outside 1..3"),
    ("v 0 0 zero\n", "line 1: could not convert string to float"),
    ("v 0 0 0\nv 1 0 0\nf 1 2\n", "line 3: a face needs at least 3 vertices"),
])
def test_a_broken_obj_names_the_file_and_the_line(tmp_path, text, words):
    (tmp_path / "bad.obj").write_text(text)
    with pytest.raises(RimrError, match="bad.obj: ") as exc:
        load_mesh(tmp_path / "bad.obj", check_size=False)
    assert words in str(exc.value) and "\n" not in str(exc.value)


def test_a_nan_vertex_in_a_glb_is_refused_not_dropped(tmp_path):
    box = trimesh.creation.box((4.0, 1.8, 1.4))
    vertices = np.array(box.vertices)
    vertices[3, 1] = np.nan
    trimesh.Trimesh(vertices, box.faces, process=False).export(tmp_path / "nan.glb")
    with pytest.raises(RimrError, match=r"nan.glb: part .* has a non-finite vertex \(vertex 3"):
        load_mesh(tmp_path / "nan.glb", up="z", forward="x")


def test_random_bytes_are_an_unreadable_file_not_an_install_problem(tmp_path):
    rng = np.random.default_rng(0)
    for name in ("noise.obj", "noise.stl", "noise.ply", "noise.glb"):
        (tmp_path / name).write_bytes(rng.integers(0, 256, 3000, dtype=np.uint8).tobytes())
        with pytest.raises(RimrError) as exc:
            load_mesh(tmp_path / name)
        text = str(exc.value)
        assert text.startswith(f"{tmp_path / name}: ") and "module" not in text.lower(), text


def _car_scene(car_type="sedan"):
    from rimr.simulator.scene.cars import make_car
    return make_car(car_type, seed=0)


def test_sizes_are_checked_in_length_width_and_height_per_class():
    from rimr.simulator.scene.meshio import SIZE_CLASSES, from_trimesh, size_class
    ambulance = trimesh.creation.box((7.5, 2.4, 2.9))  # a real type-III ambulance
    assert from_trimesh(ambulance, name="amb", category="ambulance").extents_m[0] == pytest.approx(7.5)
    for category in ("sedan", "suv", "pickup"):  # too long for a car or a pickup; a long van is that long
        with pytest.raises(RimrError, match="7.5 m long for a"):
            from_trimesh(ambulance, name="amb", category=category)
    assert from_trimesh(ambulance, name="amb", category="van")
    fire = trimesh.creation.box((10.5, 2.5, 3.3))
    assert size_class("fire-truck") == "truck" and from_trimesh(fire, name="f", category="fire-truck")
    with pytest.raises(RimrError, match=r"as loaded it fits class pickup, van: is the category right\?"):
        from_trimesh(trimesh.creation.box((5.7, 2.5, 1.9)), name="pickup", category="sedan")  # a pickup's width
    tall = trimesh.creation.box((4.5, 1.8, 9.5))  # the length is right, the height is not
    with pytest.raises(RimrError, match=r"9.5 m high for a sedan \(expected 0.9-2.1 m"):
        from_trimesh(tall, name="tall", category="sedan")
    assert {"car", "pickup", "van", "ambulance", "truck", "bus", "lbox", "generic"} == set(SIZE_CLASSES)


def test_the_size_hint_names_the_axes_and_unit_that_fit(tmp_path):
    """A z-up glb in centimetres (against glTF's y-up) read with glTF's axes: the hint names both the
    unit and the axes, not a unit that makes a car stand on its nose."""
    scene = _car_scene()
    for geometry in scene.geometry.values():
        geometry.apply_scale(100.0)
        geometry.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 0, 1]))  # length on y
    from rimr.simulator.scene.cars import glb_bytes
    (tmp_path / "zup.glb").write_bytes(glb_bytes(scene))
    with pytest.raises(RimrError) as exc:
        load_mesh(tmp_path / "zup.glb", category="sedan")
    text = str(exc.value)
    assert "for a sedan" in text and "scale_to_m = 0.01 (cm) and up = 'z', forward = 'y' would give 4.79 x" in text
    asset = load_mesh(tmp_path / "zup.glb", category="sedan", scale_to_m=0.01, up="z", forward="y")
    assert asset.extents_m[0] == pytest.approx(4.79, abs=0.01)
    with pytest.raises(RimrError, match=r"generic object \(no category given\).*cm 4.79 m.*name its category"):
        load_mesh(tmp_path / "zup.glb")


def test_a_generic_object_is_sized_by_its_largest_extent_not_its_forward_one():
    from rimr.simulator.scene.meshio import from_trimesh
    plate = trimesh.creation.box((0.02, 0.6, 0.5))  # a plate facing the radar: 2 cm along forward
    assert from_trimesh(plate, name="plate", category="generic").extents_m[0] == pytest.approx(0.02)
    with pytest.raises(RimrError, match=r"60.0 m wide for a generic object.*cm 0.6 m"):
        from_trimesh(trimesh.creation.box((0.02, 0.6, 0.5)).apply_scale(100.0), name="big", category="generic")
    with pytest.raises(RimrError, match=r"generic object"):
        from_trimesh(trimesh.creation.box((0.01, 0.02, 0.03)), name="crumb", category="generic")


def test_an_upside_down_vehicle_is_refused_by_its_wheels_or_its_roof():
    from rimr.simulator.scene.meshio import from_trimesh
    scene = _car_scene()
    assert from_trimesh(scene, name="car", category="sedan", up="z", forward="x")
    with pytest.raises(RimrError, match=r"upside down: its wheels sit at .* is up = 'z'\?"):
        from_trimesh(scene, name="car", category="sedan", up="-z", forward="x")
    one_piece = trimesh.util.concatenate(list(scene.dump()))  # no part names: the roof-vs-base rule
    assert from_trimesh(one_piece, name="car", category="sedan", up="z", forward="x")
    with pytest.raises(RimrError, match=r"looks upside down: its top is .* is up = 'z'\?"):
        from_trimesh(one_piece, name="car", category="sedan", up="-z", forward="x")


def test_the_sidecar_always_wins_over_the_scenario_rules(tmp_path):
    from rimr.simulator.scene.scenarios import load_scenario, part_material
    scene = trimesh.Scene()
    scene.add_geometry(trimesh.creation.box((4.0, 1.8, 1.2)), node_name="Black", geom_name="Black")
    scene.add_geometry(trimesh.creation.box((1.0, 1.6, 0.3)), node_name="Windows", geom_name="w")
    scene.add_geometry(trimesh.creation.cylinder(0.3, 0.2), node_name="tire_fl", geom_name="t")
    scene.add_geometry(trimesh.creation.cylinder(0.3, 0.2), node_name="Cop_FrontRightWheel_1", geom_name="w")
    scene.export(tmp_path / "police.glb")
    cars = load_scenario("cars")

    def materials(sidecar):
        (tmp_path / "meshes.toml").write_text('[police]\nfile = "police.glb"\ncategory = "police"\nup = "z"\n'
                                              'forward = "x"\n' + sidecar)
        asset = load_mesh(tmp_path / "police.glb", check_size=False)
        return {p.name: part_material(cars, p) for p in asset.parts}

    # no material in the sidecar: the rules name windows and tyres; body paint called "Black" stays metal
    # (rules match a word of a name: "Cop_FrontRightWheel_1" has the word "wheel")
    assert materials("") == {"Black": ("metal", "default"), "Windows": ("glass", "scenario cars rule 'window'"),
                             "tire_fl": ("rubber", "scenario cars rule 'tire'"),
                             "Cop_FrontRightWheel_1": ("rubber", "scenario cars rule 'wheel'")}
    # a sidecar prefix beats the rule for that part; the others still follow the rules
    got = materials('materials = { Windows = "concrete" }\n')
    assert got["Windows"] == ("concrete", "sidecar materials prefix") and got["tire_fl"][0] == "rubber"
    # a sidecar `material` names every part its prefixes do not
    got = materials('material = "metal"\nmaterials = { tire = "rubber" }\n')
    assert got == {"Black": ("metal", "sidecar material"), "Windows": ("metal", "sidecar material"),
                   "tire_fl": ("rubber", "sidecar materials prefix"),
                   "Cop_FrontRightWheel_1": ("metal", "sidecar material")}


def test_interior_parts_are_flagged_by_name_and_by_the_sidecar(tmp_path):
    scene = trimesh.Scene()
    scene.add_geometry(trimesh.creation.box((4.0, 1.8, 1.2)), node_name="body", geom_name="body")
    scene.add_geometry(trimesh.creation.box((0.5, 0.5, 0.5)), node_name="interior_seats", geom_name="s")
    scene.add_geometry(trimesh.creation.box((0.3, 1.0, 0.2)), node_name="Dash", geom_name="d")
    scene.export(tmp_path / "car.glb")
    (tmp_path / "meshes.toml").write_text('[car]\nfile = "car.glb"\ncategory = "car"\nup = "z"\nforward = "x"\n')
    assert {p.name: p.interior for p in load_mesh(tmp_path / "car.glb", check_size=False).parts} == \
        {"body": False, "interior_seats": True, "Dash": False}
    (tmp_path / "meshes.toml").write_text('[car]\nfile = "car.glb"\ncategory = "car"\nup = "z"\nforward = "x"\n'
                                          'interior = ["dash"]\n')
    assert {p.name: p.interior for p in load_mesh(tmp_path / "car.glb", check_size=False).parts} == \
        {"body": False, "interior_seats": True, "Dash": True}
    (tmp_path / "meshes.toml").write_text('[car]\nfile = "car.glb"\ninterior = "dash"\n')
    with pytest.raises(RimrError, match=r"\[car\] interior must be a list of part-name prefixes"):
        load_mesh(tmp_path / "car.glb")
