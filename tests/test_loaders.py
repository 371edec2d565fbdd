"""Stage-1 and Stage-2 torch datasets over a tiny generated dataset (real pipeline, draft quality)."""
import os

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from rimr.dataset import processing
from rimr.dataset.shards import open_dataset
from rimr.dataset.stage1 import Stage1Dataset
from rimr.dataset.stage2 import Stage2Dataset, farthest_point_sample, item_rng, resample
from rimr.simulator.errors import RimrError
from rimr.dataset.generate import build_config, plan_run, run_plan

os.environ["RIMR_CODE_REVISION"] = "test"


@pytest.fixture(scope="module")
def data(boxcar_assets):
    root = boxcar_assets
    config = build_config([root], orientations=2, rig=root / "rig.toml", scenario="free-space", quality="draft",
                          shard_size=1, test_fraction=0.5, cache_cubes=True, gt_points=512)
    run_plan(plan_run(config, root / "data"))
    return root / "data"


def test_stage1_items_cube_from_if_matches_processing(data):
    ds = Stage1Dataset(data, split="train", cube_source="if")
    assert len(ds) == 4  # one training sample x 4 views
    item = ds[2]
    assert item["cube"].shape == (64, 64, 256) and item["cube"].dtype == torch.float32
    assert item["depth"].shape == (24, 32) and item["intrinsics"].shape == (3, 3)
    assert item["sensor_to_world"].shape == (4, 4) and item["box"].shape == (7,)
    assert item["view"] == 2 and item["index"] == int(ds.data.indices("train")[0])
    assert float(item["cube"].max()) == pytest.approx(1.0) and float(item["cube"].min()) >= 0.0
    # the item is the view's magnitude cube divided by its own peak (written out here, not with the
    # loader's normalize_cube)
    raw = ds.data.read(item["index"], ["radar/if"], view=2)["radar/if"]
    cube = processing.radar_cube(raw, ds.rig).astype(np.float64)
    np.testing.assert_allclose(item["cube"].numpy(), cube / cube.max(), rtol=1e-6, atol=1e-7)
    assert np.unravel_index(np.argmax(item["cube"].numpy()), cube.shape) == np.unravel_index(np.argmax(cube),
                                                                                             cube.shape)
    assert len(Stage1Dataset(data, split="test")) == 4 and len(Stage1Dataset(data, split=None)) == 8


def test_stage1_cache_cartesian_and_if_options(data):
    from_if = Stage1Dataset(data, split="test", cube_source="if")[1]["cube"].numpy()
    cached = Stage1Dataset(data, split="test", cube_source="cache")
    assert cached.use_cache
    # float16 cache: 11-bit mantissa, so relative error <= 2^-11 at the normalised peak scale
    np.testing.assert_allclose(cached[1]["cube"].numpy(), from_if, rtol=1e-3, atol=1e-3)
    cart = Stage1Dataset(data, split="test", frame="cartesian", cube_source="if")[0]["cube"]
    assert tuple(cart.shape) == cached.rig.cube.cartesian_shape
    raw = Stage1Dataset(data, split="test", return_if=True)[0]
    assert "cube" not in raw and raw["if"].dtype == torch.complex64 and raw["if"].shape == (48, 256)


def test_stage1_with_two_workers_matches_one_process(data):
    ds = Stage1Dataset(data, split=None, cube_source="if")
    batches = list(DataLoader(ds, batch_size=4, num_workers=2, shuffle=False))
    assert len(batches) == 2 and batches[0]["cube"].shape == (4, 64, 64, 256)
    np.testing.assert_array_equal(batches[1]["cube"][3].numpy(), ds[7]["cube"].numpy())
    assert batches[1]["view"].tolist() == [0, 1, 2, 3]


def test_stage1_cubes_made_on_the_device_match_the_loaders(data):
    from rimr.models.config import ConfigError
    from rimr.models.stage1_task import Stage1Task, data_info
    from rimr.models.stages import load_config
    cpu = torch.device("cpu")
    made_by_loader = next(iter(DataLoader(Stage1Dataset(data, split=None, cube_source="if"), batch_size=4)))
    ds = Stage1Dataset(data, split=None, return_if=True)
    raw = next(iter(DataLoader(ds, batch_size=4)))
    cfg = load_config("cpu", ["task.cube_maker=device"], stage="stage1")
    task = Stage1Task(cfg, data_info(ds), losses=False, rig=ds.rig)
    cubes = task.cube_of_batch(raw, cpu)
    assert cubes.shape == made_by_loader["cube"].shape == (4, 64, 64, 256)
    np.testing.assert_allclose(cubes.numpy(), made_by_loader["cube"].numpy(), rtol=0, atol=1e-5)
    assert torch.equal(task.cube_of_batch(made_by_loader, cpu), made_by_loader["cube"])
    with pytest.raises(ValueError, match="rig"):
        Stage1Task(cfg, data_info(ds), losses=False).cube_of_batch(raw, cpu)
    with pytest.raises(ConfigError, match="cube_maker"):
        load_config("cpu", ["task.cube_maker=gpu"], stage="stage1")


