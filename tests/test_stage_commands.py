"""One set of train / predict / evaluate commands for both stages: the same output policy, checked
checkpoints (stage, rig, no pickled objects), one-line errors for bad options."""
import csv
import os

import numpy as np
import pytest
import torch

from rimr.cli.main import main
from rimr.models.stages import load_checkpoint

from cli_runs import run_main
from tiny_datasets import write_box_dataset, write_radar_dataset

STAGE1 = ["--config", "cpu", "--set", "train.num_workers=0", "--set", "optim.batch_size=2", "--set",
          "task.output_size=[32, 32]", "--set", "train.log_every=1", "--set", "train.checkpoint_every=1000"]
STAGE2 = ["--config", "cpu"] + [a for s in ("task.n_points=64", "task.m_points=64", "task.mlp1=[16, 32]",
                                             "task.mlp2=[32, 64]", "task.fc_hidden=[64, 64]", "task.d_hidden=32",
                                             "optim.batch_size=4", "train.log_every=1", "train.image_every=0",
                                             "train.checkpoint_every=1000") for a in ("--set", s)]


def rimr(args, capsys):
    return run_main(main, args, capsys)


def error_line(code, err):
    """The one error line of a refused command (exit status 2)."""
    assert code == 2, err
    lines = [line for line in err.splitlines() if line.startswith("rimr: error: ")]
    assert len(lines) == 1, err
    return lines[0]


@pytest.fixture(scope="module")
def stage1_data(tmp_path_factory):
    return write_radar_dataset(tmp_path_factory.mktemp("s1") / "data")


@pytest.fixture(scope="module")
def stage2_data(tmp_path_factory):
    return write_box_dataset(tmp_path_factory.mktemp("s2") / "data")


@pytest.fixture(scope="module")
def runs(stage1_data, stage2_data, tmp_path_factory):
    """A two-step run of each stage."""
    root = tmp_path_factory.mktemp("runs")
    out = {}
    for stage, data, options in (("stage1", stage1_data, STAGE1), ("stage2", stage2_data, STAGE2)):
        out[stage] = root / stage
        main(["train", stage, "--data", str(data), "--out", str(out[stage]), "--max-steps", "2", *options])
    return out


def log_steps(run):
    return [int(r["step"]) for r in csv.DictReader((run / "log.csv").open())]


def tb_scalars(path, tag):
    """[(step, value)] of one scalar tag in a TensorBoard event file, in file order."""
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader
    out = []
    for event in EventFileLoader(str(path)).Load():
        for value in event.summary.value if event.HasField("summary") else ():
            if value.tag == tag:
                number = value.simple_value if value.HasField("simple_value") else \
                    float(np.frombuffer(value.tensor.tensor_content, np.float32)[0]) if value.tensor.tensor_content \
                    else float(value.tensor.float_val[0])
                out.append((event.step, number))
    return out


@pytest.mark.parametrize("stage", ["stage1", "stage2"])
def test_an_existing_run_is_refused_without_resume_or_overwrite(stage, runs, stage1_data, stage2_data, tmp_path,
                                                                capsys):
    import shutil
    run = tmp_path / "run"
    shutil.copytree(runs[stage], run)
    data, options = (stage1_data, STAGE1) if stage == "stage1" else (stage2_data, STAGE2)
    train = ["train", stage, "--data", data, "--out", run, *options]
    before = (run / "checkpoint.pt").read_bytes()
    line = error_line(*rimr(train + ["--max-steps", 3], capsys)[::2])
    assert f"{run}: holds a run (checkpoint.pt, log.csv, config.json" in line and "--resume" in line
    assert (run / "checkpoint.pt").read_bytes() == before and log_steps(run) == [1, 2]  # untouched
    assert "not both" in error_line(*rimr(train + ["--resume", "--overwrite"], capsys)[::2])
    # --resume continues; a row and a TensorBoard event logged after the checkpoint (a killed run)
    # are dropped and redone, and TensorBoard keeps one event file
    with (run / "log.csv").open("a") as f:
        f.write("3" + ",0" * (len(next(csv.reader((run / "log.csv").open()))) - 1) + "\n")
    from torch.utils.tensorboard import SummaryWriter
    late = SummaryWriter(str(run / "tb"))
    late.add_scalar("G_total", 999.0, 3)
    late.close()
    assert len(list((run / "tb").glob("events.out.tfevents.*"))) == 2
    code, out, err = rimr(train + ["--resume", "--max-steps", 4], capsys)
    assert code == 0 and "done at step 4" in out, err
    assert log_steps(run) == [1, 2, 3, 4] and load_checkpoint(run / "checkpoint.pt")["step"] == 4
    files = list((run / "tb").glob("events.out.tfevents.*"))
    assert len(files) == 1
    totals = tb_scalars(files[0], "G_total")
    assert [step for step, _ in totals] == [1, 2, 3, 4] and 999.0 not in [v for _, v in totals]
    assert dict(totals)[3] == pytest.approx(next(float(r["G_total"]) for r in csv.DictReader((run / "log.csv").open())
                                                 if r["step"] == "3"), rel=1e-5)
    assert not (run / ".lock").exists()  # the lock goes with the run
    # a resume of a run already at its --max-steps does nothing and writes nothing
    before = {p: p.stat().st_mtime_ns for p in run.rglob("*")}
    code, out, err = rimr(train + ["--resume", "--max-steps", 3], capsys)
    assert code == 0 and "is at step 4 already (of 3): nothing to do" in err, err
    assert {p: p.stat().st_mtime_ns for p in run.rglob("*")} == before
    # --overwrite starts afresh: a new log, step 1 again
    code, out, err = rimr(train + ["--overwrite", "--max-steps", 1], capsys)
    assert code == 0 and "done at step 1" in out, err
    assert log_steps(run) == [1] and load_checkpoint(run / "checkpoint.pt")["step"] == 1


