"""Stage 2: networks, variants, one training step each, seeds, resume, PLY files, snapshots."""
import numpy as np
import pytest
import torch

from rimr.models.config import ConfigError
from rimr.models.stages import load_config
from rimr.models.pointcloud_io import read_ply, write_ply
from rimr.models.stage2_networks import VARIANTS, PointNetEncoder, build_networks, get_variant
from rimr.models.stage2_task import Stage2Task
from rimr.models.trainer import Trainer
from rimr.simulator.errors import RimrError

from box_clouds import BoxCloudDataset
from tiny_datasets import write_box_dataset

TINY = ["task.n_points=64", "task.m_points=64", "task.mlp1=[16, 32]", "task.mlp2=[32, 64]",
        "task.fc_hidden=[64, 64]", "task.d_hidden=32", "task.fold_coarse_points=8", "task.fold_grid=2", "task.fold_hidden=[32, 32]",
        "optim.batch_size=4", "train.log_every=1", "train.image_every=0", "train.checkpoint_every=1000"]


def tiny_config(variant="3drimr", *extra):
    return load_config("cpu", TINY + [f"task.variant={variant}", *extra], stage="stage2")


def tiny_data(count=8):
    return BoxCloudDataset(count, n_points=64, gt_points=96, seed=3)


def params(net):
    return torch.cat([p.detach().flatten().clone() for p in net.parameters()])


def test_generator_and_discriminator_shapes():
    cfg = tiny_config("3drimr").task
    G, D = build_networks(get_variant("3drimr"), cfg)
    x = torch.rand(4, 50, 3)  # n need not equal n_points: max-pooling makes the encoder size-free
    out = G(x)
    assert out["points"].shape == (4, 64, 3)
    assert D(x, out["points"]).shape == (4,)
    G, D = build_networks(get_variant("fold"), tiny_config("fold").task)
    out = G(x)
    assert D is None and out["points"].shape == (4, 32, 3) and out["coarse"].shape == (4, 8, 3)


def test_encoder_is_permutation_invariant():
    torch.manual_seed(0)
    enc = PointNetEncoder(tiny_config().task)
    x = torch.rand(2, 40, 3)
    perm = torch.randperm(40)
    assert torch.allclose(enc(x), enc(x[:, perm]), atol=1e-6)


@pytest.mark.parametrize("variant", ["3drimr", "fold"])
def test_canonical_yaw_makes_the_generator_turn_with_its_input(variant):
    from rimr.models.stage2_networks import canonical_yaw
    torch.manual_seed(0)
    x = torch.randn(3, 200, 3) * torch.tensor([2.0, 0.8, 0.5])  # car-like footprints, long along x
    x[:, :30, 0] += 2.5  # one end heavier: the sign of the axis is defined
    a = torch.tensor([0.0, 0.7, -2.4])
    c, s, z, o = torch.cos(a), torch.sin(a), torch.zeros(3), torch.ones(3)
    turn = torch.stack([torch.stack([c, -s, z], -1), torch.stack([s, c, z], -1), torch.stack([z, z, o], -1)], 1)
    xt = x @ turn.transpose(1, 2)  # each cloud turned by its own yaw
    rot = canonical_yaw(xt)
    assert torch.allclose(rot.transpose(1, 2) @ rot, torch.eye(3).expand(3, 3, 3), atol=1e-6)
    assert torch.allclose(xt @ rot, x @ canonical_yaw(x), atol=1e-4)  # the same frame whatever the yaw
    for canonical, equivariant in ((True, True), (False, False)):
        cfg = tiny_config(variant, f"task.canonical_yaw={str(canonical).lower()}").task
        G, _ = build_networks(get_variant(variant), cfg)
        G.eval()
        with torch.no_grad():
            out, out_t = G(x), G(xt)
        for key in out:
            same = torch.allclose(out_t[key], out[key] @ turn.transpose(1, 2), atol=1e-4)
            assert same == equivariant, (key, canonical)


def test_paper_sizes():
    cfg = load_config("paper", stage="stage2").task
    G, D = build_networks(get_variant(cfg.variant), cfg)
    convs = [m for m in G.encoder.modules() if isinstance(m, torch.nn.Conv1d)]
    assert [(c.in_channels, c.out_channels) for c in convs] == [(3, 128), (128, 256), (512, 512), (512, 1024)]
    fcs = [m for m in G.decoder.modules() if isinstance(m, torch.nn.Linear)]
    assert [(f.in_features, f.out_features) for f in fcs] == [(1024, 1024), (1024, 1024), (1024, 3 * 1024)]
    head = [m for m in D.head.modules() if isinstance(m, torch.nn.Linear)]
    assert len(head) == 2 and head[0].in_features == 2048 and head[-1].out_features == 1


