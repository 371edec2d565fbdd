"""rimr-sim: the radar simulator's command line."""
from __future__ import annotations

import click

from .common import run_cli


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="rimr")
def cli() -> None:
    """Physics-based FMCW mmWave radar simulator (TI IWR6843ISK, SAR slider layouts)."""


@cli.command("rigs")
def rigs_command() -> None:
    """List the rig presets and their key figures."""
    from rimr.simulator.radar.rig import load_rig, rig_presets

    for name in rig_presets():
        rig = load_rig(name)
        c = rig.chirp
        click.echo(f"{name:14s} {rig.num_antennas:5d} virtual elements, grid "
                   f"{rig.virtual_grid[:, 0].max() + 1} x {rig.virtual_grid[:, 1].max() + 1}, "
                   f"B = {c.bandwidth_hz / 1e9:.3f} GHz, range bin {c.range_resolution_m * 100:.2f} cm, "
                   f"max range {c.max_range_m:.2f} m")


from .sim_captures import export_captures_command, import_captures_command  # noqa: E402

cli.add_command(import_captures_command)
cli.add_command(export_captures_command)

from .sim_targets import targets_command  # noqa: E402

cli.add_command(targets_command)

from .sim_generate import COMMANDS as _generate_commands  # noqa: E402

for _command in _generate_commands:
    cli.add_command(_command)

from .sim_assets import assets as assets_group  # noqa: E402

cli.add_command(assets_group)

from .sim_meshes import meshes_command  # noqa: E402

cli.add_command(meshes_command)


def main(argv: list[str] | None = None) -> None:
    run_cli(cli, "rimr-sim", argv)


if __name__ == "__main__":
    main()