@pytest.mark.parametrize("stage", ["stage1", "stage2"])
def test_predicting_into_an_existing_folder(stage, runs, stage1_data, stage2_data, tmp_path, capsys):
    data = stage1_data if stage == "stage1" else stage2_data
    out = tmp_path / "pred"
    out.mkdir()
    (out / "mine.txt").write_text("keep")
    args = ["predict", stage, "--checkpoint", runs[stage] / "checkpoint.pt", "--data", data, "--out", out]
    extra = ["--workers", 0] if stage == "stage1" else []
    line = error_line(*rimr(args + extra, capsys)[::2])
    assert f"{out}: exists and is not empty; use --overwrite" in line and (out / "mine.txt").read_text() == "keep"
    code, _, err = rimr(args + extra + ["--overwrite"], capsys)
    assert code == 0, err
    names = sorted(p.name for p in out.iterdir())
    assert "mine.txt" not in names and names == (["manifest.json", "shard-00000.h5", "shard-00001.h5"]
                                                 if stage == "stage1" else ["sample-000006.ply", "sample-000007.ply"])
    assert not [p for p in tmp_path.iterdir() if p.name != "pred"]  # no temporary left beside it


def test_evaluate_refuses_a_tolerance_that_is_not_positive(runs, stage1_data, tmp_path, capsys):
    for tolerance in ("0", "-0.1", "nan"):
        code, _, err = rimr(["evaluate", "stage1", "--checkpoint", runs["stage1"] / "checkpoint.pt", "--data",
                             stage1_data, "--out", tmp_path / "ev", "--tolerance", tolerance, "--workers", 0], capsys)
        assert f"--tolerance must be a positive number, got {float(tolerance)}" in error_line(code, err)
        assert not (tmp_path / "ev").exists()


def test_stage2_command_errors(runs, stage1_data, stage2_data, tmp_path, capsys):
    ckpt1, ckpt2 = runs["stage1"] / "checkpoint.pt", runs["stage2"] / "checkpoint.pt"
    train = ["train", "stage2", "--data", stage2_data, *STAGE2]
    cases = [
        (train + ["--out", tmp_path / "a", "--variant", "best"], "--variant 'best' unknown; variants: 3drimr, dpn"),
        (train + ["--out", runs["stage2"], "--variant", "fold", "--resume"], "the run is variant '3drimr', not 'fold'"),
        (["evaluate", "stage2", "--checkpoint", ckpt2, "--data", stage2_data, "--voxel-sizes", "0.1,-1"],
         "--voxel-sizes: need positive sizes in metres, got '0.1,-1'"),
        (["evaluate", "stage2", "--checkpoint", ckpt2, "--data", stage2_data, "--thresholds", "a"],
         "--thresholds: expected comma-separated numbers in metres, got 'a'"),
        (["evaluate", "stage2", "--checkpoint", ckpt2, ckpt1, "--data", stage2_data],
         f"{ckpt1}: is a 'stage1' checkpoint, not 'stage2'"),
        (["predict", "stage2", "--checkpoint", tmp_path / "none.pt", "--data", stage2_data, "--out", tmp_path / "p"],
         f"{tmp_path / 'none.pt'}: checkpoint not found"),
        (["predict", "stage2", "--checkpoint", ckpt2, "--data", tmp_path / "nothing", "--out", tmp_path / "p"],
         f"{tmp_path / 'nothing'}: dataset folder not found"),
        (["evaluate", "stage2", "--checkpoint", ckpt2, "--data", stage2_data, "--output-points", 0],
         "--output-points must be >= 1, got 0"),
    ]
    for args, message in cases:
        assert message in error_line(*rimr(args, capsys)[::2]), args
    assert not (tmp_path / "a").exists() and not (tmp_path / "p").exists()


def test_a_stage1_model_is_refused_on_data_of_another_rig(runs, tmp_path, capsys):
    # the same cube size, another chirp: the old check (cube shape only) let this through
    other = write_radar_dataset(tmp_path / "other", rig_overrides={"chirp": {"slope_hz_per_s": 30.0e12}})
    ckpt = runs["stage1"] / "checkpoint.pt"
    for args in (["predict", "stage1", "--checkpoint", ckpt, "--data", other, "--out", tmp_path / "p"],
                 ["evaluate", "stage1", "--checkpoint", ckpt, "--data", other]):
        line = error_line(*rimr(args, capsys)[::2])
        assert f"{ckpt}: trained on rig '3drimr-2snap'" in line
        assert "differs in 1 field(s) the model depends on: chirp.slope_hz_per_s 29982000000000.0 vs " \
               "30000000000000.0" in line
    from rimr.cli.reconstruct import reconstruct_sample
    from rimr.simulator.errors import RimrError
    with pytest.raises(RimrError, match="differs in 1 field"):
        reconstruct_sample(ckpt, runs["stage2"] / "checkpoint.pt", other, 0)


