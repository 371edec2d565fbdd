"""rimr: training, prediction, evaluation and reproduction of the two 3DRIMR stages."""
from __future__ import annotations

import click

from .common import run_cli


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


from .stage2 import evaluate_command as stage2_evaluate, predict_command as stage2_predict  # noqa: E402
from .stage2 import train_command as stage2_train  # noqa: E402

from .stage1 import evaluate_command as stage1_evaluate, predict_command as stage1_predict  # noqa: E402
from .stage1 import train_command as stage1_train  # noqa: E402

train.add_command(stage1_train)
predict.add_command(stage1_predict)
evaluate.add_command(stage1_evaluate)
train.add_command(stage2_train)
predict.add_command(stage2_predict)
evaluate.add_command(stage2_evaluate)

from .reproduce import reproduce_command  # noqa: E402

cli.add_command(reproduce_command)

from .reconstruct import reconstruct_command  # noqa: E402

cli.add_command(reconstruct_command)


def main(argv: list[str] | None = None) -> None:
    run_cli(cli, "rimr", argv)


if __name__ == "__main__":
    main()
