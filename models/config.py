"""Training configuration: typed, frozen dataclasses loaded from TOML presets plus `key=value` overrides.

A config file names its stage and has three tables:

    stage = "stage1"
    [task]    # the stage's own settings: network sizes, loss weights (a dataclass the stage registers)
    [optim]   # Adam and the learning-rate schedule (shared by every stage)
    [train]   # loop settings: seed, logging, checkpoints, device, mixed precision (shared)

Presets ship in `models/presets/` and are loaded by name (`stage1-paper`, `stage1-cpu`; the short
forms `paper` / `cpu` are tried with the stage prefix first). `--set optim.lr=1e-4` style overrides are
parsed as TOML values (`[32, 32]`, `true`, `1e-4`, `"vgg19"`; a bare word is a string) and checked
against the field's type. Which dataclass a stage's `[task]` table is, the stage registry says
(models/stages.py, whose `load_config` is the loader to use).
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rimr.simulator.errors import RimrError
from rimr.simulator.presets import PresetKind, build_dataclass, check_keys, load


class ConfigError(RimrError):
    """A training configuration that cannot work; the message names the key and the problem."""


@dataclass(frozen=True)
class OptimConfig:
    """Adam for every network, linear learning-rate decay to 0 over the last `decay_epochs` (pix2pix)."""

    lr: float = 2e-4  #: initial learning rate (paper)
    beta1: float = 0.5  #: Adam beta1 (pix2pix default)
    beta2: float = 0.999
    batch_size: int = 4  #: per process (per GPU under torchrun)
    epochs: int = 200  #: total epochs
    decay_epochs: int = 100  #: the last this many epochs decay linearly to 0

    def __post_init__(self) -> None:
        _check_positive("optim", lr=self.lr, batch_size=self.batch_size, epochs=self.epochs)
        if not 0 <= self.beta1 < 1 or not 0 <= self.beta2 < 1:
            raise ConfigError(f"optim.beta1/beta2 must be in [0, 1), got {self.beta1}, {self.beta2}")
        if not 0 <= self.decay_epochs <= self.epochs:
            raise ConfigError(f"optim.decay_epochs must be in [0, epochs={self.epochs}], got {self.decay_epochs}")

    def lr_factor(self, epoch: int) -> float:
        """Learning-rate multiplier for a 0-based epoch: 1 until the decay starts, then linear towards 0."""
        start = self.epochs - self.decay_epochs
        if epoch < start:
            return 1.0
        return max(0.0, 1.0 - (epoch - start + 1) / float(self.decay_epochs + 1))


@dataclass(frozen=True)
class TrainConfig:
    """Loop settings that do not change what is learned (except `seed`)."""

    seed: int = 0  #: initialisation and data order
    device: str = "auto"  #: "auto" (CUDA when present, else CPU), "cpu", "cuda"
    amp: str = "auto"  #: mixed precision: "auto" (bf16 / fp16 on CUDA, off on CPU), "off", "fp16", "bf16"
    num_workers: int = 2  #: DataLoader worker processes
    log_every: int = 10  #: steps between CSV / TensorBoard / progress records
    image_every: int = 500  #: steps between PNG snapshot grids (0 = never)
    checkpoint_every: int = 1000  #: steps between checkpoints (one is also written at the end)
    sync_batchnorm: bool = False  #: convert BatchNorm to SyncBatchNorm under DDP
    #: learning curves: items of each curve split (e.g. fit and val) scored at every epoch's end (0 = none)
    curve_items: int = 64

    def __post_init__(self) -> None:
        if self.device not in ("auto", "cpu", "cuda"):
            raise ConfigError(f"train.device must be auto, cpu or cuda, got {self.device!r}")
        if self.amp not in ("auto", "off", "fp16", "bf16"):
            raise ConfigError(f"train.amp must be auto, off, fp16 or bf16, got {self.amp!r}")
        for name in ("num_workers", "image_every", "curve_items"):
            if getattr(self, name) < 0:
                raise ConfigError(f"train.{name} must be >= 0, got {getattr(self, name)}")
        _check_positive("train", log_every=self.log_every, checkpoint_every=self.checkpoint_every)


@dataclass(frozen=True)
class Config:
    """A whole training configuration."""

    stage: str
    task: Any  #: the stage's registered dataclass
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    source: str = "config"  #: where it came from (for messages only)

    def to_dict(self) -> dict[str, Any]:
        return {"stage": self.stage, "task": dataclasses.asdict(self.task),
                "optim": dataclasses.asdict(self.optim), "train": dataclasses.asdict(self.train)}

    def non_default(self) -> dict[str, Any]:
        """`to_dict()` less the values equal to their dataclass defaults: what a step hash covers, so that
        an option added later with a default that keeps the old behaviour changes no hash."""
        out: dict[str, Any] = {"stage": self.stage}
        for name in ("task", "optim", "train"):
            section = getattr(self, name)
            default = dataclasses.asdict(type(section)())
            out[name] = {k: v for k, v in dataclasses.asdict(section).items() if v != default[k]}
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any], task_class: type, source: str = "config") -> "Config":
        """The config of `data` (the tables of a file, or `to_dict()` output) whose `[task]` table is a
        `task_class` (the stage registry, models/stages.py, knows which class each stage has)."""
        stage = stage_of(data, source)
        check_keys(data, ("stage", "task", "optim", "train"), source, error=ConfigError)
        return cls(stage=stage, task=build_dataclass(task_class, data.get("task", {}), source, "task", ConfigError),
                   optim=build_dataclass(OptimConfig, data.get("optim", {}), source, "optim", ConfigError),
                   train=build_dataclass(TrainConfig, data.get("train", {}), source, "train", ConfigError),
                   source=source)

    def replace(self, overrides: dict[str, Any]) -> "Config":
        """A copy with dotted-key overrides applied (`{"optim.lr": 1e-4}`)."""
        data = self.to_dict()
        for key, value in overrides.items():
            _set_dotted(data, key, value, self.source)
        return Config.from_dict(data, type(self.task), self.source)


def stage_of(data: Any, source: str) -> str:
    """The `stage = "..."` of a config's tables (a one-line ConfigError if it has none)."""
    if not isinstance(data, dict) or not isinstance(data.get("stage"), str):
        raise ConfigError(f"{source}: missing 'stage = \"...\"'")
    return data["stage"]


