"""Stage 1: network shapes at both presets, orientation and skip map, one training step, seeds,
the classical baseline on a point target, and train -> predict -> evaluate through the real CLI."""
import csv
import json
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset

from rimr.cli.main import cli
from rimr.dataset import processing
from rimr.dataset.shards import open_dataset
from rimr.models.classical import classical_depth
from rimr.models.stage1_networks import orient_cube, skip_map
from rimr.models.stage1_task import Stage1Task, combined, shift_range
from rimr.models.config import ConfigError
from rimr.models.stages import load_config
from rimr.models.trainer import Trainer
from rimr.simulator.geometry import spherical_to_sensor
from rimr.simulator.radar.rig import load_rig
from rimr.simulator.radar.targets import PointTarget

from tiny_datasets import point_target_if, write_radar_dataset

PAPER_INFO = {"cube_shape": [64, 64, 256], "image_size": [256, 256]}


class TinyStage1(Dataset):
    """The Stage-1 item dict with random cubes and a rectangle of depth."""

    def __init__(self, n=8, image=(256, 256)):
        self.n, self.image = n, image

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        g = torch.Generator().manual_seed(i)
        depth = torch.zeros(self.image)
        h, w = self.image
        depth[h // 3: h // 2, w // 4: 3 * w // 4] = 4.0 + torch.rand(1, generator=g)
        return {"cube": torch.rand(64, 64, 256, generator=g), "depth": depth, "intrinsics": torch.eye(3),
                "sensor_to_world": torch.eye(4), "box": torch.zeros(7), "index": i, "view": 0}


def task_for(preset, info=PAPER_INFO, overrides=()):
    cfg = load_config(preset, ["train.device=cpu", "train.num_workers=0", *overrides], stage="stage1")
    task = Stage1Task(cfg, info)
    return cfg, task, task.build_networks()


def test_shapes_reduced_preset():
    _, task, nets = task_for("cpu")
    cube = task.prepare_cube(torch.rand(2, 64, 64, 256))
    assert cube.shape == (2, 1, 32, 32, 128)
    depth = nets["G"](cube).detach()
    assert depth.shape == (2, 1, 64, 64) and float(depth.min()) >= 0 and float(depth.max()) <= 1
    assert nets["D"](cube, depth).shape == (2,)


def test_shapes_paper_preset_forward():
    _, task, nets = task_for("paper", overrides=["task.perceptual_weight=0"])
    with torch.no_grad():
        cube = task.prepare_cube(torch.rand(1, 64, 64, 256))
        nets["G"].eval(), nets["D"].eval()
        depth = nets["G"](cube)
        assert depth.shape == (1, 1, 256, 256)
        assert nets["D"](cube, depth).shape == (1,)
    # the decoder has 9 layers, the skip map enters after the 6th
    G = nets["G"]
    n_tconv = sum(isinstance(m, torch.nn.ConvTranspose2d) for m in G.modules())
    n_conv3d = sum(isinstance(m, torch.nn.Conv3d) for m in G.encoder.modules())
    n_disc2d = sum(isinstance(m, torch.nn.Conv2d) for m in nets["D"].depth.modules())
    assert (n_tconv, n_conv3d, n_disc2d) == (9, 6, 9)
    assert sum(isinstance(m, torch.nn.ConvTranspose2d) for m in G.head.modules()) == 6


def test_output_size_follows_the_camera():
    info = {"cube_shape": [64, 64, 256], "image_size": [96, 160]}
    _, task, nets = task_for("cpu", info, ["task.output_size=[0, 0]"])
    with torch.no_grad():
        assert nets["G"].eval()(task.prepare_cube(torch.rand(1, 64, 64, 256))).shape == (1, 1, 96, 160)


def test_orientation_and_skip_map():
    cube = torch.zeros(1, 64, 64, 256)
    cube[0, 10, 50, 100] = 1.0  # azimuth bin 10 (left), elevation bin 50 (up)
    cube[0, 10, 50, 30] = 0.5
    x = orient_cube(cube)
    assert x.shape == (1, 1, 64, 64, 256) and x[0, 0, 63 - 50, 10, 100] == 1.0
    s = skip_map(x, 8)
    assert s.shape == (1, 8, 64, 64)
    assert s[0, :3, 13, 10].tolist() == [1.0, 0.5, 0.0] and s[0, 0].sum() == 1.0
    with_ranges = skip_map(x, 2, ranges=True)
    assert with_ranges.shape == (1, 4, 64, 64) and with_ranges[0, 2:, 13, 10].tolist() == [100 / 256, 30 / 256]
    pooled = orient_cube(cube, (2, 2, 2))
    assert pooled.shape == (1, 1, 32, 32, 128) and pooled[0, 0, 6, 5, 50] == 1.0
    noise = torch.rand(2, 8, 16, 32, generator=torch.Generator().manual_seed(0))
    for pool in [(2, 2, 2), (2, 1, 4), (1, 4, 1)]:  # strided-slice pooling = max_pool3d of the oriented cube
        expected = F.max_pool3d(orient_cube(noise), kernel_size=(pool[1], pool[0], pool[2]))
        assert torch.equal(orient_cube(noise, pool), expected), pool


def test_one_training_step_and_seed(tmp_path):
    def run(seed, folder):
        cfg = load_config("cpu", ["train.device=cpu", "train.num_workers=0", f"train.seed={seed}"], stage="stage1")
        tr = Trainer(cfg, TinyStage1(4), tmp_path / folder, Stage1Task, data_info=PAPER_INFO)
        before = {k: [p.detach().clone() for p in n.parameters()] for k, n in tr.bare.items()}
        out = tr.train_step(next(iter(tr._loader(0, 0))))
        return tr, before, out

    tr, before, out = run(0, "a")
    assert set(out) == {"D_lsgan", "D_total", "G_l1", "G_gan", "G_perceptual", "G_total"}
    assert all(math.isfinite(v) for v in out.values()) and out["G_perceptual"] > 0
    for k, net in tr.bare.items():
        changed = [not torch.equal(a, b) for a, b in zip(before[k], net.parameters())]
        assert sum(changed) >= 0.9 * len(changed), k
    tr2, _, out2 = run(0, "b")
    assert out2 == out
    assert all(torch.equal(a, b) for a, b in zip(tr.bare["G"].parameters(), tr2.bare["G"].parameters()))
    _, _, out3 = run(1, "c")
    assert out3 != out
    grid = tr.task.snapshot()
    assert grid.dtype == np.uint8 and grid.shape == (4 * 64, 3 * 64, 3)


def test_foreground_head_separates_depth_from_the_surface_decision():
    _, task, nets = task_for("cpu", overrides=["task.foreground_head=true", "task.perceptual_weight=0",
                                               "task.flying_pixel_jump_m=0"])
    G = nets["G"].eval()
    cube = torch.rand(2, 64, 64, 256)
    with torch.no_grad():
        out = G(task.prepare_cube(cube))
        assert out.shape == (2, 2, 64, 64) and float(out[:, 0].min()) >= 0 and float(out[:, 0].max()) <= 1
        G.last.weight.zero_()
        G.last.bias.copy_(torch.tensor([math.log(0.4 / 0.6), 3.0]))  # depth 0.4 * 10 m, surely surface
        assert torch.allclose(task.predict(G, cube), torch.full((2, 64, 64), 4.0))
        G.last.bias[1] = -3.0  # same depth, surely no surface
        assert not task.predict(G, cube).any()
    # losses: L1 only where the truth has a surface, BCE for the decision
    batch = TinyStage1(2, (64, 64))
    task.set_input({k: torch.stack([torch.as_tensor(batch[i][k]) for i in range(2)]) for k in ("cube", "depth")},
                   torch.device("cpu"))
    with torch.no_grad():
        G.last.bias[1] = 0.0  # p = 1/2 everywhere
        task.forward(G)
        losses = task.g_losses(None)
    surface = task.real > 0
    want_l1 = 1000.0 * ((0.4 - task.real).abs() * surface).mean()
    assert torch.isclose(losses["G_l1"], want_l1)
    assert torch.isclose(losses["G_foreground"], torch.tensor(100.0 * math.log(2.0)))
    assert torch.allclose(task.fake, torch.full_like(task.fake, 0.2))  # the composite D sees


def test_classical_baseline_finds_a_point_target():
    rig = load_rig("3drimr-2snap", {"camera": {"width": 128, "height": 96}})
    t = PointTarget(5.0, 10.0, 5.0, 1.0)
    cube = processing.radar_cube(point_target_if(rig, t), rig)
    k = rig.camera.intrinsics
    p = spherical_to_sensor(t.range_m, math.radians(t.azimuth_deg), math.radians(t.elevation_deg))
    u, v = int(p[0] / p[2] * k[0, 0] + k[0, 2]), int(p[1] / p[2] * k[1, 1] + k[1, 2])
    for method in ("cfar", "threshold"):
        depth = classical_depth(cube, rig, k, 96, 128, method=method, threshold_db=10.0)
        assert depth[v, u] == pytest.approx(p[2], abs=0.08), method  # 2 range bins, angle-cell centring
        # one detection covers one angle cell: a few pixels, not the whole image
        assert 0 < (depth > 0).sum() < 0.02 * depth.size


# ------------------------------------------------------------------------------------ end to end
def test_learning_curve_errors_are_metric_depth_l1_and_silhouette_iou():
    _, task, nets = task_for("cpu", overrides=["task.foreground_head=true", "task.perceptual_weight=0",
                                               "task.flying_pixel_jump_m=0"])
    G = nets["G"].eval()
    batch = TinyStage1(2, (64, 64))
    task.set_input({k: torch.stack([torch.as_tensor(batch[i][k]) for i in range(2)]) for k in ("cube", "depth")},
                   torch.device("cpu"))
    true = task.real[:, 0] * 10.0
    with torch.no_grad():
        G.last.weight.zero_()
        G.last.bias.copy_(torch.tensor([math.log(0.4 / 0.6), 3.0]))  # 4 m everywhere, surely surface
        e = task.errors(G)
    # every pixel predicted at 4 m: the L1 is the mean |4 - truth|, the IoU the truth's share of the image
    assert torch.allclose(e["depth_l1_m"], (4.0 - true).abs().flatten(1).mean(1), atol=1e-5)
    assert torch.allclose(e["silhouette_iou"], (true > 0).flatten(1).float().mean(1))
    with torch.no_grad():
        G.last.bias[1] = -3.0  # no surface anywhere: the L1 is the truth's mean depth, the IoU 0
        e = task.errors(G)
    assert torch.allclose(e["depth_l1_m"], true.flatten(1).mean(1), atol=1e-5)
    assert torch.equal(e["silhouette_iou"], torch.zeros(2))


def _cli(args):
    try:
        cli.main(args=args, prog_name="rimr", standalone_mode=False)
    except SystemExit as exc:  # pragma: no cover - a failure shows the message
        assert exc.code == 0


def test_train_predict_evaluate_through_the_cli(tmp_path, capsys):
    data, run, pred, ev = tmp_path / "data", tmp_path / "run", tmp_path / "pred", tmp_path / "eval"
    write_radar_dataset(data)
    common = ["--data", str(data), "--config", "cpu", "--set", "train.num_workers=0", "--set", "optim.batch_size=2",
              "--set", "task.output_size=[32, 32]", "--set", "train.log_every=1"]
    _cli(["train", "stage1", *common, "--out", str(run), "--max-steps", "2"])
    _cli(["train", "stage1", *common, "--out", str(run), "--max-steps", "4", "--resume"])
    from rimr.models.stages import load_checkpoint
    ckpt = load_checkpoint(run / "checkpoint.pt")
    assert ckpt["step"] == 4 and ckpt["data_info"]["image_size"] == [48, 64]
    assert json.loads(ckpt["rig"])["camera"]["width"] == 64
    assert (run / "log.csv").read_text().count("\n") == 5  # header + 4 steps
    # cubes made from IF batches in the trainer instead of the loader: the same first step (same seed)
    _cli(["train", "stage1", *common, "--set", "task.cube_maker=device", "--out", str(tmp_path / "run-device"),
          "--max-steps", "1"])
    assert load_checkpoint(tmp_path / "run-device" / "checkpoint.pt")["config"]["task"]["cube_maker"] == "device"
    first = [next(csv.DictReader((folder / "log.csv").open())) for folder in (run, tmp_path / "run-device")]
    # The cubes agree to float32 rounding, and so does G's first L1 loss, to well within 1e-4 relative.
    # D's losses are not compared: at initialisation its BatchNorm layers see near-constant activations
    # and amplify the same rounding far beyond it.
    assert float(first[1]["G_l1"]) == pytest.approx(float(first[0]["G_l1"]), rel=1e-4)

    _cli(["predict", "stage1", "--checkpoint", str(run / "checkpoint.pt"), "--data", str(data), "--out", str(pred),
          "--workers", "0"])
    out = open_dataset(pred)
    assert len(out) == 4 and list(out.split) == ["train", "train", "train", "test"]
    sample = out.read(3, ["camera/depth", "pose/sensor_to_world", "object/box"])
    src = open_dataset(data).read(3, ["pose/sensor_to_world", "object/box"])
    assert sample["camera/depth"].shape == (2, 48, 64)
    assert np.array_equal(sample["object/box"], src["object/box"])
    assert not out.has("radar/if")
    # the test-time mirror and range shift, inference settings: recorded with the predictions (the
    # equivariance and shift tests below check what they do to depth)
    _cli(["predict", "stage1", "--checkpoint", str(run / "checkpoint.pt"), "--data", str(data), "--out",
          str(tmp_path / "pred-mirror"), "--workers", "0", "--test-time-mirror", "--test-time-range-shift", "1"])
    mirrored = open_dataset(tmp_path / "pred-mirror")
    assert mirrored.read(3, ["camera/depth"])["camera/depth"].shape == (2, 48, 64)
    for folder, on in ((pred, False), (tmp_path / "pred-mirror", True)):  # what made them, in the manifest
        made = json.loads((folder / "manifest.json").read_text())["stage1_prediction"]
        assert made["inference"]["test_time_mirror"] is on
        assert made["inference"]["test_time_range_shift"] == (1 if on else 0)

    capsys.readouterr()
    _cli(["evaluate", "stage1", "--checkpoint", str(run / "checkpoint.pt"), "--data", str(data), "--split", "all",
          "--out", str(ev), "--workers", "0", "--test-time-mirror"])
    table = capsys.readouterr().out
    assert "| classical (cfar) |" in table and "3DRIMR cars (paper)" in table
    metrics = json.loads((ev / "metrics.json").read_text())
    assert metrics["count"] == 8
    assert metrics["inference"] == {"foreground_min_m": 1.0, "flying_pixel_jump_m": 0.25, "test_time_mirror": True,
                                    "test_time_range_shift": 0}
    for method in ("model", "classical"):
        for key in ("ranging_error_m", "length_error_m", "width_error_m", "height_error_m",
                    "orientation_error_deg", "fictitious_pct", "missed_pct"):
            assert set(metrics[method][key]) == {"median", "mean"}
        assert metrics[method]["count"] == 8


def test_cli_refuses_bad_input(tmp_path):
    from rimr.simulator.errors import RimrError
    with pytest.raises(RimrError, match="manifest not found|dataset folder not found"):
        _cli(["train", "stage1", "--data", str(tmp_path), "--out", str(tmp_path / "r"), "--config", "cpu"])
    with pytest.raises(RimrError, match="checkpoint not found"):
        _cli(["evaluate", "stage1", "--checkpoint", str(tmp_path / "x.pt"), "--data", str(tmp_path)])


def test_discriminator_learns_to_tell_real_from_fake():
    # Regression: with BatchNorm on D's 1x1 head, separate all-real / all-fake batches left D at 0.25.
    _, task, nets = task_for("cpu", {"cube_shape": [64, 64, 256], "image_size": [32, 32]},
                             ["task.perceptual_weight=0", "task.output_size=[32, 32]"])
    D = nets["D"]
    opt = torch.optim.Adam(D.parameters(), 2e-4, betas=(0.5, 0.999))
    batch = TinyStage1(4, (32, 32))
    items = [batch[i] for i in range(4)]
    task.set_input({k: torch.stack([it[k] for it in items]) for k in ("cube", "depth")}, torch.device("cpu"))
    with torch.no_grad():
        task.forward(nets["G"])
    losses = []
    for _ in range(20):
        opt.zero_grad()
        loss = task.d_losses(D)["D_lsgan"]
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[0] > 0.2 and losses[-1] < 0.15, losses


def test_mirror_augmentation_mirrors_the_drawn_items_at_the_datas_resolution():
    rig = load_rig("3drimr-2snap")
    cfg = load_config("cpu", ["train.device=cpu", "task.perceptual_weight=0", "task.mirror_augment=true"],
                      stage="stage1")
    task = Stage1Task(cfg, PAPER_INFO, rig=rig)
    data = TinyStage1(6)
    batch = {k: torch.stack([torch.as_tensor(data[i][k]) for i in range(6)]) for k in ("cube", "depth")}
    batch["depth"][:, :, :42] += 1.0  # left-right asymmetric, with an edge between columns 41 and 42
    cpu = torch.device("cpu")
    task.set_input(batch, cpu)
    plain_cube, plain_real = task.cube.clone(), task.real.clone()
    flip = torch.rand(6, generator=torch.Generator().manual_seed(1)) < 0.5
    assert 0 < int(flip.sum()) < 6
    task.augment(torch.Generator().manual_seed(1))
    # the mirrored items are those of the mirrored scene, pooled and resized after mirroring
    mirror = torch.as_tensor(processing.azimuth_mirror_index(64))
    want_cube = task.prepare_cube(torch.where(flip[:, None, None, None], batch["cube"][:, mirror], batch["cube"]))
    want_depth = torch.where(flip[:, None, None], batch["depth"].flip(-1), batch["depth"])
    assert torch.equal(task.cube, want_cube)
    task.set_input({"cube": batch["cube"], "depth": want_depth}, cpu)
    mirrored_real = task.real.clone()
    task.set_input(batch, cpu)
    task.augment(torch.Generator().manual_seed(1))
    assert torch.equal(task.real, mirrored_real)
    assert torch.equal(task.cube[~flip], plain_cube[~flip]) and torch.equal(task.real[~flip], plain_real[~flip])
    assert not torch.equal(task.real[flip], plain_real[flip])
    # resizing 256 -> 64 samples columns 4j + 2, the flip of the resized image 254 - 4j, a column off
    # the mirror (253 - 4j): they differ at an edge between columns 4i + 1 and 4i + 2
    assert not torch.equal(task.real[flip], plain_real[flip].flip(-1))
    # off (the paper's setting): nothing changes and no random number is drawn
    off = Stage1Task(load_config("cpu", ["train.device=cpu", "task.perceptual_weight=0"], stage="stage1"),
                     PAPER_INFO)
    off.set_input(batch, cpu)
    generator = torch.Generator().manual_seed(1)
    off.augment(generator)
    assert torch.equal(off.cube, plain_cube) and torch.equal(generator.get_state(),
                                                             torch.Generator().manual_seed(1).get_state())


def test_mirror_augmentation_is_refused_for_an_asymmetric_rig():
    from rimr.models.config import ConfigError
    cfg = load_config("cpu", ["train.device=cpu", "task.perceptual_weight=0", "task.mirror_augment=true"],
                      stage="stage1")
    bent = load_rig("iwr6843isk", {"array": {"rx": [[0, 0], [1, 0], [3, 0]]}})
    with pytest.raises(ConfigError, match="mirror-symmetric rig, but its virtual elements are not symmetric"):
        Stage1Task(cfg, PAPER_INFO, rig=bent)
    with pytest.raises(ConfigError, match="without the data's rig"):
        Stage1Task(cfg, PAPER_INFO)
    Stage1Task(cfg, PAPER_INFO, losses=False)  # inference never mirrors: no rig needed


def test_test_time_mirror_makes_the_prediction_mirror_equivariant():
    # G alone is not mirror-equivariant; G on the cube combined with G on its azimuth mirror (flipped
    # back) is, by construction, for any weights: predicting the mirrored scene gives the flipped image.
    # With the flying-pixel filter on (the cpu preset's 0.25 m) the filter's own symmetry is tested too.
    rig = load_rig("3drimr-2snap")
    cube = torch.rand(2, 64, 64, 256, generator=torch.Generator().manual_seed(3))
    mirrored = cube[:, torch.as_tensor(processing.azimuth_mirror_index(64))]
    for jump, least in ((0.0, 0.2), (0.25, 0.005)):
        over = ["train.device=cpu", "task.perceptual_weight=0", "task.foreground_head=true",
                f"task.flying_pixel_jump_m={jump}"]
        plain = Stage1Task(load_config("cpu", over, stage="stage1"), PAPER_INFO, rig=rig, losses=False)
        task = Stage1Task(load_config("cpu", [*over, "task.test_time_mirror=true"], stage="stage1"), PAPER_INFO,
                          rig=rig, losses=False)
        torch.manual_seed(0)
        G = plain.build_networks()["G"].eval()
        with torch.no_grad():
            G.last.bias.copy_(torch.tensor([0.0, 0.0]))  # depth 5 m, surface on about half of the pixels
        once, once_mirrored = plain.predict(G, cube), plain.predict(G, mirrored)
        both, both_mirrored = task.predict(G, cube), task.predict(G, mirrored)
        assert float((both > 0).float().mean()) > least  # surface and background to compare
        assert not torch.equal(once_mirrored, once.flip(-1))
        assert torch.equal(both_mirrored, both.flip(-1))
        assert not torch.equal(both, once)


def test_combined_weights_depth_by_foreground_probability():
    a = torch.tensor([0.4, 3.0]).view(1, 2, 1, 1)  # surely surface at 0.4
    b = torch.tensor([0.9, -3.0]).view(1, 2, 1, 1)  # surely none; its depth is untrained there
    out = combined([a, b])
    pa, pb = 1 / (1 + math.exp(-3.0)), 1 / (1 + math.exp(3.0))
    assert float(out[0, 0]) == pytest.approx((pa * 0.4 + pb * 0.9) / (pa + pb), rel=1e-6)
    assert float(out[0, 1]) == pytest.approx(0.0, abs=1e-6)  # mean probability 1/2
    c = torch.tensor([0.2, 1.0]).view(1, 2, 1, 1)
    assert float(torch.sigmoid(combined([a, c])[0, 1])) == pytest.approx((pa + 1 / (1 + math.exp(-1))) / 2)
    assert torch.equal(combined([a[:, :1], b[:, :1]]), 0.5 * (a[:, :1] + b[:, :1]))  # no head: the mean


def test_shift_range_moves_every_return_and_repeats_the_edge_bin():
    cube = torch.arange(12.0).view(1, 2, 6)
    assert torch.equal(shift_range(cube, 2), torch.tensor([[[0, 0, 0, 1, 2, 3], [6, 6, 6, 7, 8, 9.0]]]))
    assert torch.equal(shift_range(cube, -2), torch.tensor([[[2, 3, 4, 5, 5, 5], [8, 9, 10, 11, 11, 11.0]]]))
    assert shift_range(cube, 0) is cube
    with pytest.raises(ValueError, match="needs more than 6 range bins, got 6"):
        shift_range(cube, -6)


class RangeOfPeak(torch.nn.Module):
    """A G that moves with range exactly: depth = range of each (pooled) angle cell's strongest bin,
    surely surface everywhere."""

    def __init__(self, bin_m, max_depth_m, size):
        super().__init__()
        self.bin_m, self.max_depth_m, self.size = bin_m, max_depth_m, size

    def forward(self, x):  # B 1 El Az R
        depth = (x[:, 0].argmax(-1).float() * self.bin_m / self.max_depth_m)[:, None]
        depth = F.interpolate(depth, size=self.size, mode="nearest")
        return torch.cat([depth, torch.full_like(depth, 5.0)], 1)


def test_test_time_range_shift_moves_each_pass_back_by_its_shift():
    # For a G that follows the returns in range, the nearer and farther passes give the same depth as
    # the cube's own once each is moved back: the combined prediction equals the single pass. Moving a
    # pass back by the wrong amount or sign would put it one pooled bin (8 cm) off.
    rig = load_rig("3drimr-2snap")
    bin_m = float(processing.range_axis_m(rig)[1])
    assert bin_m == pytest.approx(0.04, rel=0.01)
    g = torch.Generator().manual_seed(5)
    cube = 0.5 * torch.rand(2, 64, 64, 256, generator=g)
    peak = torch.randint(40, 200, (2, 64, 64, 1), generator=g)
    cube.scatter_(-1, peak, 1.0)
    over = ["train.device=cpu", "task.perceptual_weight=0", "task.foreground_head=true", "task.cube_pool=[2,2,2]"]
    plain = Stage1Task(load_config("cpu", over, stage="stage1"), PAPER_INFO, rig=rig, losses=False)
    G = RangeOfPeak(2 * bin_m, plain.cfg.max_depth_m, plain.out_size)
    once = plain.predict(G, cube)
    assert float((once > 0).float().mean()) > 0.9
    for k in (2, 4):  # whole pooled bins: every pass sees the same peak cell
        task = Stage1Task(load_config("cpu", [*over, f"task.test_time_range_shift={k}"], stage="stage1"),
                          PAPER_INFO, rig=rig, losses=False)
        passes = task.passes(G, cube)
        assert len(passes) == 3
        for out in passes:  # each on its own: a wrong sign would cancel in the mean of the pair
            torch.testing.assert_close(out, passes[0], rtol=0, atol=1e-6)
        torch.testing.assert_close(task.predict(G, cube), once, rtol=0, atol=1e-5)
    moved = plain.predict(G, shift_range(cube, 4))  # the scene 4 bins farther: deeper by 2 pooled bins
    assert float((moved - once)[once > 0].mean()) == pytest.approx(4 * bin_m, rel=1e-3)
    with pytest.raises(ConfigError, match="test_time_range_shift needs the data's rig"):
        Stage1Task(load_config("cpu", [*over, "task.test_time_range_shift=2"], stage="stage1"), PAPER_INFO,
                   losses=False)
    with pytest.raises(ConfigError, match="test_time_range_shift must be >= 0 bins, got -1"):
        load_config("cpu", [*over, "task.test_time_range_shift=-1"], stage="stage1")


def test_test_time_mirror_is_refused_for_an_asymmetric_rig():
    from rimr.models.config import ConfigError
    cfg = load_config("cpu", ["train.device=cpu", "task.perceptual_weight=0", "task.test_time_mirror=true"],
                      stage="stage1")
    bent = load_rig("iwr6843isk", {"array": {"rx": [[0, 0], [1, 0], [3, 0]]}})
    with pytest.raises(ConfigError, match="test_time_mirror needs a mirror-symmetric rig, but its virtual"):
        Stage1Task(cfg, PAPER_INFO, rig=bent, losses=False)


def test_the_test_time_mirror_checks_the_datas_rig_too():
    # a checkpoint is checked against the data on the fields its cubes depend on; polarisation is not one
    from types import SimpleNamespace

    from rimr.cli.stage1 import check_data_rig
    from rimr.simulator.errors import RimrError
    slant = load_rig("iwr6843isk", {"antenna": {"polarization_deg": 45.0}})
    on, off = (SimpleNamespace(cfg=SimpleNamespace(test_time_mirror=v)) for v in (True, False))
    with pytest.raises(RimrError, match="caps9: the test-time mirror needs a mirror-symmetric rig, but antenna.polarization_deg = 45.0"):
        check_data_rig(on, slant, "caps9")
    check_data_rig(off, slant, "caps9")
    check_data_rig(on, load_rig("iwr6843isk"), "caps9")
