"""Frames and back-projection against hand-computed answers."""
import numpy as np
import pytest

from rimr.dataset.backproject import depth_to_points, points_to_depth
from rimr.simulator.geometry import (invert_pose, look_at, sensor_to_spherical, spherical_to_sensor,
                                     transform_points, yaw_pose)


def test_spherical_round_trip_and_convention():
    p = spherical_to_sensor(5.0, np.radians(30), np.radians(10))
    # azimuth to the right (+x), elevation up (-y), forward +z
    assert p[0] > 0 and p[1] < 0 and p[2] > 0
    np.testing.assert_allclose(np.linalg.norm(p), 5.0, atol=1e-12)
    r, az, el = sensor_to_spherical(p)
    np.testing.assert_allclose([r, np.degrees(az), np.degrees(el)], [5.0, 30.0, 10.0], atol=1e-9)


def test_look_at_axes():
    pose = look_at((5.0, 0.0, 1.25), (0.0, 0.0, 1.25))
    np.testing.assert_allclose(pose[:3, 2], [-1, 0, 0], atol=1e-12)  # forward toward the centre
    np.testing.assert_allclose(pose[:3, 1], [0, 0, -1], atol=1e-12)  # image down = world down
    np.testing.assert_allclose(np.linalg.det(pose[:3, :3]), 1.0, atol=1e-12)
    # a point 2 m in front of the sensor is 3 m from the world origin along x
    np.testing.assert_allclose(transform_points(pose, [0, 0, 2.0]), [3.0, 0, 1.25], atol=1e-12)
    np.testing.assert_allclose(invert_pose(pose) @ pose, np.eye(4), atol=1e-12)
    with pytest.raises(ValueError):
        look_at((0, 0, 0), (0, 0, 1))


def test_yaw_pose():
    np.testing.assert_allclose(transform_points(yaw_pose(np.pi / 2, (1, 2, 0)), [1.0, 0, 0]), [1, 3, 0],
                               atol=1e-12)


def test_backprojection_known_plane():
    k = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
    depth = np.zeros((48, 64), np.float32)
    depth[10:20, 30:40] = 4.0
    pts = depth_to_points(depth, k)
    assert pts.shape == (100, 3)
    np.testing.assert_allclose(pts[:, 2], 4.0)
    # pixel (u=30, v=10) centre is at (30.5, 10.5)
    np.testing.assert_allclose(pts[0], [(30.5 - 32) / 100 * 4, (10.5 - 24) / 100 * 4, 4.0], atol=1e-12)
    again = points_to_depth(pts, k, 48, 64)
    np.testing.assert_allclose(again, depth, atol=1e-6)