def test_variant_registry_and_config_checks():
    assert set(VARIANTS) == {"3drimr", "dpn", "cln", "fold"}
    assert not VARIANTS["dpn"].adversarial and not VARIANTS["cln"].iou_loss
    with pytest.raises(KeyError, match="known: 3drimr"):
        get_variant("nope")
    with pytest.raises(ConfigError, match="variant"):
        tiny_config("nope")
    with pytest.raises(ConfigError, match="fold_grid"):
        tiny_config("fold", "task.fold_grid=0")


def brute_chamfer(a, b):
    """Mean nearest-neighbour distance a->b plus b->a per cloud, from the full distance matrix."""
    d = torch.cdist(a.double(), b.double())  # B n m
    return d.min(dim=2).values.mean(dim=1) + d.min(dim=1).values.mean(dim=1)


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_one_training_step_per_variant(tmp_path, variant):
    cfg = tiny_config(variant)
    tr = Trainer(cfg, tiny_data(), tmp_path, Stage2Task)
    before = {k: params(v) for k, v in tr.bare.items()}
    data = tiny_data()
    batch = {k: torch.stack([data[i][k] for i in range(4)]) for k in ("coarse", "gt")}
    with torch.no_grad():  # G before the step, in training mode as the step sees it
        tr.bare["G"].train()
        expected = cfg.task.chamfer_weight * brute_chamfer(tr.bare["G"](batch["coarse"])["points"], batch["gt"])
    losses = tr.train_step(batch)
    assert all(np.isfinite(v) for v in losses.values())
    v = VARIANTS[variant]
    assert ("G_gan" in losses) == v.adversarial and ("D_total" in losses) == v.adversarial
    assert ("G_iou" in losses) == v.iou_loss
    assert ("G_chamfer_coarse" in losses) == (v.decoder == "folding")
    # the logged term is the weighted Chamfer distance of the batch's predictions
    assert losses["G_chamfer"] == pytest.approx(float(expected.mean()), rel=1e-5)
    for name, net in tr.bare.items():
        assert not torch.equal(before[name], params(net)), f"{name} did not change"
    assert set(tr.bare) == ({"G", "D"} if v.adversarial else {"G"})


def test_seed_reproduces_and_differs(tmp_path):
    runs = []
    for i, seed in enumerate((7, 7, 8)):
        tr = Trainer(tiny_config("3drimr", f"train.seed={seed}"), tiny_data(), tmp_path / str(i), Stage2Task)
        tr.fit(max_steps=3)
        runs.append(params(tr.bare["G"]))
    assert torch.equal(runs[0], runs[1])
    assert not torch.equal(runs[0], runs[2])


def test_resume_continues_identically(tmp_path):
    data = tiny_data(12)  # 3 batches per epoch: the resume lands mid-epoch
    straight = Trainer(tiny_config("3drimr"), data, tmp_path / "a", Stage2Task)
    straight.fit(max_steps=5)
    first = Trainer(tiny_config("3drimr"), data, tmp_path / "b", Stage2Task)
    first.fit(max_steps=2)
    resumed = Trainer(tiny_config("3drimr"), data, tmp_path / "b", Stage2Task)
    resumed.resume()
    assert resumed.step == 2
    resumed.fit(max_steps=5)
    for k in ("G", "D"):
        assert torch.equal(params(straight.bare[k]), params(resumed.bare[k]))


def test_snapshot_is_an_image(tmp_path):
    tr = Trainer(tiny_config("fold", "train.image_every=1"), tiny_data(), tmp_path, Stage2Task)
    tr.fit(max_steps=1)
    img = tr.task.snapshot()
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3 and img.std() > 0
    assert (tmp_path / "images" / "step-0000001.png").is_file()


def test_synthetic_items_are_deterministic_and_shaped():
    a, b = tiny_data()[3], tiny_data()[3]
    assert torch.equal(a["coarse"], b["coarse"]) and torch.equal(a["gt"], b["gt"])
    assert a["coarse"].shape == (64, 3) and a["gt"].shape == (96, 3) and a["box"].shape == (7,)
    assert not torch.equal(tiny_data()[4]["gt"], a["gt"])


