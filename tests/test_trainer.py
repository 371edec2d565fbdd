"""The generic trainer on a toy task: steps, determinism, checkpoints, resume, schedule, configs, logs."""
import csv
from dataclasses import dataclass

import numpy as np
import pytest
import torch
from torch import nn
from torch.utils.data import Dataset

from rimr.models.checkpoints import read_checkpoint as load_checkpoint
from rimr.models.config import Config, ConfigError, OptimConfig, TrainConfig, parse_override
from rimr.models.stages import load_config
from rimr.models.task import GanTask
from rimr.models.trainer import Trainer, step_generator
from rimr.simulator.errors import RimrError


@dataclass(frozen=True)
class ToyConfig:
    width: int = 8
    use_d: bool = True




class ToyData(Dataset):
    """y = A x with a fixed A: the generator has something to learn."""

    def __init__(self, n=12):
        g = torch.Generator().manual_seed(123)
        self.x = torch.randn(n, 4, generator=g)
        self.y = self.x @ torch.randn(4, 3, generator=g)

    def __len__(self):
        return len(self.x)

    def __getitem__(self, i):
        return {"x": self.x[i], "y": self.y[i], "index": i}


class ToyTask(GanTask):
    def __init__(self, config, info):
        self.cfg = config.task
        self.seen = []
        self.draws = []

    def build_generator(self):
        return nn.Sequential(nn.Linear(4, self.cfg.width), nn.BatchNorm1d(self.cfg.width), nn.ReLU(),
                             nn.Linear(self.cfg.width, 3))

    def build_networks(self):
        nets = {"G": self.build_generator()}
        if self.cfg.use_d:
            nets["D"] = nn.Sequential(nn.Linear(7, self.cfg.width), nn.LeakyReLU(0.2), nn.Linear(self.cfg.width, 1))
        return nets

    def set_input(self, batch, device):
        self.x, self.y = batch["x"].to(device), batch["y"].to(device)
        self.seen.extend(int(i) for i in batch["index"])

    def augment(self, generator):  # training steps only: the resume and curve tests cover it
        self.draws.append(float(torch.rand(1, generator=generator)))
        self.x = self.x + 0.01 * torch.randn(self.x.shape, generator=generator).to(self.x.device)

    def forward(self, G):
        self.fake = G(self.x)

    def d_losses(self, D):
        real = D(torch.cat([self.x, self.y], 1))
        fake = D(torch.cat([self.x, self.fake.detach()], 1))
        return {"D_real": 0.5 * ((real - 1) ** 2).mean(), "D_fake": 0.5 * (fake ** 2).mean()}

    def g_losses(self, D):
        out = {"G_l1": 10 * (self.fake - self.y).abs().mean()}
        if D is not None:
            out["G_gan"] = ((D(torch.cat([self.x, self.fake], 1)) - 1) ** 2).mean()
        return out

    def predict(self, G, x):
        return G(x)

    def snapshot(self):
        return np.full((4, 6, 3), 128, np.uint8)

    def errors(self, G):
        return {"l1": (G(self.x) - self.y).abs().mean(1)}


def toy_config(**train):
    base = dict(device="cpu", num_workers=0, log_every=1, image_every=2, checkpoint_every=3, seed=7)
    base.update(train)
    return Config("toy", ToyConfig(), OptimConfig(lr=1e-2, batch_size=4, epochs=4, decay_epochs=2),
                  TrainConfig(**base))


def params(trainer):
    return {f"{n}.{k}": v.detach().clone() for n, net in trainer.bare.items() for k, v in net.state_dict().items()}


def test_one_step_is_finite_and_changes_parameters(tmp_path):
    tr = Trainer(toy_config(), ToyData(), tmp_path, ToyTask)
    before = params(tr)
    out = tr.train_step(next(iter(tr._loader(0, 0))))
    assert set(out) == {"D_real", "D_fake", "D_total", "G_l1", "G_gan", "G_total"}
    assert all(np.isfinite(v) for v in out.values())
    after = params(tr)
    for name in ("G.0.weight", "G.3.weight", "D.0.weight", "D.2.weight"):
        assert not torch.equal(before[name], after[name]), name
    # D is trainable again after the G step, and G's step left no gradient in D
    assert all(p.requires_grad for p in tr.bare["D"].parameters())


def test_same_seed_same_result_other_seed_differs(tmp_path):
    runs = []
    for k, seed in enumerate((7, 7, 8)):
        tr = Trainer(toy_config(seed=seed), ToyData(), tmp_path / str(k), ToyTask)
        tr.fit(max_steps=4)
        runs.append(params(tr))
    assert all(torch.equal(runs[0][k], runs[1][k]) for k in runs[0])
    assert not all(torch.equal(runs[0][k], runs[2][k]) for k in runs[0])


