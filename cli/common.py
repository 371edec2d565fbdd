"""What both command-line tools share: one-line errors with a non-zero exit, logging, progress."""
from __future__ import annotations

import logging
import sys

import click

from rimr.simulator.errors import RimrError

#: exit status for bad input (a one-line message names the file and the problem)
EXIT_BAD_INPUT = 2


def run_cli(group: click.Group, prog: str, argv: list[str] | None = None) -> None:
    """Run a click group; bad input becomes one line on stderr and exit status 2."""
    logging.basicConfig(level=logging.INFO, format=f"{prog}: %(message)s", stream=sys.stderr)
    try:
        group.main(args=argv, prog_name=prog, standalone_mode=False)
    except click.exceptions.Abort:
        click.echo(f"{prog}: interrupted", err=True)
        sys.exit(130)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except KeyboardInterrupt:
        click.echo(f"{prog}: interrupted", err=True)
        sys.exit(130)
    except (RimrError, KeyError, FileNotFoundError, IsADirectoryError, PermissionError) as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        click.echo(f"{prog}: error: {msg}", err=True)
        sys.exit(EXIT_BAD_INPUT)