def test_ply_round_trip_and_the_written_bytes(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(123, 3)).astype(np.float32)
    cols = rng.integers(0, 256, size=(123, 3)).astype(np.uint8)
    path = write_ply(tmp_path / "c.ply", pts, cols, comment="rimr test")
    got, got_cols = read_ply(path)
    assert np.array_equal(got, pts) and np.array_equal(got_cols, cols)
    got, none = read_ply(write_ply(tmp_path / "d.ply", pts))
    assert np.array_equal(got, pts) and none is None
    # the bytes, parsed by hand: the header MeshLab and Open3D expect, then x y z r g b records
    data = path.read_bytes()
    header, body = data.split(b"end_header\n", 1)
    assert header.decode().splitlines() == ["ply", "format binary_little_endian 1.0", "comment rimr test",
                                            "element vertex 123", "property float x", "property float y",
                                            "property float z", "property uchar red", "property uchar green",
                                            "property uchar blue"]
    rec = np.frombuffer(body, dtype=[("p", "<f4", 3), ("c", "u1", 3)])
    assert np.array_equal(rec["p"], pts) and np.array_equal(rec["c"], cols)


def test_ply_reader_takes_what_other_programs_write(tmp_path):
    ascii_cloud = tmp_path / "ascii.ply"
    ascii_cloud.write_text("ply\nformat ascii 1.0\nelement vertex 2\nproperty double x\nproperty double y\n"
                           "property double z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n"
                           "end_header\n1.5 2 3 10 20 30\n-4 5 6.25 40 50 60\n")
    pts, cols = read_ply(ascii_cloud)
    assert np.array_equal(pts, [[1.5, 2, 3], [-4, 5, 6.25]]) and np.array_equal(cols, [[10, 20, 30], [40, 50, 60]])
    mesh = tmp_path / "mesh.ply"
    mesh.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                    "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
                    "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    pts, cols = read_ply(mesh)
    assert np.array_equal(pts, [[0, 0, 0], [1, 0, 0], [0, 1, 0]]) and cols is None


def test_ply_reader_rejects_bad_files(tmp_path):
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"not a ply")
    with pytest.raises(RimrError, match=r"bad.ply: not a readable PLY file"):
        read_ply(bad)
    good = write_ply(tmp_path / "t.ply", np.zeros((10, 3)))
    bad.write_bytes(good.read_bytes()[:-7])
    with pytest.raises(RimrError, match=r"bad.ply: not a readable PLY file \(ValueError: PLY is unexpected length"):
        read_ply(bad)
    with pytest.raises(RimrError, match=r"missing.ply: PLY file not found"):
        read_ply(tmp_path / "missing.ply")


def test_stage2_dataset_coarse_cloud_lies_on_the_box(tmp_path):
    from rimr.dataset.stage2 import Stage2Dataset
    ds = Stage2Dataset(write_box_dataset(tmp_path / "d"), split="train", n_points=128, seed=0, center="box")
    item = ds[0]
    assert item["coarse"].shape == (128, 3) and item["gt"].shape == (200, 3)
    # the union of the four views back-projects onto the box surface: distance of each coarse point to
    # the box (signed-distance magnitude in the box frame) is within the pixel footprint, ~0.19 m at 5 m
    box, p = item["box"].numpy(), item["coarse"].numpy().astype(float)
    c, s = np.cos(box[6]), np.sin(box[6])
    q = np.abs(p @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])) - box[3:6] / 2  # p in the box frame
    dist = np.abs(np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0))
    assert np.median(dist) < 0.05 and dist.max() < 0.19


def _distance_to_box(points, box, center):
    c, s = np.cos(box[6]), np.sin(box[6])
    q = np.abs((points - (box[:3] - center)) @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])) - box[3:6] / 2
    return np.abs(np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0))


def test_stage2_augmentation_turns_and_mirrors_clouds_and_box_together(tmp_path):
    from rimr.dataset.stage2 import Stage2Dataset
    root = write_box_dataset(tmp_path / "d")
    plain = Stage2Dataset(root, split="train", n_points=128, seed=0, center="coarse")
    turned = Stage2Dataset(root, split="train", n_points=128, seed=0, center="coarse", augment=True)
    item, yaws = plain[0], []
    for epoch in range(6):
        turned.set_epoch(epoch)
        plain.set_epoch(epoch)
        a, b = turned[0], plain[0]
        pa, ga, pb = (x.numpy().astype(float) for x in (a["coarse"], a["gt"], b["coarse"]))
        center = a["center"].numpy()
        # a rigid motion about the centre: distances between the clouds are kept ...
        assert np.allclose(np.linalg.norm(pa, axis=1), np.linalg.norm(pb, axis=1), atol=1e-5)
        assert np.allclose(pa[:, 2], pb[:, 2], atol=1e-6)
        # ... and the turned clouds lie on the turned box as the originals lie on theirs
        assert np.median(_distance_to_box(pa, a["box"].numpy(), center)) < 0.05
        assert np.median(_distance_to_box(ga, a["box"].numpy(), center)) < 1e-3
        yaws.append(float(a["box"][6]))
    assert len({round(y, 3) for y in yaws}) == 6  # a new pose each epoch
    assert np.median(_distance_to_box(item["gt"].numpy(), item["box"].numpy(), item["center"].numpy())) < 1e-3


