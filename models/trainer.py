"""The generic conditional-GAN trainer: one loop for every stage.

A stage plugs in with a task (`models/task.py`, `GanTask`: networks, losses, prediction) and a config
dataclass (the stage registry, `models/stages.py`). The trainer owns everything that does not depend
on the stage: device choice, mixed precision, DistributedDataParallel, the data order, Adam optimisers,
the learning-rate schedule, checkpoints, resume, CSV / TensorBoard logs, progress records and PNG
snapshots. Every module of `task.build_networks()` gets its own Adam (lr, betas from `[optim]`).

Run folder (rank 0 writes): `config.json`, `log.csv`, `curve.csv` (learning curves: at every epoch's
end, the task's `errors` averaged over each curve dataset, e.g. fit and val; the RNG state is put
back afterwards, so the curves do not change what is learned), `tb/` (TensorBoard, when it is installed),
`images/step-NNNNNNN.png`, `checkpoint.pt` (the latest; models/checkpoints.py says what it holds).
`--resume` continues identically: the data order is a pure function of (seed, epoch)
(`DistributedSampler`), a resumed epoch skips the batches already seen, the learning rate is a pure
function of the epoch, and log rows written after the checkpoint are dropped before they are redone.
TensorBoard keeps one run with one event file: on resume the events up to the checkpoint's step
are copied into the new file and the old files are removed, so steps redone are not shown twice.

Several GPUs: launch with `torchrun --nproc_per_node K rimr train ...`; the trainer reads the torchrun
environment, wraps the networks in DDP, splits the data with DistributedSampler (each rank a batch of
`optim.batch_size`), and only rank 0 logs, draws and checkpoints.
"""
from __future__ import annotations

import csv
import hashlib
import logging
import math
import os
import random
import time
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Sampler

from rimr.simulator.errors import RimrError
from rimr.simulator.files import atomic_file, write_json

from .checkpoints import rng_state, save_checkpoint, set_rng_state
from .config import Config
from .device import choose_device
from .stages import check_checkpoint, load_checkpoint
from .task import GanTask

log = logging.getLogger(__name__)

CURVE_FILE = "curve.csv"

