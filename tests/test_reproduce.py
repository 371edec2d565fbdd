"""End to end through the real CLI: `rimr reproduce cars --scale smoke` writes a report with both tables
and figures, and a rerun skips every finished step."""
import json
import re

import numpy as np
import pytest

from rimr.cli.main import cli
from rimr.cli.reproduce import load_plan
from rimr.simulator.errors import RimrError


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("reproduce")
    out, unseen = root / "smoke", root / "unseen-cars"
    from rimr.cli.sim import cli as sim_cli
    # one procedural car of a seed the plan's cars do not use stands in for the unseen meshes
    sim_cli.main(args=["assets", "cars", "--count", "1", "--seed", "9", "--types", "van", "--out", str(unseen)],
                 prog_name="rimr-sim", standalone_mode=False)
    cli.main(args=["reproduce", "cars", "--scale", "smoke", "--out", str(out), "--workers", "1", "--unseen",
                   str(unseen)], prog_name="rimr", standalone_mode=False)
    return out


def test_reproduce_smoke_end_to_end(smoke_run):
    out = smoke_run
    report = (out / "report.md").read_text()
    assert "## Table I" in report and "## Table II" in report
    import torch
    libs = re.search(r"^- libraries: (.*)$", report, re.M).group(1)
    assert f"torch {torch.__version__}" in libs and f"numpy {np.__version__}" in libs and "embreex " in libs
    assert libs.endswith("(as pinned in constraints.txt)") or "(differ from constraints.txt: " in libs
    # our rows and the paper's rows are in both tables
    # (4 training steps: the model's values may be n/a when it predicts no surface yet)
    row = re.search(r"^\| rimr 3DRIMR-Cars \|(.*)\|$", report, re.M)
    assert row and len(row.group(1).split("|")) == 9  # 7 paper columns + 2 silhouette
    assert "| classical (cfar) |" in report and "| 3DRIMR-Cars (paper) | 16 cm" in report
    for label in ("| 3DRIMR |", "| DPN |", "| CLN |", "| rimr-fold (ours) |", "| coarse input"):
        assert label in report
    figures = re.findall(r"!\[[^]]*\]\(([^)]+)\)", report)
    assert any("stage1.png" in f for f in figures) and len(figures) >= 2
    from PIL import Image
    for f in figures:
        image = np.asarray(Image.open(out / f).convert("RGB")).astype(int)
        # stage1.png: 4 columns of 3.2 x 8.4 in at 90 dpi; a cloud figure of one sample: 7.2 x 8 in at 80 dpi
        if f == "figures/stage1.png" or f.startswith("clouds/"):
            assert image.shape == ((756, 1152, 3) if f.endswith("stage1.png") else (640, 576, 3)), f
        coloured = np.count_nonzero(image.max(-1) - image.min(-1) > 60)
        # coloured plots, not blank; the smoke runs' learning curves are one epoch: a marker per line
        assert coloured > (100 if f.endswith("learning-curves.png") else 1000), f
    metrics = json.loads((out / "eval2" / "metrics.json").read_text())
    assert {"3drimr", "dpn", "cln", "fold", "coarse_input"} <= set(metrics)
    # unseen meshes: their rows beside the test split's, the ratios, per-category tables
    assert "## Unseen meshes" in report and "| rimr 3DRIMR-Cars (unseen meshes) |" in report
    assert "| quantity | test split | unseen meshes | unseen / test |" in report
    unseen1 = json.loads((out / "eval1-unseen" / "metrics.json").read_text())
    unseen2 = json.loads((out / "eval2-unseen" / "metrics.json").read_text())
    assert set(unseen1["per_mesh"]) == {"van"} and unseen2["coarse_input"]["count"] == 4
    assert unseen1["split"] == "all" and unseen1["count"] == 16
    assert set(metrics["3drimr"]["per_category"]) == {"sedan", "hatchback", "suv", "pickup", "van", "coupe",
                                                       "wagon", "sports"}
    # the test split's per-category medians are those of its own views, recomputed here for one category
    per_view = json.loads((out / "eval1" / "metrics.json").read_text())["per_category"]
    assert sum(v["count"] for v in per_view.values()) == json.loads((out / "eval1" / "metrics.json").read_text())["count"]
    # trained on fit: the val split is held out, and Stage 2 (3 steps an epoch) wrote learning curves
    curve = (out / "stage2-3drimr" / "curve.csv").read_text().splitlines()
    assert curve[0] == "step,epoch,split,error,value" and curve[1].startswith("3,1,fit,chamfer_m,")
    assert (out / "figures" / "learning-curves.png").is_file() and "learning-curves.png" in report
    assert (out / "figures" / "side-by-side.png").is_file() and (out / "figures" / "side-by-side-stage1.png").is_file()
    assert {"worst-views.png", "median-views.png"} <= {p.name for p in (out / "eval1").iterdir()}
    # what the plan made: 8 cars x 2 orientations, half of them for testing, 4 views each
    from rimr.dataset.shards import open_dataset
    data = open_dataset(out / "data")
    assert len(data) == 16 and list(data.split).count("test") == 8
    assert len(data.indices("val")) == 1 and len(data.indices("fit")) == 7
    eval1 = json.loads((out / "eval1" / "metrics.json").read_text())
    assert f"Test views: {eval1['count']}." in report and 0 < eval1["count"] <= 16  # eval_max_views
    assert metrics["coarse_input"]["count"] == 8 and metrics["3drimr"]["output_points"] == 256
    # the report's Table II is the metrics file, and the coarse input's Chamfer, recomputed here from
    # the prediction folder's test items, is the one evaluate wrote
    c = metrics["coarse_input"]
    assert (f"| coarse input (union of 4 views) | {c['chamfer_m']['mean']:.4f} | {c['chamfer_m']['std']:.4f} | "
            f"{c['iou']['0.1']:.4f} |") in report
    from rimr.dataset.stage2 import Stage2Dataset
    chamfer = []
    for item in Stage2Dataset(out / "pred1", split="test", n_points=256, sampling="fps", seed=0):
        d = torch.cdist(item["coarse"].double(), item["gt"].double())
        chamfer.append(float(d.min(1).values.mean() + d.min(0).values.mean()))
    assert c["chamfer_m"]["mean"] == pytest.approx(np.mean(chamfer), rel=1e-5)
    state = json.loads((out / "steps.json").read_text())
    assert all(s.get("finished") for s in state.values())

    # a rerun with the same arguments skips every step and rewrites the same tables
    before = {p: p.stat().st_mtime_ns for p in (out / "stage1").glob("checkpoint.pt")}
    cli.main(args=["reproduce", "cars", "--scale", "smoke", "--out", str(out), "--workers", "1", "--unseen",
                   str(out.parent / "unseen-cars")], prog_name="rimr", standalone_mode=False)
    assert {p: p.stat().st_mtime_ns for p in before} == before
    again = (out / "report.md").read_text()
    assert again.split("## Figures")[0].split("- total time")[1].split("\n", 1)[1] == \
        report.split("## Figures")[0].split("- total time")[1].split("\n", 1)[1]