def test_cli_train_predict_evaluate_end_to_end(tmp_path):
    import json

    from click.testing import CliRunner

    from rimr.cli.main import cli
    from rimr.models.pointcloud_io import read_ply
    data = write_box_dataset(tmp_path / "data")
    runner = CliRunner()
    tiny = [a for s in TINY + ["train.log_every=2"] for a in ("--set", s)]
    ckpts = []
    for variant in ("3drimr", "fold"):
        run = tmp_path / variant
        res = runner.invoke(cli, ["train", "stage2", "--variant", variant, "--data", str(data), "--out", str(run),
                                  "--config", "cpu", "--max-steps", "2", *tiny], catch_exceptions=False)
        assert res.exit_code == 0, res.output
        assert "done at step 2" in res.output and (run / "log.csv").is_file()
        ckpts.append(str(run / "checkpoint.pt"))
    # resume continues to step 3 with the stored configuration
    res = runner.invoke(cli, ["train", "stage2", "--variant", "fold", "--data", str(data), "--out",
                              str(tmp_path / "fold"), "--resume", "--max-steps", "3"], catch_exceptions=False)
    assert res.exit_code == 0 and "done at step 3" in res.output, res.output
    res = runner.invoke(cli, ["predict", "stage2", "--checkpoint", ckpts[0], "--data", str(data),
                              "--out", str(tmp_path / "pred"), "--with-input", "--figures", "1"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    plys = sorted((tmp_path / "pred").glob("sample-??????.ply"))
    assert len(plys) == 2 and read_ply(plys[0])[0].shape == (64, 3)  # m_points of the FC decoder
    assert len(list((tmp_path / "pred").glob("*-input.ply"))) == 2 and len(list((tmp_path / "pred").glob("*.png"))) == 1
    # PLY files are in the world frame: the GT written beside the prediction is the dataset's, uncentred
    from rimr.dataset.shards import open_dataset
    i = int(plys[0].stem.split("-")[1])
    world_gt = open_dataset(data).read(i, ["object/points"])["object/points"]
    assert np.allclose(read_ply(plys[0].with_name(plys[0].stem + "-gt.ply"))[0], world_gt, atol=1e-5)
    res = runner.invoke(cli, ["evaluate", "stage2", "--checkpoint", *ckpts, "--data", str(data),
                              "--out", str(tmp_path / "eval")], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    metrics = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    for name in ("3drimr", "fold", "coarse_input"):
        m = metrics[name]
        assert m["count"] == 2 and "std" in m["chamfer_m"]
        assert set(m["iou"]) == {"0.05", "0.1", "0.2"} and set(m["fscore"]) == {"0.02", "0.05", "0.1"}
    # the numbers, recomputed here: the 3drimr row from the PLY files `predict` wrote for the same
    # checkpoint and split, the coarse input from the items the evaluation read
    per_sample = [float(brute_chamfer(torch.from_numpy(read_ply(p)[0])[None],
                                      torch.from_numpy(read_ply(p.with_name(p.stem + "-gt.ply"))[0])[None]))
                  for p in plys]
    assert metrics["3drimr"]["chamfer_m"]["mean"] == pytest.approx(np.mean(per_sample), rel=1e-4)
    from rimr.dataset.stage2 import Stage2Dataset
    items = Stage2Dataset(data, split="test", n_points=64, sampling="fps", seed=0)
    coarse = [float(brute_chamfer(it["coarse"][None], it["gt"][None])) for it in items]
    assert metrics["coarse_input"]["chamfer_m"]["mean"] == pytest.approx(np.mean(coarse), rel=1e-5)
    assert metrics["coarse_input"]["chamfer_m"]["std"] == pytest.approx(np.std(coarse), rel=1e-4)
    assert "| coarse_input |" in res.output and "3DRIMR cars" in res.output
    assert metrics["fold"]["output_points"] == 32 and metrics["3drimr"]["output_points"] == 64
    res = runner.invoke(cli, ["evaluate", "stage2", "--checkpoint", ckpts[1], "--data", str(data),
                              "--output-points", "16", "--out", str(tmp_path / "eval16")], catch_exceptions=False)
    assert json.loads((tmp_path / "eval16" / "metrics.json").read_text())["fold"]["output_points"] == 16