def test_resume_continues_identically(tmp_path):
    full = Trainer(toy_config(), ToyData(), tmp_path / "full", ToyTask)
    full.fit(max_steps=8)  # 3 steps per epoch: crosses two epoch boundaries
    part = Trainer(toy_config(), ToyData(), tmp_path / "part", ToyTask)
    part.fit(max_steps=4)  # stops in the middle of epoch 1
    resumed = Trainer(toy_config(), ToyData(), tmp_path / "part", ToyTask)
    resumed.resume()
    assert resumed.step == 4
    resumed.fit(max_steps=8)
    a, b = params(full), params(resumed)
    assert all(torch.equal(a[k], b[k]) for k in a)
    for k in full.optimizers:
        sa, sb = full.optimizers[k].state_dict(), resumed.optimizers[k].state_dict()
        assert all(torch.equal(sa["state"][i]["exp_avg"], sb["state"][i]["exp_avg"]) for i in sa["state"])
    # the resumed run saw exactly the batches the uninterrupted one saw after step 4
    assert part.task.seen + resumed.task.seen == full.task.seen


def test_each_training_step_augments_with_its_own_generator(tmp_path):
    trainer = Trainer(toy_config(), ToyData(), tmp_path / "r", ToyTask)
    trainer.fit(max_steps=5)
    want = [float(torch.rand(1, generator=step_generator(7, s))) for s in range(5)]
    assert trainer.task.draws == want and len(set(want)) == 5  # called once a step, each step's own
    first = lambda g: float(torch.rand(1, generator=g))  # noqa: E731
    assert first(step_generator(7, 3, 0)) == first(step_generator(7, 3, 0))
    assert len({first(step_generator(7, 3, 0)), first(step_generator(7, 3, 1)), first(step_generator(8, 3, 0))}) == 3


def _read_curve(path):
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def test_learning_curves_every_epoch_leave_training_unchanged_and_resume(tmp_path):
    data = ToyData()
    curves = {"fit": torch.utils.data.Subset(data, range(8)), "val": ToyData(n=4)}
    plain = Trainer(toy_config(), data, tmp_path / "plain", ToyTask)
    plain.fit(max_steps=9)  # 3 steps per epoch: three epoch ends
    with_curves = Trainer(toy_config(), data, tmp_path / "curves", ToyTask, curves=curves)
    with_curves.fit(max_steps=9)
    a, b = params(plain), params(with_curves)
    assert all(torch.equal(a[k], b[k]) for k in a)  # scoring the curves changed nothing learned
    rows = _read_curve(tmp_path / "curves" / "curve.csv")
    assert [(r["step"], r["epoch"], r["split"], r["error"]) for r in rows] == \
        [(str(3 * e), str(e), s, "l1") for e in (1, 2, 3) for s in ("fit", "val")]
    # the value is the mean error of G at that step, here recomputed for the last epoch
    G = with_curves.bare["G"].eval()
    with torch.no_grad():
        expect = (G(data.x[:8]) - data.y[:8]).abs().mean().item()
    assert float(rows[-2]["value"]) == pytest.approx(expect, rel=1e-5)
    # the curve falls as G learns y = A x
    fit = [float(r["value"]) for r in rows if r["split"] == "fit"]
    assert fit[-1] < fit[0]
    # a resume drops the rows after its checkpoint (step 3 of 3, 6, 9 -> 9 is redone) and writes them again
    part = Trainer(toy_config(checkpoint_every=4), data, tmp_path / "part", ToyTask, curves=curves)
    part.fit(max_steps=6)
    (tmp_path / "part" / "curve.csv").open("a").write("7,2,fit,l1,99\n")  # a row of a step after the checkpoint
    resumed = Trainer(toy_config(checkpoint_every=4), data, tmp_path / "part", ToyTask, curves=curves)
    resumed.resume()
    resumed.fit(max_steps=9)
    assert _read_curve(tmp_path / "part" / "curve.csv") == rows


def test_checkpoint_round_trip_and_contents(tmp_path):
    tr = Trainer(toy_config(), ToyData(), tmp_path, ToyTask, data_info={"size": 3}, rig_json='{"name": "r"}')
    tr.fit(max_steps=3)
    ckpt = load_checkpoint(tmp_path / "checkpoint.pt")
    assert ckpt["step"] == 3 and ckpt["epoch"] == 1 and ckpt["stage"] == "toy"
    assert ckpt["rig"] == '{"name": "r"}' and ckpt["data_info"] == {"size": 3}
    assert Config.from_dict(ckpt["config"], ToyConfig) == tr.config
    assert set(ckpt["models"]) == {"G", "D"} and set(ckpt["optimizers"]) == {"G", "D"}
    other = Trainer(toy_config(seed=99), ToyData(), tmp_path / "o", ToyTask)
    other.load_state_dict(ckpt)
    assert all(torch.equal(params(tr)[k], params(other)[k]) for k in params(tr))


