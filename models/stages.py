"""The registry of training stages: what each stage is, and the loaders that need to know.

A `Stage` gives its `[task]` config class, its task factory, how it opens a dataset, what it records
about the data, and which parts of the rig a trained model depends on. `load_config` builds a
training config for any stage; `load_checkpoint(path, stage=..., rig=...)` reads a checkpoint safely
(models/checkpoints.py), refuses one of another stage, and with the data's rig refuses a model trained
on a rig that differs in any field the stage depends on; `Stage.load_generator` rebuilds the trained
G for inference. Commands, reports and reconstruction go through these and nothing else.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import torch
from torch import nn
from torch.utils.data import Dataset

from rimr.simulator.errors import RimrError
from rimr.simulator.radar.rig import Rig

from . import stage1_task, stage2_task
from .checkpoints import read_checkpoint
from .config import Config, ConfigError, apply_overrides, load_config_data, stage_of
from .stage1_networks import Stage1Config
from .stage2_networks import Stage2Config
from .task import GanTask


@dataclass(frozen=True)
class Stage:
    """One trainable stage."""

    name: str
    title: str  #: what it maps, for help texts
    config_class: type  #: the dataclass of the `[task]` table
    #: the task factory: (config, data_info, rig=None, losses=True) -> GanTask
    make_task: Callable[..., GanTask]
    #: the items of a dataset folder: (root, split, config, training, verify="quick", **stage options)
    #: -> Dataset; verify as `shards.open_dataset` takes it
    open_data: Callable[..., Dataset]
    #: what a checkpoint records about its training data (sizes the task needs among it)
    data_info: Callable[[Dataset], dict[str, Any]]
    #: the sections of `Rig.to_dict()` a trained model depends on: data made with a rig that differs
    #: in any of their fields is refused
    rig_sections: tuple[str, ...]

    def load_generator(self, ckpt: dict[str, Any], device: torch.device | str = "cpu",
                       source: str = "checkpoint", **task_overrides: Any) -> tuple[GanTask, nn.Module]:
        """The task (no training losses) and the trained G in eval mode on `device`, from a checkpoint
        `load_checkpoint` read; `task_overrides` change inference settings of `[task]`."""
        config = Config.from_dict(ckpt["config"], self.config_class, source)
        config = apply_overrides(config, {f"task.{k}": v for k, v in task_overrides.items() if v is not None})
        rig = Rig.from_json(ckpt["rig"], source=f"{source} rig") if ckpt.get("rig") else None
        task = self.make_task(config, ckpt["data_info"], rig=rig, losses=False)
        G = task.build_generator()
        try:
            G.load_state_dict(ckpt["models"]["G"])
        except (RuntimeError, KeyError) as exc:
            raise RimrError(f"{source}: its G does not fit its own config ({str(exc).splitlines()[0]})") from None
        return task, G.to(device).eval()


STAGES: dict[str, Stage] = {s.name: s for s in (
    Stage("stage1", "radar cube -> depth image (G_r2i, D_r2i)", Stage1Config, stage1_task.Stage1Task,
          stage1_task.open_data, stage1_task.data_info, rig_sections=("chirp", "array", "sar", "cube")),
    Stage("stage2", "four depth views -> dense point cloud (G_p2p, D_p2p)", Stage2Config, stage2_task.Stage2Task,
          stage2_task.open_data, stage2_task.data_info, rig_sections=()),
)}


def get_stage(name: str) -> Stage:
    """A registered stage; KeyError listing them otherwise."""
    try:
        return STAGES[name]
    except KeyError:
        raise KeyError(f"unknown stage {name!r}; stages: {', '.join(STAGES)}") from None


def config_from_dict(data: dict[str, Any], source: str = "config") -> Config:
    """A training config from its tables (a file's, or `Config.to_dict()`), for the stage they name."""
    stage = stage_of(data, source)
    if stage not in STAGES:
        raise ConfigError(f"{source}: unknown stage {stage!r}; stages: {', '.join(STAGES)}")
    return Config.from_dict(data, STAGES[stage].config_class, source)


def load_config(name_or_path: str | Path, overrides: dict[str, Any] | list[str] | None = None,
                stage: str | None = None) -> Config:
    """A training preset or TOML file (with its `base` chain, simulator/presets.py), then `--set`
    style overrides. With `stage`, `paper` / `cpu` mean that stage's presets."""
    data, source = load_config_data(name_or_path, stage)
    return apply_overrides(config_from_dict(data, source), overrides)


def rig_differences(trained: dict[str, Any], data: dict[str, Any], sections: tuple[str, ...]) -> list[str]:
    """"section.key: trained value vs data value" for every field of `sections` that differs."""
    out = []
    for section in sections:
        a, b = trained.get(section, {}), data.get(section, {})
        for key in sorted(set(a) | set(b)):
            if a.get(key) != b.get(key):
                out.append(f"{section}.{key} {json.dumps(a.get(key))} vs {json.dumps(b.get(key))}")
    return out


def load_checkpoint(path: str | Path, stage: str | None = None, rig: Rig | None = None) -> dict[str, Any]:
    """Read a checkpoint (models/checkpoints.py); with `stage`, refuse one of another stage; with the
    data's `rig`, refuse a model trained on a rig that differs in a field the stage depends on."""
    return check_checkpoint(read_checkpoint(path), path, stage, rig)


def check_checkpoint(ckpt: dict[str, Any], path: str | Path, stage: str | None = None,
                     rig: Rig | None = None) -> dict[str, Any]:
    """`load_checkpoint`'s checks of a checkpoint already read from `path`; returns it."""
    if stage is not None and ckpt.get("stage") != stage:
        raise RimrError(f"{path}: is a {ckpt.get('stage')!r} checkpoint, not {stage!r}")
    if rig is not None:
        sections = get_stage(str(ckpt.get("stage"))).rig_sections
        if sections:
            if not ckpt.get("rig"):
                raise RimrError(f"{path}: records no rig, so it cannot be checked against the data's")
            trained = json.loads(ckpt["rig"])
            differ = rig_differences(trained, json.loads(rig.to_json()), sections)
            if differ:
                raise RimrError(f"{path}: trained on rig {trained.get('name')!r}, the data's rig {rig.name!r} "
                                f"differs in {len(differ)} field(s) the model depends on: {'; '.join(differ[:3])}"
                                f"{' ...' if len(differ) > 3 else ''}")
    return ckpt
