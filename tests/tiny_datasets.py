"""Tiny datasets in the shard format for the training tests, written with the project's shard writer."""
import math

import numpy as np

from box_clouds import box_surface
from rimr.dataset.backproject import points_to_depth
from rimr.dataset.shards import write_manifest, write_shard
from rimr.simulator.geometry import invert_pose, spherical_to_sensor, transform_points
from rimr.simulator.presets import deep_merge
from rimr.simulator.radar.rig import load_rig
from rimr.simulator.radar.signal import synthesize_if
from rimr.simulator.radar.targets import PointTarget, point_targets


def point_target_if(rig, target):
    return synthesize_if(point_targets([target], rig), rig, method="direct").astype(np.complex64)


def write_radar_dataset(root, n_samples=4, n_views=2, rig_overrides=None):
    """Point targets seen in two views, with rectangles of depth where they are: a Stage-1 dataset of
    two shards of two samples, in the shard format (a 64 x 48 camera)."""
    rig = load_rig("3drimr-2snap", deep_merge({"camera": {"width": 64, "height": 48}}, rig_overrides or {}))
    rng = np.random.default_rng(0)
    k = rig.camera.intrinsics
    sig = np.zeros((n_samples, n_views, rig.num_antennas, rig.chirp.num_samples), np.complex64)
    depth = np.zeros((n_samples, n_views, 48, 64), np.float32)
    for s in range(n_samples):
        for v in range(n_views):
            r, az = 4.0 + 0.5 * s, -10.0 + 8.0 * v
            sig[s, v] = point_target_if(rig, PointTarget(r, az, 0.0, 5.0))
            p = spherical_to_sensor(r, math.radians(az), 0.0)
            u = int(p[0] / p[2] * k[0, 0] + k[0, 2])
            depth[s, v, 20:28, max(0, u - 6):u + 6] = p[2]
    sig += (rng.normal(size=sig.shape) * 1e-7).astype(np.complex64)
    poses = np.tile(rig.views.poses()[:n_views].astype(np.float32), (n_samples, 1, 1, 1))
    arrays = {"radar/if": sig, "radar/antennas": rig.virtual_positions_m.astype(np.float32),
              "radar/tx": rig.tx_positions_m.astype(np.float32), "radar/rx": rig.rx_positions_m.astype(np.float32),
              "camera/depth": depth, "camera/intrinsics": k.astype(np.float32), "pose/sensor_to_world": poses,
              "object/points": rng.random((n_samples, 32, 3), dtype=np.float32),
              "object/to_world": np.tile(np.eye(4, dtype=np.float32), (n_samples, 1, 1)),
              "object/box": rng.random((n_samples, 7), dtype=np.float32),
              "object/mesh": np.array(["box"] * n_samples), "object/category": np.array(["sedan"] * n_samples),
              "sample/seed": np.arange(n_samples, dtype=np.int64)}
    attrs = {"rig": rig.to_json(), "scene": {"ground": False}, "generator": {"version": "test"}}
    root.mkdir()
    entries = []
    for j in range(2):  # two shards of two samples each
        part = {key: (val if val.ndim < 1 or key in ("radar/antennas", "radar/tx", "radar/rx", "camera/intrinsics")
                      else val[2 * j:2 * j + 2]) for key, val in arrays.items()}
        name = f"shard-{j:05d}.h5"
        entries.append({"file": name, "num_samples": 2, "sha256": write_shard(root / name, part, attrs)})
    write_manifest(root, entries, config_hash="tiny", split=["train", "train", "train", "test"])
    return root


def write_box_dataset(root, n_samples=8, gt_points=200, width=48, height=36, seed=0):
    """Car-sized boxes seen by the rig's four views: z-buffered depth images of dense surface samples,
    GT surface points, boxes; written with the project's shard writer so Stage2Dataset reads it."""
    rig = load_rig("3drimr-2snap", {"camera": {"width": width, "height": height}})
    poses = rig.views.poses()  # V 4 4
    k = rig.camera.intrinsics
    rng = np.random.default_rng(seed)
    depth = np.zeros((n_samples, len(poses), height, width), np.float32)
    gts, boxes = [], []
    for s in range(n_samples):
        dims, yaw = rng.uniform([3.5, 1.5, 1.2], [5.0, 2.0, 1.8]), rng.uniform(-np.pi, np.pi)
        c, sn = np.cos(yaw), np.sin(yaw)
        rot = np.array([[c, -sn, 0], [sn, c, 0], [0, 0, 1]])
        centre = np.array([0.0, 0.0, dims[2] / 2])
        gts.append(box_surface(rng, dims, gt_points) @ rot.T + centre)
        dense = box_surface(rng, dims, 40000) @ rot.T + centre
        for v, pose in enumerate(poses):
            depth[s, v] = points_to_depth(transform_points(invert_pose(pose), dense), k, height, width)
        boxes.append([*centre, *dims, yaw])
    arrays = {"camera/depth": depth, "camera/intrinsics": k.astype(np.float32),
              "pose/sensor_to_world": np.tile(poses.astype(np.float32), (n_samples, 1, 1, 1)),
              "object/points": np.array(gts, np.float32), "object/box": np.array(boxes, np.float32)}
    root.mkdir(parents=True, exist_ok=True)
    sha = write_shard(root / "shard-00000.h5", arrays, {"rig": rig.to_json(), "scene": {}, "generator": {}})
    split = ["train"] * (n_samples - 2) + ["test"] * 2
    write_manifest(root, [{"file": "shard-00000.h5", "num_samples": n_samples, "sha256": sha}],
                   config_hash="test", split=split, extra={"expected_shards": [0]})
    return root