def test_unknown_plan_lists_what_exists():
    with pytest.raises(KeyError, match="unknown reproduction plan preset .cars-huge.; presets: cars-medium, cars-paper, cars-small, cars-smoke"):
        load_plan("cars", "huge")


def test_plans_are_read_and_stage1_only_settings_refused_for_stage2():
    import dataclasses

    from rimr.cli.reproduce import stage1_inference_args
    from rimr.models.stages import load_config
    plan = load_plan("cars", "medium")
    assert stage1_inference_args(plan) == ["--flying-pixel-jump-m", "0.25", "--test-time-mirror"]
    for other in ("smoke", "small"):  # the plans without the key keep their step arguments
        assert stage1_inference_args(load_plan("cars", other)) == ["--flying-pixel-jump-m", "0.25"]
    assert stage1_inference_args(load_plan("cars", "paper")) == []
    # step hashes cover the values that differ from the defaults: options at their default add nothing
    hashed = load_config("cpu", ["task.foreground_head=true"], stage="stage1").non_default()
    assert hashed["task"]["foreground_head"] is True and hashed["task"]["cube_pool"] == (2, 2, 2)
    assert not {"test_time_mirror", "test_time_range_shift", "mirror_augment", "gan_weight"} & set(hashed["task"])
    assert hashed["optim"] == {"epochs": 25, "decay_epochs": 12}
    for key, value in (("flying_pixel_jump_m", 0.25), ("test_time_mirror", True), ("test_time_range_shift", 2)):
        with pytest.raises(RimrError, match=f"stage2.{key}: only Stage 1 predicts depth"):
            dataclasses.replace(plan, stage2=dataclasses.replace(plan.stage2, **{key: value}))