@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    local_rank: int = 0
    world_size: int = 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(device_kind: str) -> DistInfo:
    """Join the torchrun process group when launched by torchrun (WORLD_SIZE > 1), else single process."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device_kind == "cuda" else "gloo")
    return DistInfo(dist.get_rank(), int(os.environ.get("LOCAL_RANK", "0")), dist.get_world_size())


def amp_dtype(setting: str, device: torch.device) -> torch.dtype | None:
    """Autocast dtype, or None for full precision. CPU runs in float32 unless asked otherwise."""
    if setting == "off" or (setting == "auto" and device.type != "cuda"):
        return None
    if setting == "fp16":
        return torch.float16
    if setting == "bf16" or (device.type == "cuda" and torch.cuda.is_bf16_supported()):
        return torch.bfloat16
    return torch.float16


class _ResumableSampler(Sampler[int]):
    """The DistributedSampler's order for the current epoch, minus its first `skip` indices (a resume
    in the middle of an epoch). It runs in the main process, so one persistent DataLoader serves all
    epochs: `set_epoch` before iterating."""

    def __init__(self, inner: DistributedSampler) -> None:
        self.inner, self.skip = inner, 0

    def set_epoch(self, epoch: int, skip: int = 0) -> None:
        self.inner.set_epoch(epoch)
        self.skip = skip

    def __iter__(self) -> Iterator[int]:
        for i, idx in enumerate(self.inner):
            if i >= self.skip:
                yield idx

    def __len__(self) -> int:
        return max(0, len(self.inner) - self.skip)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def step_generator(seed: int, step: int, rank: int = 0) -> torch.Generator:
    """The CPU generator of one training step's augmentation: a pure function of (seed, step, rank), so
    an interrupted and resumed run draws what the uninterrupted one drew (the global RNGs do not give
    that: a DataLoader draws from them whenever an iterator starts, i.e. also where a resume starts)."""
    digest = hashlib.sha256(f"augment/{seed}/{step}/{rank}".encode()).digest()
    return torch.Generator().manual_seed(int.from_bytes(digest[:8], "little") >> 1)


def _worker_init(worker_id: int) -> None:
    # A loader worker runs one thread: extra threads would compete with the training step's own.
    torch.set_num_threads(1)
    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)
    random.seed(seed)


class Trainer:
    """Train one task on one dataset into a run folder.

    `task_factory(config, data_info)` builds the task; `data_info` is a JSON-able dict the task needs to
    shape its networks (e.g. image size) and is stored in the checkpoint. `rig_json` is the rig read
    from the data; it travels in every checkpoint. `on_log(record)` receives progress records
    (rank 0 only): step, epoch, lr, every loss term, it/s, eta_s.
    """

    def __init__(self, config: Config, dataset: Dataset, run_dir: str | Path,
                 task_factory: Callable[[Config, dict[str, Any]], GanTask], *,
                 data_info: dict[str, Any] | None = None, rig_json: str | None = None,
                 on_log: Callable[[dict[str, Any]], None] | None = None,
                 curves: dict[str, Dataset] | None = None) -> None:
        self.config = config
        self.dataset = dataset
        self.run_dir = Path(run_dir)
        self.data_info = dict(data_info or {})
        self.rig_json = rig_json
        self.on_log = on_log
        self.curves = dict(curves or {})
        self.dist = init_distributed("cuda" if config.train.device != "cpu" and torch.cuda.is_available()
                                     else "cpu")
        self.device = choose_device(config.train.device, self.dist.local_rank)
        self.amp = amp_dtype(config.train.amp, self.device)
        self.scaler = torch.amp.GradScaler(self.device.type, enabled=self.amp == torch.float16)

        if len(dataset) < config.optim.batch_size * self.dist.world_size:
            raise RimrError(f"dataset has {len(dataset)} items, fewer than one batch "
                            f"({config.optim.batch_size} x {self.dist.world_size} processes)")
        seed_everything(config.train.seed)
        self.task = task_factory(config, self.data_info)
        nets = self.task.build_networks()
        if "G" not in nets or set(nets) - {"G", "D"}:
            raise RimrError(f"task networks must be 'G' and optionally 'D', got {sorted(nets)}")
        self.bare: dict[str, nn.Module] = {k: v.to(self.device) for k, v in nets.items()}
        self.nets: dict[str, nn.Module] = dict(self.bare)
        if self.dist.world_size > 1:
            for name, net in self.bare.items():
                if config.train.sync_batchnorm:
                    net = nn.SyncBatchNorm.convert_sync_batchnorm(net)
                    self.bare[name] = net
                ids = [self.device.index] if self.device.type == "cuda" else None
                self.nets[name] = nn.parallel.DistributedDataParallel(net, device_ids=ids)
        o = config.optim
        self.optimizers = {k: torch.optim.Adam(v.parameters(), lr=o.lr, betas=(o.beta1, o.beta2))
                           for k, v in self.bare.items()}
        self.sampler = DistributedSampler(dataset, num_replicas=self.dist.world_size, rank=self.dist.rank,
                                          shuffle=True, seed=config.train.seed, drop_last=True)
        self.steps_per_epoch = len(self.sampler) // o.batch_size
        self.total_steps = self.steps_per_epoch * o.epochs
        self.step = 0
        self._data_loader: DataLoader | None = None
        self._resumable: _ResumableSampler | None = None
        self._csv_fields: list[str] | None = None
        self._tb = None
        self._tb_missing = False
        self._resumed_at: int | None = None  #: the checkpoint step a resume started from

    # ------------------------------------------------------------------------------- state
    def state_dict(self) -> dict[str, Any]:
        return {
            "stage": self.config.stage, "config": self.config.to_dict(),
            "rig": self.rig_json, "data_info": self.data_info,
            "step": self.step, "epoch": self.step // max(1, self.steps_per_epoch),
            "models": {k: v.state_dict() for k, v in self.bare.items()},
            "optimizers": {k: v.state_dict() for k, v in self.optimizers.items()},
            "scaler": self.scaler.state_dict(),
            "rng": rng_state(),
            "extra": self.task.extra_state(),
        }

    def load_state_dict(self, ckpt: dict[str, Any], source: str = "checkpoint") -> None:
        """Take over a checkpoint of this stage (`load_checkpoint(path, stage=...)` checked that)."""
        if set(ckpt["models"]) != set(self.bare):
            raise RimrError(f"{source}: holds networks {sorted(ckpt['models'])}, expected {sorted(self.bare)}")
        try:
            for k, net in self.bare.items():
                net.load_state_dict(ckpt["models"][k])
            for k, opt in self.optimizers.items():
                opt.load_state_dict(ckpt["optimizers"][k])
        except (RuntimeError, ValueError, KeyError) as exc:
            raise RimrError(f"{source}: does not fit this configuration ({str(exc).splitlines()[0]})") from None
        self.scaler.load_state_dict(ckpt["scaler"])
        set_rng_state(ckpt["rng"])
        if ckpt.get("extra") is not None:
            self.task.load_extra_state(ckpt["extra"])
        self.step = int(ckpt["step"])

    def resume(self, path: str | Path | None = None, ckpt: dict[str, Any] | None = None) -> None:
        """Continue from a checkpoint (default RUN/checkpoint.pt) of this stage and this data's rig;
        `ckpt`: the checkpoint already read from `path`."""
        path = Path(path) if path else self.run_dir / "checkpoint.pt"
        ckpt = check_checkpoint(ckpt, path, stage=self.config.stage) if ckpt is not None else \
            load_checkpoint(path, stage=self.config.stage)
        if self.rig_json is not None and ckpt.get("rig") not in (None, self.rig_json):
            raise RimrError(f"{path}: was trained on data with another rig than this run's data")
        self.load_state_dict(ckpt, str(path))
        self._resumed_at = self.step
        self._trim_log()
        log.info("resumed from %s at step %d", path, self.step)

    def _trim_log(self) -> None:
        """Drop the log and curve rows of steps after the checkpoint: the resumed run logs them again."""
        for name in ("log.csv", CURVE_FILE):
            self._trim_rows(self.run_dir / name)

    def _trim_rows(self, path: Path) -> None:
        if not path.is_file() or not self.dist.is_main:
            return
        with path.open(newline="") as f:
            rows = list(csv.reader(f))
        if not rows:
            return
        kept = [rows[0]] + [r for r in rows[1:] if r and int(float(r[0])) <= self.step]
        if len(kept) != len(rows):
            with atomic_file(path) as tmp, tmp.open("w", newline="") as f:
                csv.writer(f).writerows(kept)

    def save_checkpoint(self) -> Path | None:
        if not self.dist.is_main:
            return None
        return save_checkpoint(self.state_dict(), self.run_dir / "checkpoint.pt")

    # ------------------------------------------------------------------------------- loop
    def _loader(self, epoch: int, skip_batches: int) -> DataLoader:
        """The one DataLoader (workers persist across epochs), set to `epoch` after `skip_batches`."""
        # A dataset with `set_epoch` draws fresh random subsets each epoch; its workers must then be
        # made anew each epoch, since persistent workers would keep the copy of the first epoch.
        per_epoch = callable(getattr(self.dataset, "set_epoch", None))
        if per_epoch:
            self.dataset.set_epoch(epoch)
        if self._data_loader is None or (per_epoch and self.config.train.num_workers > 0):
            workers = self.config.train.num_workers
            self._resumable = _ResumableSampler(self.sampler)
            self._data_loader = DataLoader(
                self.dataset, batch_size=self.config.optim.batch_size, sampler=self._resumable,
                num_workers=workers, drop_last=True, pin_memory=self.device.type == "cuda",
                persistent_workers=workers > 0 and not per_epoch, worker_init_fn=_worker_init,
                prefetch_factor=4 if workers else None)
        self._resumable.set_epoch(epoch, skip_batches * self.config.optim.batch_size)
        return self._data_loader

    def _set_lr(self, epoch: int) -> float:
        lr = self.config.optim.lr * self.config.optim.lr_factor(epoch)
        for opt in self.optimizers.values():
            for group in opt.param_groups:
                group["lr"] = lr
        return lr

    def _autocast(self):
        if self.amp is None:
            return nullcontext()
        return torch.autocast(device_type=self.device.type, dtype=self.amp)

    def train_step(self, batch: dict[str, Any]) -> dict[str, float]:
        """One optimisation step (D then G) on one batch; returns the logged loss values."""
        for net in self.nets.values():
            net.train()
        task, out = self.task, {}
        task.set_input(batch, self.device)
        task.augment(step_generator(self.config.train.seed, self.step, self.dist.rank))
        with self._autocast():
            task.forward(self.nets["G"])
        if "D" in self.nets:
            D_bare = self.bare["D"]
            D_bare.requires_grad_(True)
            self.optimizers["D"].zero_grad(set_to_none=True)
            with self._autocast():
                terms = task.d_losses(self.nets["D"])
            total = sum(terms.values())
            self.scaler.scale(total).backward()
            self.scaler.step(self.optimizers["D"])
            out.update({k: float(v.detach()) for k, v in terms.items()}, D_total=float(total.detach()))
            # G's step sees D through its bare module: no DDP gradient sync for a net not being updated.
            D_bare.requires_grad_(False)
        self.optimizers["G"].zero_grad(set_to_none=True)
        with self._autocast():
            terms = task.g_losses(self.bare.get("D"))
        total = sum(terms.values())
        self.scaler.scale(total).backward()
        self.scaler.step(self.optimizers["G"])
        self.scaler.update()
        if "D" in self.bare:
            self.bare["D"].requires_grad_(True)
        out.update({k: float(v.detach()) for k, v in terms.items()}, G_total=float(total.detach()))
        return out

    def fit(self, max_steps: int | None = None) -> dict[str, float]:
        """Train until `max_steps` (total, counting steps before a resume) or the configured epochs."""
        end = self.total_steps if max_steps is None else min(max_steps, self.total_steps)
        if self.dist.is_main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            write_json(self.run_dir / "config.json", self.config.to_dict(), indent=2)
        cfg = self.config.train
        last: dict[str, float] = {}
        t0, s0 = time.perf_counter(), self.step
        while self.step < end:
            epoch, skip = divmod(self.step, self.steps_per_epoch)
            lr = self._set_lr(epoch)
            for batch in self._loader(epoch, skip):
                last = self.train_step(batch)
                self.step += 1
                if not all(math.isfinite(v) for v in last.values()):
                    raise RimrError(f"training diverged at step {self.step}: {last}")
                if self.dist.is_main:
                    if self.step % cfg.log_every == 0 or self.step == end:
                        rate = (self.step - s0) / max(1e-9, time.perf_counter() - t0)
                        self._log({"step": self.step, "epoch": epoch, "lr": lr, **last,
                                   "it_per_s": rate, "eta_s": (end - self.step) / max(rate, 1e-9)})
                    if cfg.image_every and self.step % cfg.image_every == 0:
                        self._snapshot()
                    if self.curves and self.step % self.steps_per_epoch == 0:
                        self._curve_point(self.step // self.steps_per_epoch)
                    if self.step % cfg.checkpoint_every == 0:
                        self.save_checkpoint()
                if self.step >= end:
                    break
        self.save_checkpoint()
        if self._tb is not None:
            self._tb.flush()
        return last

    # ------------------------------------------------------------------------------- logging
    @torch.no_grad()
    def _curve_point(self, epoch: int) -> None:
        """One row per curve dataset and error in curve.csv: step, epoch, split, error, mean value."""
        saved = rng_state()
        G = self.bare["G"]
        G.eval()
        rows = []
        for split, ds in self.curves.items():
            sums: dict[str, float] = {}
            count = 0
            for batch in DataLoader(ds, batch_size=self.config.optim.batch_size, shuffle=False):
                self.task.set_input(batch, self.device)
                with self._autocast():
                    errors = self.task.errors(G)
                for name, value in errors.items():
                    sums[name] = sums.get(name, 0.0) + float(value.float().sum())
                count += len(next(iter(errors.values())))
            rows += [[self.step, epoch, split, name, total / max(count, 1)] for name, total in sums.items()]
        set_rng_state(saved)
        path = self.run_dir / CURVE_FILE
        new = not path.exists() or path.stat().st_size == 0
        with path.open("a", newline="") as f:
            writer = csv.writer(f)
            if new:
                writer.writerow(["step", "epoch", "split", "error", "value"])
            writer.writerows(rows)
        log.info("curve at epoch %d: %s", epoch, ", ".join(f"{r[2]} {r[3]} {r[4]:.4g}" for r in rows))

    def _log(self, record: dict[str, Any]) -> None:
        path = self.run_dir / "log.csv"
        if self._csv_fields is None:
            self._csv_fields = list(record)
            if not path.exists() or path.stat().st_size == 0:
                with path.open("w", newline="") as f:
                    csv.writer(f).writerow(self._csv_fields)
        with path.open("a", newline="") as f:
            csv.writer(f).writerow([record.get(k, "") for k in self._csv_fields])
        if self._tb is None and not self._tb_missing:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # tensorboard comes with the train extra; the CSV log is complete without it
                log.info("tensorboard is not installed (pip install 'rimr[train]'): no %s", self.run_dir / "tb")
                self._tb_missing = True
            else:
                self._tb = self._tensorboard(SummaryWriter)
        if self._tb is not None:
            for k, v in record.items():
                if k not in ("step", "epoch"):
                    self._tb.add_scalar(k, v, record["step"])
        if self.on_log is not None:
            self.on_log(record)

    def _tensorboard(self, writer_class):
        """The run's SummaryWriter. After a resume, the events of the earlier files up to the resumed
        step go into the new file first (one event per tag and step, the latest written), and the
        earlier files are removed: one run, one file, no step twice. A kill during the copy leaves
        old and new files; the next resume merges them the same way."""
        folder = self.run_dir / "tb"
        old = sorted(folder.glob("events.out.tfevents.*")) if self._resumed_at is not None else []
        writer = writer_class(str(folder))
        if old:
            from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

            kept: dict[tuple, Any] = {}
            for path in old:
                for event in EventFileLoader(str(path)).Load():
                    if event.HasField("summary") and event.step <= self._resumed_at:
                        kept[(event.step, tuple(v.tag for v in event.summary.value))] = event
            for key in sorted(kept, key=lambda k: (k[0], k[1])):
                writer.file_writer.add_event(kept[key])
            writer.flush()
            for path in old:
                path.unlink(missing_ok=True)
        return writer

    def _snapshot(self) -> None:
        image = self.task.snapshot()
        if image is None:
            return
        from PIL import Image
        folder = self.run_dir / "images"
        folder.mkdir(exist_ok=True)
        with atomic_file(folder / f"step-{self.step:07d}.png") as tmp:
            Image.fromarray(np.asarray(image, np.uint8)).save(tmp, format="PNG")
        if self._tb is not None:
            self._tb.add_image("snapshot", np.asarray(image), self.step, dataformats="HWC")
