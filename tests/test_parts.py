"""Splitting a cube by scattering: the parts partition the paths and their IF sums to the total."""
import numpy as np
import trimesh

from rimr.dataset import processing
from rimr.dataset.parts import PARTS, energy_shares, part_if, part_masks
from rimr.simulator.geometry import look_at
from rimr.simulator.radar.paths import KIND_EDGE
from rimr.simulator.radar.rig import load_rig
from rimr.simulator.scene.scene import Scene, SceneObject, make_ground
from rimr.simulator.scene.meshio import from_trimesh
from rimr.simulator.trace.tracer import TraceSettings, trace_paths


def _plate_on_the_ground():
    plate = trimesh.creation.box((0.02, 0.6, 0.5))
    plate.apply_translation([0.0, 0.0, 0.25])
    asset = from_trimesh(plate, name="plate", category="generic")
    obj = SceneObject.from_asset(asset, 0, np.eye(4))
    return Scene((obj, make_ground(1000)))


def test_parts_partition_the_paths_and_sum_to_the_total():
    rig = load_rig("3drimr-2snap")
    scene = _plate_on_the_ground()
    pose = look_at([3.0, 0.0, 0.6], [0.0, 0.0, 0.25])
    paths = trace_paths(scene, rig, pose, TraceSettings(angular_step_deg=1.0, max_bounces=2, edges=True))
    masks = part_masks(paths)
    assert tuple(masks) == PARTS
    stacked = np.stack(list(masks.values()))
    assert np.all(stacked.sum(axis=0) == 1)  # every path in exactly one part
    assert masks["single"].any() and masks["multi"].any() and masks["diffraction"].any()
    assert np.all((paths.kind[masks["diffraction"]] & KIND_EDGE) != 0)
    assert np.all(paths.bounces[masks["multi"]] >= 2)
    x = part_if(paths, rig, nthreads=1)
    total = x["single"].astype(np.complex128) + x["multi"] + x["diffraction"]
    np.testing.assert_allclose(total, x["total"], atol=1e-6 * np.abs(x["total"]).max())
    shares = energy_shares(paths, rig, nthreads=1)
    # a broadside plate standing on asphalt: its two dihedral paths (plate-ground, ground-plate) share
    # one range bin and add up over the direct return; the edge terms are far weaker than either
    assert shares["multi"] > shares["single"] > 10 * shares["diffraction"] > 0
    cube = processing.radar_cube(x["total"], rig)
    assert cube.max() > 0