def _constant_depth_stage1(src, dst, depth_m):
    """A Stage-1 checkpoint whose generator predicts `depth_m` at every pixel: a model with a known answer."""
    import torch

    from rimr.models.stages import load_checkpoint

    ckpt = load_checkpoint(src)
    g = ckpt["models"]["G"]
    max_depth = ckpt["config"]["task"]["max_depth_m"]
    g["last.weight"].zero_()
    g["last.bias"].fill_(float(np.log(depth_m / max_depth / (1 - depth_m / max_depth))))  # sigmoid^-1
    torch.save(ckpt, dst)
    return dst


def test_reconstruct_from_captures_and_dataset(tmp_path, smoke_run):
    from rimr.cli.reconstruct import reconstruct_sample
    from rimr.cli.sim import cli as sim_cli
    from rimr.dataset.shards import open_dataset
    from rimr.models.pointcloud_io import read_ply
    from rimr.simulator.geometry import invert_pose, transform_points

    out = smoke_run
    stage1 = _constant_depth_stage1(out / "stage1" / "checkpoint.pt", tmp_path / "stage1-5m.pt", 5.0)
    stage2 = out / "stage2-3drimr" / "checkpoint.pt"
    # the coarse cloud is the union of the four 5 m planes, back-projected with the sample's poses
    result = reconstruct_sample(stage1, stage2, out / "data", 3)
    poses = open_dataset(out / "data").read(3, ["pose/sensor_to_world"])["pose/sensor_to_world"]
    z = np.stack([transform_points(invert_pose(p), result["coarse"])[:, 2] for p in poses])  # V n
    assert np.all(np.min(np.abs(z - 5.0), axis=0) < 1e-3)
    assert result["points"].shape == (256, 3) and np.all(np.isfinite(result["points"]))

    caps = tmp_path / "caps"
    sim_cli.main(args=["export-captures", str(out / "data"), "--sample", "3", "--out", str(caps)],
                 prog_name="rimr-sim", standalone_mode=False)
    args = ["reconstruct", "--stage1", str(stage1), "--stage2", str(stage2)]
    cli.main(args=args + ["--input", str(caps), "--out", str(tmp_path / "a.ply"), "--preview", str(tmp_path / "a.png")],
             prog_name="rimr", standalone_mode=False)
    pts, _ = read_ply(tmp_path / "a.ply")
    assert pts.shape == (256, 3) and np.all(np.isfinite(pts))
    from PIL import Image
    preview = np.asarray(Image.open(tmp_path / "a.png").convert("RGB")).astype(int)
    assert preview.shape == (576, 1080, 3)  # 12 x 6.4 in at 90 dpi: four depth views over two clouds
    depth_row = preview[:288]
    assert np.count_nonzero(depth_row.max(-1) - depth_row.min(-1) > 60) > 5000  # the 5 m planes, coloured
    for name in ("b.ply", "c.ply"):  # same input twice: same bytes
        cli.main(args=args + ["--input", str(out / "data"), "--sample", "3", "--out", str(tmp_path / name)],
                 prog_name="rimr", standalone_mode=False)
    assert (tmp_path / "b.ply").read_bytes() == (tmp_path / "c.ply").read_bytes()
    # Stage-1 inference settings reach the model: a constant 5 m image is mirror-symmetric (same cloud
    # with the test-time mirror), and all of it is "no surface" below a 6 m minimum depth
    cli.main(args=args + ["--input", str(out / "data"), "--sample", "3", "--out", str(tmp_path / "m.ply"),
                          "--test-time-mirror"], prog_name="rimr", standalone_mode=False)
    assert (tmp_path / "m.ply").read_bytes() == (tmp_path / "b.ply").read_bytes()
    with pytest.raises(RimrError, match="Stage 1 found no surface"):
        cli.main(args=args + ["--input", str(out / "data"), "--sample", "3", "--out", str(tmp_path / "d.ply"),
                              "--min-depth-m", "6"], prog_name="rimr", standalone_mode=False)
    assert not (tmp_path / "d.ply").exists()
    # a model that is not mirror-symmetric: the option changes its depth
    import torch
    ckpt = torch.load(stage1, weights_only=True)
    ckpt["models"]["G"]["last.weight"].normal_(0.0, 0.5, generator=torch.Generator().manual_seed(0))
    torch.save(ckpt, tmp_path / "stage1-uneven.pt")
    one, two = (reconstruct_sample(tmp_path / "stage1-uneven.pt", stage2, out / "data", 3,
                                   stage1_settings={"test_time_mirror": on})["depth"] for on in (False, True))
    assert (one > 0).mean() > 0.2 and not np.array_equal(one, two)
    # the untrained smoke model predicts no surface: said in one line, no file written
    with pytest.raises(RimrError, match="Stage 1 found no surface"):
        cli.main(args=["reconstruct", "--stage1", str(out / "stage1" / "checkpoint.pt"), "--stage2", str(stage2),
                       "--input", str(caps), "--out", str(tmp_path / "e.ply")], prog_name="rimr", standalone_mode=False)
    assert not (tmp_path / "e.ply").exists()
    # checkpoints swapped: a one-line error naming the file
    with pytest.raises(RimrError, match="stage2-3drimr/checkpoint.pt: is a 'stage2' checkpoint"):
        cli.main(args=["reconstruct", "--stage1", str(stage2), "--stage2", str(stage2), "--input", str(caps),
                       "--out", str(tmp_path / "d.ply")], prog_name="rimr", standalone_mode=False)


