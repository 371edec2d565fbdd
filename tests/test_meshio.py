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
