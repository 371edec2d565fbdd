"""rimr-sim meshes: a user's mesh folder checked before any generation, every mesh and check at once."""
import numpy as np
import trimesh

from rimr.cli.sim import main
from rimr.simulator.scene.cars import glb_bytes, make_car

from cli_runs import run_main


def test_meshes_reports_sizes_axes_parts_materials_and_every_verdict(tmp_path, capsys):
    folder = tmp_path / "mine"
    folder.mkdir()
    car = make_car("sedan", seed=0)
    seats = trimesh.creation.box((0.5, 0.5, 0.4))
    seats.apply_translation((0.0, 0.0, 0.7))  # inside the cabin
    car.add_geometry(seats, node_name="interior_seats", geom_name="interior_seats")
    (folder / "car.glb").write_bytes(glb_bytes(car))
    trimesh.creation.box((420.0, 180.0, 140.0)).export(folder / "box_cm.obj")  # centimetres, no scale given
    (folder / "nan.obj").write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n")
    (folder / "meshes.toml").write_text(
        '[car]\nfile = "car.glb"\ncategory = "sedan"\nup = "z"\nforward = "x"\nmaterials = { glass = "glass" }\n'
        '[box]\nfile = "box_cm.obj"\ncategory = "van"\n'
        '[nan]\nfile = "nan.obj"\n')
    before = sorted(p.name for p in folder.iterdir())
    code, out, err = run_main(main, ["meshes", folder], capsys)
    assert code == 2 and err.count("\n") == 1, err
    assert "error: 2 of 3 meshes fail a check: box_cm.obj (size); nan.obj (load)" in err
    assert sorted(p.name for p in folder.iterdir()) == before  # it only reads
    car_part, box_part, nan_part = out.split("\n\n")[:3]
    # the good car: settings and their sources, the size, parts with materials and why, GT share
    assert "category sedan (size class car)" in car_part
    assert "scale_to_m 1.0 (default), up z (sidecar), forward x (sidecar)" in car_part
    assert "loaded: L x W x H 4.79 x 2.08 x 1.40 m" in car_part
    lines = {line.split()[0]: line for line in car_part.splitlines() if line.startswith("    ")}
    assert "glass      (sidecar materials prefix)" in lines["glass_front"]
    assert "rubber     (named 'rubber')" in lines["wheel_fl"]  # its glTF material is "rubber"
    assert "rubber     (named 'rubber')" in lines["window_seals"]  # not glass for the word "window"
    assert "upholstery (named 'upholstery')" in lines["interior_seats"]
    assert "metal      (named 'metal')" in lines["body"]
    assert "INTERIOR (radar only, no ground truth)" in lines["interior_seats"]
    inside = 1.30 + sum(g.area for k, g in car.geometry.items() if k.startswith("interior") and k != "interior_seats_1")
    assert "ground truth on" in car_part and f"interior parts {inside:.2f} m^2" in car_part  # + the 0.5 x 0.5 x 0.4 m box
    assert "check size: ok" in car_part and "check upright: ok" in car_part
    # the centimetre box: refused for its size with the unit that fits; still every check is shown
    assert "check size: error: 420.0 m long for a van" in box_part and "scale_to_m = 0.01 (cm)" in box_part
    assert "check upright: skipped: the size check failed, so the axes may be wrong" in box_part
    assert "cannot load:" in nan_part and "non-finite vertex" in nan_part
    assert out.rstrip().endswith("3 meshes: 1 pass every check, 2 fail")


def test_meshes_accepts_overrides_and_passes_a_good_folder(tmp_path, capsys):
    box = trimesh.creation.box((1800.0, 1400.0, 4500.0))  # millimetres, y up, length along z
    box.export(tmp_path / "car.stl")
    code, out, err = run_main(main, ["meshes", tmp_path / "car.stl", "--category", "sedan", "--scale-to-m",
                                     0.001, "--up", "y", "--forward", "z"], capsys)
    assert code == 0, err
    assert "scale_to_m 0.001 (override), up y (override), forward z (override)" in out
    assert "4.50 x 1.80 x 1.40 m" in out and "1 mesh: 1 pass every check, 0 fail" in out
    assert np.isclose(float(out.split("ground truth on ")[1].split(" %")[0]), 100.0)
