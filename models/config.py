"""Training configuration: typed, frozen dataclasses loaded from TOML presets plus `key=value` overrides.

A config file names its stage and has three tables:

    stage = "stage1"
    [task]    # the stage's own settings: network sizes, loss weights (a dataclass the stage registers)
    [optim]   # Adam and the learning-rate schedule (shared by every stage)
    [train]   # loop settings: seed, logging, checkpoints, device, mixed precision (shared)

Presets ship in `models/presets/` and are loaded by name (`stage1-paper`, `stage1-cpu`; the short
forms `paper` / `cpu` are tried with the stage prefix first). `--set optim.lr=1e-4` style overrides are
parsed as TOML values (`[32, 32]`, `true`, `1e-4`, `"vgg19"`; a bare word is a string) and checked
against the field's type. A stage registers its task dataclass with `register_task_config`.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from dataclasses import dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any

from rimr.simulator.errors import RimrError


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

    def __post_init__(self) -> None:
        if self.device not in ("auto", "cpu", "cuda"):
            raise ConfigError(f"train.device must be auto, cpu or cuda, got {self.device!r}")
        if self.amp not in ("auto", "off", "fp16", "bf16"):
            raise ConfigError(f"train.amp must be auto, off, fp16 or bf16, got {self.amp!r}")
        for name in ("num_workers", "image_every"):
            if getattr(self, name) < 0:
                raise ConfigError(f"train.{name} must be >= 0, got {getattr(self, name)}")
        _check_positive("train", log_every=self.log_every, checkpoint_every=self.checkpoint_every)


_TASK_CONFIGS: dict[str, type] = {}


def register_task_config(stage: str, cls: type) -> None:
    """Make `stage = "<stage>"` in a config file build its `[task]` table with dataclass `cls`."""
    _TASK_CONFIGS[stage] = cls


def task_config_class(stage: str) -> type:
    if stage not in _TASK_CONFIGS:
        _import_stage(stage)
    if stage not in _TASK_CONFIGS:
        raise ConfigError(f"unknown stage {stage!r}; known: {', '.join(sorted(_TASK_CONFIGS)) or 'none'}")
    return _TASK_CONFIGS[stage]


def _import_stage(stage: str) -> None:
    # A stage's module registers its task config on import; import it lazily by name.
    import importlib
    try:
        importlib.import_module(f"rimr.models.{stage}")
    except ModuleNotFoundError:
        pass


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

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "config") -> "Config":
        if not isinstance(data, dict) or "stage" not in data:
            raise ConfigError(f"{source}: missing 'stage = \"...\"'")
        unknown = set(data) - {"stage", "task", "optim", "train", "base"}
        if unknown:
            raise ConfigError(f"{source}: unknown top-level key(s) {sorted(unknown)}; "
                              "expected stage, task, optim, train")
        stage = data["stage"]
        task_cls = task_config_class(stage)
        return cls(stage=stage, task=_build(task_cls, data.get("task", {}), f"{source}: task"),
                   optim=_build(OptimConfig, data.get("optim", {}), f"{source}: optim"),
                   train=_build(TrainConfig, data.get("train", {}), f"{source}: train"), source=source)

    def replace(self, overrides: dict[str, Any]) -> "Config":
        """A copy with dotted-key overrides applied (`{"optim.lr": 1e-4}`)."""
        data = self.to_dict()
        for key, value in overrides.items():
            _set_dotted(data, key, value, self.source)
        return Config.from_dict(data, self.source)


def _check_positive(owner: str, **values: float) -> None:
    for name, value in values.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
            raise ConfigError(f"{owner}.{name} must be a positive number, got {value!r}")


def _coerce(value: Any, annotation: Any, where: str) -> Any:
    """Check / convert one TOML value against a dataclass field annotation."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if annotation is Any:
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where} must be a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], where) for v in value)
        if len(args) != len(value):
            raise ConfigError(f"{where} must have {len(args)} entries, got {list(value)!r}")
        return tuple(_coerce(v, a, where) for v, a in zip(value, args))
    if annotation is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false, got {value!r}")
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} must be an integer, got {value!r}")
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where} must be a number, got {value!r}")
        return float(value)
    if annotation is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} must be a string, got {value!r}")
        return value
    return value


def _build(cls: type, table: Any, where: str) -> Any:
    if not isinstance(table, dict):
        raise ConfigError(f"{where} must be a table, got {table!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in fields(cls) if f.init}
    unknown = set(table) - names
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {sorted(unknown)}; known: {', '.join(sorted(names))}")
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}") for k, v in table.items()}
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        raise ConfigError(f"{where.split(':')[0]}: {exc}") from None


def _set_dotted(data: dict, key: str, value: Any, source: str) -> None:
    parts = key.split(".")
    if len(parts) != 2 or parts[0] not in ("task", "optim", "train"):
        raise ConfigError(f"override {key!r}: expected task.NAME, optim.NAME or train.NAME")
    table = data.setdefault(parts[0], {})
    if parts[1] not in table:
        raise ConfigError(f"override {key!r}: unknown key; known: {', '.join(sorted(table))}")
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


def preset_names() -> list[str]:
    root = resources.files("rimr.models") / "presets"
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def _read(name_or_path: str | Path, stage: str | None) -> tuple[dict, str]:
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.is_file():  # a folder named like a preset is not a config file
        if not path.is_file():
            raise ConfigError(f"{path}: config file not found")
        text, source = path.read_text(), str(path)
    else:
        names = preset_names()
        candidates = ([f"{stage}-{name_or_path}"] if stage else []) + [str(name_or_path)]
        hit = next((c for c in candidates if c in names), None)
        if hit is None:
            raise ConfigError(f"config {name_or_path!r}: no such file or preset; presets: {', '.join(names)}")
        text = (resources.files("rimr.models") / "presets" / f"{hit}.toml").read_text()
        source = f"preset {hit}"
    try:
        return tomllib.loads(text), source
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: invalid TOML: {exc}") from None


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_config(name_or_path: str | Path, overrides: dict[str, Any] | list[str] | None = None,
                stage: str | None = None) -> Config:
    """Load a preset name or a TOML file (which may say `base = "<preset>"`), then apply overrides."""
    data, source = _read(name_or_path, stage)
    if "base" in data:
        base, _ = _read(data["base"], stage or data.get("stage"))
        data = _merge(base, {k: v for k, v in data.items() if k != "base"})
    if stage is not None and data.get("stage") != stage:
        raise ConfigError(f"{source}: is for stage {data.get('stage')!r}, not {stage!r}")
    cfg = Config.from_dict(data, source)
    if overrides:
        items = overrides.items() if isinstance(overrides, dict) else (parse_override(o) for o in overrides)
        cfg = cfg.replace(dict(items))
    return cfg