def _check_positive(owner: str, **values: float) -> None:
    for name, value in values.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
            raise ConfigError(f"{owner}.{name} must be a positive number, got {value!r}")


def _set_dotted(data: dict, key: str, value: Any, source: str) -> None:
    parts = key.split(".")
    if len(parts) != 2 or parts[0] not in ("task", "optim", "train"):
        raise ConfigError(f"override {key!r}: expected task.NAME, optim.NAME or train.NAME")
    table = data.setdefault(parts[0], {})
    check_keys({parts[1]: value}, table, f"--set {key}", parts[0], ConfigError)
    table[parts[1]] = value


def parse_override(text: str) -> tuple[str, Any]:
    """`"optim.lr=1e-4"` -> `("optim.lr", 1e-4)`; the value is read as TOML, a bare word as a string."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected key=value")
    key, raw = (s.strip() for s in text.split("=", 1))
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key, value


#: the training configs shipped in models/presets/
TRAINING_PRESETS = PresetKind("training config", "rimr.models", error=ConfigError)


def preset_names() -> list[str]:
    return TRAINING_PRESETS.names()


def load_config_data(name_or_path: str | Path, stage: str | None = None) -> tuple[dict[str, Any], str]:
    """The merged tables of a training preset or file (base chain resolved) and their source. With
    `stage`, a preset name is tried with the stage prefix first (`cpu` -> `stage1-cpu`), also for the
    bases of a file, and a config for another stage is refused."""
    data, source = load(TRAINING_PRESETS, name_or_path,
                        aliases=lambda name: ([f"{stage}-{name}"] if stage else []) + [name])
    if stage is not None and data.get("stage") != stage:
        raise ConfigError(f"{source}: is for stage {data.get('stage')!r}, not {stage!r}")
    return data, source


def apply_overrides(config: Config, overrides: dict[str, Any] | list[str] | None) -> Config:
    """`config` with `--set` style overrides (a dict of dotted keys, or "key=value" strings)."""
    if not overrides:
        return config
    items = overrides.items() if isinstance(overrides, dict) else (parse_override(o) for o in overrides)
    return config.replace(dict(items))