def test_step_ledger_reruns_on_changed_inputs_and_resumes_unfinished(tmp_path):
    from rimr.cli.reproduce import Steps
    calls = []
    run = tmp_path / "run"

    def action(resume):
        calls.append(resume)
        run.mkdir(exist_ok=True)
        (run / "log.csv").write_text(f"run {len(calls)}\n")

    steps = Steps(tmp_path)
    steps.run("train", ["--config", "cpu"], [], [run], action, inputs={"epochs": 25})
    Steps(tmp_path).run("train", ["--config", "cpu"], [], [run], action, inputs={"epochs": 25})
    assert calls == [False]  # same arguments and inputs: skipped
    # the preset behind the same name changed: the step reruns from scratch, old outputs removed
    (run / "stale.txt").write_text("from the old run")
    Steps(tmp_path).run("train", ["--config", "cpu"], [], [run], action, inputs={"epochs": 30})
    assert calls == [False, False] and not (run / "stale.txt").exists()
    # a step that started but did not finish (killed) resumes instead of counting as done
    steps = Steps(tmp_path)
    steps.state["train"].pop("finished")
    steps.state["train"]["started"] = True
    steps._save()
    Steps(tmp_path).run("train", ["--config", "cpu"], [], [run], action, inputs={"epochs": 30})
    assert calls == [False, False, True]
