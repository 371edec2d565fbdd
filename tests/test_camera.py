"""Ground truth: exact depth at pixel centres, area-uniform surface samples, oriented box,
and pyrender as an independent check of the depth image."""
import dataclasses
import math
import os

import numpy as np
import pytest
import trimesh

from rimr.simulator.camera import (depth_caster, object_box, object_mesh, object_points, pixel_rays,
                                   render_depth, sample_surface)
from rimr.simulator.geometry import look_at, yaw_pose
from rimr.simulator.radar.rig import load_rig
from rimr.simulator.scene.scene import Scene, SceneObject, box_part, make_ground

RIG = load_rig("iwr6843isk", {"camera": {"width": 64, "height": 48}})
SIZE = np.array([2.0, 1.0, 0.8])
CENTRE = np.array([4.0, 0.3, 0.9])
YAW = math.radians(25.0)


def _box_scene():
    box = SceneObject(0, "box", (box_part("b", SIZE, "metal"),), yaw_pose(YAW, CENTRE))
    return Scene((box, make_ground(1000, "asphalt", (30, 30))))


def _analytic_depth(pose):
    """Slab-method z-depth of the yawed box for every pixel-centre ray, 0 where it misses."""
    rays = pixel_rays(RIG.camera.intrinsics, RIG.camera.height, RIG.camera.width).reshape(-1, 3)  # z = 1
    obj = yaw_pose(YAW, CENTRE)
    inv = np.linalg.inv(obj)
    d = (rays @ pose[:3, :3].T) @ inv[:3, :3].T  # object frame, parameter s = z-depth
    o = inv[:3, :3] @ pose[:3, 3] + inv[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-SIZE / 2 - o) / d
        t2 = (SIZE / 2 - o) / d
    near = np.nanmax(np.minimum(t1, t2), axis=1)
    far = np.nanmin(np.maximum(t1, t2), axis=1)
    hit = (near <= far) & (far > 0)
    return np.where(hit, near, 0.0).reshape(RIG.camera.height, RIG.camera.width)


def test_depth_of_a_box_is_exact_at_pixel_centres():
    scene = _box_scene()
    pose = look_at([0.0, 0.0, 1.2], CENTRE)
    depth = render_depth(scene, RIG, pose)
    truth = _analytic_depth(pose)
    assert depth.dtype == np.float32 and depth.shape == (48, 64)
    assert 0.03 < (truth > 0).mean() < 0.9
    assert np.array_equal(depth > 0, truth > 0)  # ground left out, silhouette exact at centres
    assert np.max(np.abs(depth - truth)) < 1e-4


def test_depth_caster_is_reused_and_clutter_occludes_only_when_asked():
    scene = _box_scene()
    pose = look_at([0.0, 0.0, 1.2], CENTRE)
    caster = depth_caster(scene)
    assert np.array_equal(render_depth(scene, RIG, pose, backend=caster), render_depth(scene, RIG, pose))
    # with a caster over the whole scene, the ground shows nowhere but the object still does
    full = render_depth(scene, RIG, pose, backend="embree")
    assert np.array_equal(full > 0, _analytic_depth(pose) > 0)


def test_surface_samples_are_uniform_by_area():
    # two open parts, areas 1 and 3 (unit square, 1 x 3 rectangle), far apart; a non-watertight mesh
    sq = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]], process=False)
    rect = trimesh.Trimesh([[5, 0, 0], [6, 0, 0], [6, 3, 0], [5, 3, 0]], [[0, 1, 2], [0, 2, 3]], process=False)
    mesh = trimesh.util.concatenate([sq, rect])
    n = 40000
    pts = sample_surface(mesh, n, np.random.default_rng(1))
    frac = np.mean(pts[:, 0] < 2)
    assert abs(frac - 0.25) < 4 * math.sqrt(0.25 * 0.75 / n)
    # inside the rectangle the density is flat: 3 equal strips get a third each
    r = pts[pts[:, 0] > 2]
    counts = np.histogram(r[:, 1], bins=3, range=(0, 3))[0] / len(r)
    assert np.all(np.abs(counts - 1 / 3) < 4 * math.sqrt(2 / 9 / len(r)))
    # and within one triangle: the medial sub-triangle holds a quarter
    tri = trimesh.Trimesh([[0, 0, 0], [2, 0, 0], [0, 2, 0]], [[0, 1, 2]], process=False)
    p = sample_surface(tri, n, np.random.default_rng(2))
    medial = (p[:, 0] < 1) & (p[:, 1] < 1) & (p[:, 0] + p[:, 1] > 1)
    assert abs(medial.mean() - 0.25) < 4 * math.sqrt(0.25 * 0.75 / n)
    assert np.all(p[:, 0] + p[:, 1] <= 2 + 1e-12) and np.all(p >= -1e-12)


def test_object_points_and_box_follow_the_pose():
    obj = _box_scene().objects[0]
    pts = object_points(obj, 5000, np.random.default_rng(0))
    local = (pts - CENTRE) @ yaw_pose(YAW)[:3, :3]  # back to the object frame
    assert np.max(np.abs(np.abs(local) - SIZE / 2).min(axis=1)) < 1e-5  # on the surface
    box = object_box(obj)
    assert np.allclose(box[:3], CENTRE, atol=1e-6) and np.allclose(box[3:6], SIZE, atol=1e-6)
    assert abs(box[6] - YAW) < 1e-6
    assert object_mesh(obj).area == pytest.approx(2 * (2 * 1 + 2 * 0.8 + 1 * 0.8))