class _Payload:
    """Unpickling this object would create the marker folder."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.makedirs, (str(self.marker),)


def test_a_planted_pickle_payload_does_not_run(runs, stage2_data, tmp_path, capsys):
    marker = tmp_path / "payload-ran"
    ckpt = torch.load(runs["stage2"] / "checkpoint.pt", weights_only=True)
    ckpt["extra"] = _Payload(marker)  # a well-formed checkpoint with one crafted object in it
    evil = tmp_path / "evil.pt"
    torch.save(ckpt, evil)
    for args in (["predict", "stage2", "--checkpoint", evil, "--data", stage2_data, "--out", tmp_path / "p"],
                 ["evaluate", "stage2", "--checkpoint", evil, "--data", stage2_data],
                 ["train", "stage2", "--data", stage2_data, "--out", tmp_path, "--resume"]):
        if args[0] == "train":
            evil.rename(tmp_path / "checkpoint.pt")
        line = error_line(*rimr(args, capsys)[::2])
        assert "holds os.makedirs, not only tensors and plain data; refused without running it" in line, line
    assert not marker.exists()
    # the same file is what an unsafe load would have run
    torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    assert marker.is_dir()


def test_rimr_help_does_not_import_the_trainer():
    """The stage commands load when used: `rimr --help` works where torch cannot be imported."""
    import subprocess
    import sys
    code = "import sys\nsys.modules['torch'] = None\nfrom rimr.cli.main import main\nmain(['--help'])\n"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    for name in ("train", "predict", "evaluate", "reproduce", "reconstruct"):
        assert f"  {name} " in out.stdout


def test_training_takes_the_preset_that_fits_the_machine(stage2_data, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    small = [a for a in STAGE2 if a not in ("--config", "cpu")]
    code, _, err = rimr(["train", "stage2", "--data", stage2_data, "--out", tmp_path / "r", "--max-steps", 1,
                         *small], capsys)
    assert code == 0, err
    assert "no --config and no GPU: using the cpu preset (--config paper for the paper's sizes" in err
    assert "(training config preset stage2-cpu)" in err


def test_a_failed_fresh_run_leaves_nothing_and_a_verified_one_says_the_data_is_corrupt(stage2_data, tmp_path,
                                                                                        capsys):
    import shutil
    data = tmp_path / "data"
    shutil.copytree(stage2_data, data)
    shard = data / "shard-00000.h5"
    import h5py
    with h5py.File(shard, "r") as f:  # a byte inside the first depth chunk (checksummed by HDF5 too)
        offset = f["camera/depth"].id.get_chunk_info(0).byte_offset
    raw = bytearray(shard.read_bytes())
    raw[offset + 16] ^= 0x5A  # flipped bytes, the manifest's sha256 now stale
    shard.write_bytes(bytes(raw))
    train = ["train", "stage2", "--data", data, "--out", tmp_path / "run", "--max-steps", 1, *STAGE2]
    assert f"{shard}: sha256" in error_line(*rimr(train, capsys)[::2])
    assert not (tmp_path / "run").exists()
    # --no-verify skips the check: the damaged chunk is then found when a batch reads it, in a loader
    # worker or not, and the run folder made for the run goes again
    line = error_line(*rimr(train + ["--no-verify"], capsys)[::2])
    assert f"{shard}: cannot read camera/depth of sample" in line
    assert not (tmp_path / "run").exists()


def test_a_loader_workers_error_reaches_the_user_as_its_message(runs, stage1_data, tmp_path, capsys):
    """A corrupt chunk in a later shard, found by a DataLoader worker process of predict (the data
    check skipped): the user sees the worker's one-line message, not torch's re-raised traceback,
    and no prediction folder is left (the first shard had been predicted already)."""
    import shutil

    import h5py
    data = tmp_path / "data"
    shutil.copytree(stage1_data, data)
    shard = data / "shard-00001.h5"
    with h5py.File(shard, "r") as f:
        offset = f["radar/if"].id.get_chunk_info(0).byte_offset
    raw = bytearray(shard.read_bytes())
    raw[offset + 64] ^= 0xFF
    shard.write_bytes(bytes(raw))
    out = tmp_path / "pred"
    code, _, err = rimr(["predict", "stage1", "--checkpoint", runs["stage1"] / "checkpoint.pt", "--data", data,
                         "--out", out, "--workers", 2, "--no-verify"], capsys)
    line = error_line(code, err)
    assert line.startswith(f"rimr: error: {shard}: cannot read radar/if of sample 2 (") and "Traceback" not in err
    assert "shard-00000.h5: 4 views predicted" in err  # the worker error came after the first shard
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data"]