def test_stage2_items_are_centred_and_inside_the_box(data):
    coarse_centred = Stage2Dataset(data, split=None, n_points=256, sampling="fps", seed=3)[0]
    ds = Stage2Dataset(data, split=None, n_points=256, sampling="fps", seed=3, center="box")
    assert len(ds) == 2
    item = ds[0]
    assert item["coarse"].shape == (256, 3) and item["gt"].shape == (512, 3) and item["center"].shape == (3,)
    box = item["box"].numpy()
    np.testing.assert_allclose(item["center"].numpy(), box[:3])
    # depth shows only the box, so every back-projected point lies on it (yaw-rotated frame)
    c, s = np.cos(box[6]), np.sin(box[6])
    rot = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])  # world -> box frame
    for cloud in (item["coarse"].numpy(), item["gt"].numpy()):
        local = cloud @ rot.T
        assert np.all(np.abs(local) <= box[3:6] / 2 + 0.01)
    assert item["num_coarse"] > 256
    # by default the clouds are centred on the coarse cloud's mean: the box centre never enters the input
    union_mean = coarse_centred["center"].numpy()
    assert not np.allclose(union_mean, box[:3], atol=1e-3)
    np.testing.assert_allclose(coarse_centred["gt"].numpy() + union_mean, item["gt"].numpy() + box[:3], atol=1e-5)
    again = Stage2Dataset(data, split=None, n_points=256, sampling="fps", seed=3, center="box")[0]
    assert torch.equal(again["coarse"], item["coarse"])
    ds.set_epoch(1)
    assert not torch.equal(ds[0]["coarse"], item["coarse"])
    batches = list(DataLoader(Stage2Dataset(data, split=None, n_points=256, seed=3, center="box"), batch_size=1,
                              num_workers=2))
    assert torch.equal(batches[0]["coarse"][0], item["coarse"])


def test_stage2_reads_a_prediction_folder(data, tmp_path):
    """A Stage-1 prediction folder (dataset/predictions.py): the source's shards and split with
    camera/depth replaced, the object and pose groups copied, no radar group."""
    from rimr.dataset.predictions import write_depth_predictions
    src = open_dataset(data)

    def only_view_0(s):  # the "prediction": the true depth of view 0, nothing in the others
        depth = np.array([src.read(i, ["camera/depth"])["camera/depth"] for i in range(len(src))
                          if src.locate(i)[0] == s])
        depth[:, 1:] = 0.0
        return depth

    out = tmp_path / "pred"
    out.mkdir()
    entries = write_depth_predictions(src, out, only_view_0, {"checkpoint": "c.pt", "step": 7, "config": {}})
    assert [e["file"] for e in entries] == [p.name for p in src.shard_files]
    pred_ds = open_dataset(out)
    assert list(pred_ds.split) == list(src.split) and not pred_ds.has("radar/if") and not pred_ds.has("radar/cube")
    for key in ("object/points", "object/box", "pose/sensor_to_world", "camera/intrinsics"):
        a, b = (d.read(1, [key])[key] for d in (pred_ds, src))
        assert np.array_equal(a, b), key
    assert pred_ds.manifest["config_hash"] == src.manifest["config_hash"] + "+stage1-step7"
    assert pred_ds.attr_json("stage1_prediction")["checkpoint"] == "c.pt"
    pred = Stage2Dataset(out, split="test", n_points=128, sampling="random")
    full = Stage2Dataset(data, split="test", n_points=128, sampling="random")
    depth0 = src.read(int(pred.indices[0]), ["camera/depth"])["camera/depth"][0]
    assert pred[0]["num_coarse"] == int((depth0 > 0).sum()) < full[0]["num_coarse"]
    with pytest.raises(RimrError, match="no array 'radar/if', which Stage 1 needs"):
        Stage1Dataset(out)


def test_farthest_point_sampling_and_resampling():
    rng = np.random.default_rng(0)
    line = np.stack([np.linspace(0, 1, 101), np.zeros(101), np.zeros(101)], axis=1)
    idx = farthest_point_sample(line, 4, np.random.default_rng(1))
    start = line[idx[0], 0]
    far, near = (1.0, 0.0) if start < 0.5 else (0.0, 1.0)
    # after the random start come the far end, the near end, then the middle of the largest gap
    assert line[idx[1:3], 0].tolist() == [far, near]
    assert line[idx[3], 0] == pytest.approx((start + far) / 2, abs=0.006)
    cloud = rng.random((2000, 3))
    fps = resample(cloud, 64, "fps", item_rng(0, 0))
    rnd = resample(cloud, 64, "random", item_rng(0, 0))

    def min_gap(p):
        d = np.linalg.norm(p[:, None] - p[None], axis=-1)
        return d[np.triu_indices(len(p), 1)].min()

    assert min_gap(fps) > 2 * min_gap(rnd)  # FPS spreads points out
    few = rng.random((10, 3)).astype(np.float32)
    up = resample(few, 32, "fps", item_rng(0, 1))
    assert up.shape == (32, 3) and {tuple(p) for p in few} <= {tuple(p) for p in up}
    assert np.array_equal(resample(cloud, 64, "fps", item_rng(5, 2)), resample(cloud, 64, "fps", item_rng(5, 2)))
    assert resample(np.zeros((0, 3)), 8, "random", item_rng(0, 0)).shape == (8, 3)