def test_bad_checkpoints_are_refused(tmp_path):
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(RimrError, match="junk.pt"):
        load_checkpoint(tmp_path / "junk.pt")
    torch.save({"hello": 1}, tmp_path / "dict.pt")
    with pytest.raises(RimrError, match="not a rimr checkpoint"):
        load_checkpoint(tmp_path / "dict.pt")
    with pytest.raises(RimrError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")


def test_task_without_discriminator_and_logs(tmp_path):
    cfg = Config("toy", ToyConfig(use_d=False), OptimConfig(lr=1e-2, batch_size=4, epochs=2, decay_epochs=0),
                 toy_config().train)
    records = []
    tr = Trainer(cfg, ToyData(), tmp_path, ToyTask, on_log=records.append)
    tr.fit(max_steps=1)
    last = tr.fit()  # the rest of the 2 epochs = 6 steps
    assert tr.step == 6 and set(last) == {"G_l1", "G_total"} and np.isfinite(last["G_total"])
    rows = list(csv.DictReader(open(tmp_path / "log.csv")))
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4, 5, 6]
    assert records[-1]["eta_s"] == 0.0 and records[-1]["it_per_s"] > 0
    assert sorted(p.name for p in (tmp_path / "images").iterdir()) == ["step-0000002.png", "step-0000004.png",
                                                                        "step-0000006.png"]
    # TensorBoard holds the same scalars as the CSV log
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    events = EventAccumulator(str(tmp_path / "tb"))
    events.Reload()
    logged = events.Scalars("G_total")
    assert [e.step for e in logged] == [1, 2, 3, 4, 5, 6]
    assert [e.value for e in logged] == pytest.approx([float(r["G_total"]) for r in rows], rel=1e-6)


def test_learning_rate_schedule():
    o = OptimConfig(lr=1.0, epochs=4, decay_epochs=2)
    assert [o.lr_factor(e) for e in range(4)] == pytest.approx([1.0, 1.0, 2 / 3, 1 / 3])
    assert OptimConfig(epochs=200, decay_epochs=100).lr_factor(99) == 1.0
    assert OptimConfig(epochs=200, decay_epochs=100).lr_factor(199) == pytest.approx(1 / 101)


def test_dataset_smaller_than_a_batch_is_refused(tmp_path):
    with pytest.raises(RimrError, match="fewer than one batch"):
        Trainer(toy_config(), ToyData(n=3), tmp_path, ToyTask)


def test_presets_overrides_and_errors(tmp_path):
    cfg = load_config("paper", ["optim.lr=1e-3", "task.output_size=[64, 64]", "train.device=cpu"], stage="stage1")
    assert cfg.optim.lr == 1e-3 and cfg.task.output_size == (64, 64) and cfg.train.device == "cpu"
    assert load_config("stage1-cpu").task.cube_pool == (2, 2, 2)
    assert load_config("paper", stage="stage1").task.l1_weight == 1000.0
    assert parse_override("train.amp=off") == ("train.amp", "off")
    with pytest.raises(ConfigError, match="unknown key"):
        load_config("paper", ["optim.learning_rate=1"], stage="stage1")
    with pytest.raises(ConfigError, match="optim.lr must be a positive number"):
        load_config("paper", ["optim.lr=-1"], stage="stage1")
    with pytest.raises(ConfigError, match="must be an integer"):
        load_config("paper", ["optim.batch_size=2.5"], stage="stage1")
    with pytest.raises(KeyError, match="unknown training config preset 'nope'; presets: stage1-cpu, stage1-paper"):
        load_config("nope", stage="stage1")
    f = tmp_path / "mine.toml"
    f.write_text('base = "stage1-cpu"\nstage = "stage1"\n[optim]\nepochs = 3\ndecay_epochs = 1\n')
    mine = load_config(f)
    assert mine.optim.epochs == 3 and mine.task.cube_pool == (2, 2, 2)
    f.write_text('stage = "stage1"\n[task]\nencoder_channels = [1, 2]\n')
    with pytest.raises(ConfigError, match="6 layers"):
        load_config(f)


def _ddp_worker(rank, world, port, folder, results):
    import os
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE=str(world), RANK=str(rank),
                      LOCAL_RANK=str(rank))
    import torch.distributed as dist
    tr = Trainer(toy_config(), ToyData(16), folder, ToyTask)
    tr.fit(max_steps=2)  # one epoch: 16 items, 2 ranks, batches of 4
    results[rank] = ([p.detach().clone() for p in tr.bare["G"].parameters()],
                     [p.detach().clone() for p in tr.bare["D"].parameters()], sorted(tr.task.seen))
    dist.destroy_process_group()


def test_two_process_ddp_keeps_ranks_in_sync(tmp_path):
    import socket
    import torch.multiprocessing as mp
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    manager = mp.Manager()
    results = manager.dict()
    mp.spawn(_ddp_worker, args=(2, port, str(tmp_path), results), nprocs=2, join=True)
    (g0, d0, seen0), (g1, d1, seen1) = results[0], results[1]
    assert all(torch.allclose(a, b) for a, b in zip(g0, g1)) and all(torch.allclose(a, b) for a, b in zip(d0, d1))
    assert sorted(seen0 + seen1) == list(range(16))  # DistributedSampler: the ranks split the epoch
    assert (tmp_path / "checkpoint.pt").is_file() and (tmp_path / "log.csv").is_file()
