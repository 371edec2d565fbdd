"""rimr: training, prediction, evaluation and reproduction of the two 3DRIMR stages."""
from __future__ import annotations

import click

from . import stage1, stage2
from .common import run_cli
from .reconstruct import reconstruct_command
from .reproduce import reproduce_command
from .stages import evaluate_command, predict_command, train_command


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="rimr")
def cli() -> None:
    """3DRIMR trainer: radar cube -> depth image (stage 1), four depth views -> point cloud (stage 2)."""


@cli.group()
def train() -> None:
    """Train a stage."""


@cli.group()
def predict() -> None:
    """Run a trained stage over a dataset."""


@cli.group()
def evaluate() -> None:
    """Score a trained stage on a dataset."""


for _commands in (stage1.COMMANDS, stage2.COMMANDS):
    train.add_command(train_command(_commands))
    predict.add_command(predict_command(_commands))
    evaluate.add_command(evaluate_command(_commands))
cli.add_command(reproduce_command)
cli.add_command(reconstruct_command)


def main(argv: list[str] | None = None) -> None:
    run_cli(cli, "rimr", argv)


if __name__ == "__main__":
    main()