def _pyrender_depth(scene, pose):
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    try:
        import pyrender
        renderer = pyrender.OffscreenRenderer(RIG.camera.width, RIG.camera.height)
    except Exception as exc:  # no GL context (headless without EGL/OSMesa): the test says why
        pytest.skip(f"pyrender cannot make an offscreen GL context: {type(exc).__name__}: {exc}")
    k = RIG.camera.intrinsics
    pr_scene = pyrender.Scene()
    node = pr_scene.add(pyrender.Mesh.from_trimesh(object_mesh(scene.objects[0]), smooth=False))
    cam = pyrender.IntrinsicsCamera(k[0, 0], k[1, 1], k[0, 2], k[1, 2], znear=0.5, zfar=50.0)
    pr_scene.add(cam, pose=pose @ np.diag([1.0, -1.0, -1.0, 1.0]))  # OpenCV -> OpenGL camera axes
    try:
        # MSAA off: pyrender disables GL_MULTISAMPLE only for segmentation renders; with MSAA the
        # depth blit returns one sub-sample, a fixed sub-pixel offset from the pixel centre
        _, depth = renderer.render(pr_scene, flags=pyrender.RenderFlags.SEG, seg_node_map={node: (255, 0, 0)})
        return depth
    finally:
        renderer.delete()


def test_depth_agrees_with_pyrender():
    scene = _box_scene()
    for eye in ([0.0, 0.0, 1.2], [0.5, 2.0, 1.6]):
        pose = look_at(eye, CENTRE)
        ours = render_depth(scene, RIG, pose)
        gl = _pyrender_depth(scene, pose)
        both = (ours > 0) & (gl > 0)
        assert both.sum() > 100
        # a rasteriser and a ray caster may only disagree on pixel centres lying exactly on an edge
        assert np.mean((gl > 0) == (ours > 0)) > 0.998
        assert np.max(np.abs(gl[both] - ours[both])) < 1e-4


# -- ground truth is the outer surface: interior parts and enclosed surface hold no GT point ---------
def _shell(size, open_top=False):
    """A closed box of `size` (an outer shell), or one without its two top triangles (an opening)."""
    part = box_part("body", size, "metal", (0.0, 0.0, size[2] / 2))
    if not open_top:
        return part
    top = part.vertices[part.faces].mean(axis=1)[:, 2] > size[2] - 1e-9
    return dataclasses.replace(part, faces=part.faces[~top])


def _on_box(points, size, center):
    """[K] bool: the point lies on the surface of the axis-aligned box."""
    d = np.abs(points - np.asarray(center)) - np.asarray(size) / 2
    return (np.abs(d).min(axis=1) < 1e-6) & np.all(d < 1e-6, axis=1)


OUTER, INNER, INNER_AT = (4.0, 2.0, 1.5), (1.0, 1.0, 0.5), (0.0, 0.0, 0.5)


def test_gt_points_leave_out_a_box_enclosed_by_the_body():
    inner = box_part("seat", INNER, "metal", INNER_AT)  # an unnamed part: only the reach test finds it
    obj = SceneObject(0, "car", (_shell(OUTER), inner), yaw_pose(0.3, (1.0, 2.0, 0.0)))
    pts = object_points(obj, 3000, np.random.default_rng(0))
    local = (pts - [1.0, 2.0, 0.0]) @ yaw_pose(0.3)[:3, :3]
    assert pts.shape == (3000, 3) and np.all(_on_box(local, OUTER, (0, 0, OUTER[2] / 2)))
    # still uniform by area over the outer shell: the top holds its share (8 of 2 * (8 + 6 + 3) m^2)
    share = np.mean(np.abs(local[:, 2] - OUTER[2]) < 1e-6)
    assert abs(share - 8 / 34) < 4 * math.sqrt(8 / 34 * 26 / 34 / 3000)
    # with all candidates kept the inner box would hold 4 of 38 m^2 of the points
    everything = sample_surface(object_mesh(obj, world=False), 3000, np.random.default_rng(0))
    assert np.mean(_on_box(everything, INNER, INNER_AT)) > 0.08


def test_interior_parts_are_never_gt_but_stay_in_the_radar_scene():
    inner = box_part("box", INNER, "metal", INNER_AT)
    seat = dataclasses.replace(box_part("interior_seats", (0.6, 0.6, 0.3), "metal", (1.2, 0.0, 0.3)), interior=True)
    obj = SceneObject(0, "car", (_shell(OUTER, open_top=True), inner, seat))
    pts = object_points(obj, 4000, np.random.default_rng(1))
    # through the opening the inner box is outer surface; the interior part, just as visible, is not
    assert np.mean(_on_box(pts, INNER, INNER_AT)) > 0.02
    assert not np.any(_on_box(pts, (0.6, 0.6, 0.3), (1.2, 0.0, 0.3)))
    # the depth camera above the opening sees the floor or the inner box where the seat is
    scene = Scene((obj,))
    pose = look_at([1.2, 0.0, 6.0], [1.2, 0.0, 0.0], up=[1.0, 0.0, 0.0])
    depth = render_depth(scene, RIG, pose)
    centre = depth[RIG.camera.height // 2, RIG.camera.width // 2]
    assert centre == pytest.approx(6.0, abs=1e-4)  # the floor at z = 0, not the seat top at z = 0.45
    # the radar sees every part
    assert scene.soup.triangles.shape[0] == sum(len(p.faces) for p in obj.parts)


def test_an_object_of_interior_parts_only_has_no_ground_truth():
    seat = dataclasses.replace(box_part("interior_seats", (0.6, 0.6, 0.3), "metal"), interior=True)
    obj = SceneObject(0, "seat", (seat,))
    from rimr.simulator.errors import RimrError
    with pytest.raises(RimrError, match="every part is an interior part"):
        object_points(obj, 10, np.random.default_rng(0))
