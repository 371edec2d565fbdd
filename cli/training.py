"""What the Stage-1 and Stage-2 commands share: device choice, progress lines, the resume-and-fit run."""
from __future__ import annotations

import math
import time
from pathlib import Path

import click

from rimr.simulator.errors import RimrError

from .common import raise_if_interrupted


def training_options(command):
    """The options every `rimr train STAGE` command takes (applied below --data / --variant)."""
    options = [
        click.option("--out", required=True, type=click.Path(path_type=Path), help="Run folder."),
        click.option("--config", "config_name", default="paper", show_default=True,
                     help="Preset (paper, cpu) or a TOML file."),
        click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
                     help="Override a config value, e.g. --set optim.epochs=50 (repeatable)."),
        click.option("--resume", is_flag=True, help="Continue RUN/checkpoint.pt with the configuration stored there."),
        click.option("--max-steps", type=int, default=None, help="Stop after this many steps in total."),
        click.option("--split", default="train", show_default=True, help="Split to train on (train, test, all)."),
    ]
    for option in reversed(options):
        command = option(command)
    return command


def choose_device(name: str):
    """"auto" -> CUDA when present, else CPU; "cuda" without a GPU is a one-line error."""
    import torch
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise RimrError("--device cuda but no CUDA device is available")
    return torch.device(name)


def hms(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    s = int(round(seconds))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def progress(record: dict) -> None:
    """One progress line per trainer log record: losses, speed and ETA."""
    raise_if_interrupted()
    losses = " ".join(f"{k}={v:.4g}" for k, v in record.items() if k.startswith(("G_", "D_")))
    click.echo(f"rimr: step {record['step']} epoch {record['epoch']} lr {record['lr']:.2e} {losses} "
               f"{record['it_per_s']:.2f} it/s ETA {hms(record['eta_s'])}", err=True)


def resume_and_fit(trainer, resume: bool, checkpoint: Path, what: str, max_steps: int | None) -> None:
    """Resume from `checkpoint` when asked (and it exists), train, and say where the result is."""
    if resume:
        if checkpoint.is_file():
            trainer.resume()
        else:
            click.echo(f"rimr: {checkpoint} not found, starting afresh", err=True)
    click.echo(f"rimr: training {what}, {trainer.steps_per_epoch} steps/epoch, {trainer.total_steps} steps "
               f"in all, device {trainer.device}", err=True)
    t0 = time.perf_counter()
    last = trainer.fit(max_steps)
    click.echo(f"rimr: done at step {trainer.step} in {time.perf_counter() - t0:.1f} s; "
               f"G_total {last.get('G_total', float('nan')):.4g}; checkpoint {checkpoint}")
