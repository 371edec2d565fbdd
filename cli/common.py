"""What both command-line tools share: one-line errors with a non-zero exit, logging, progress."""
from __future__ import annotations

import contextlib
import importlib
import logging
import signal
import sys
import threading

import click

from rimr.simulator.errors import RimrError

#: exit status for bad input (a one-line message names the file and the problem)
EXIT_BAD_INPUT = 2


_ctrl_c = {"seen": False}


def raise_if_interrupted() -> None:
    """Raise KeyboardInterrupt if a Ctrl-C came during this command and was dropped.

    Python prints and drops an exception raised inside a finaliser or weakref callback ("Exception
    ignored in ..."), KeyboardInterrupt included, so a Ctrl-C that lands there would be lost and the run
    would go on (seen in generate, in a WeakValueDictionary callback). `run_cli` notes every Ctrl-C;
    long loops call this between units of work (a sample, a log record) to act on one that was dropped.
    """
    if _ctrl_c["seen"]:
        raise KeyboardInterrupt


def _note_ctrl_c(signum, frame) -> None:
    _ctrl_c["seen"] = True
    raise KeyboardInterrupt


@contextlib.contextmanager
def _noting_ctrl_c():
    """Note every Ctrl-C while a command runs (only where Python's own handler is installed)."""
    _ctrl_c["seen"] = False
    install = (threading.current_thread() is threading.main_thread()
               and signal.getsignal(signal.SIGINT) is signal.default_int_handler)
    if install:
        signal.signal(signal.SIGINT, _note_ctrl_c)
    try:
        yield
    finally:
        if install:
            signal.signal(signal.SIGINT, signal.default_int_handler)


def run_cli(group: click.Group, prog: str, argv: list[str] | None = None) -> None:
    """Run a click group; bad input becomes one line on stderr and exit status 2; Ctrl-C exits 130."""
    logging.basicConfig(level=logging.INFO, format=f"{prog}: %(message)s", stream=sys.stderr)
    try:
        with _noting_ctrl_c():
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


class LazyGroup(click.Group):
    """A click group whose subcommands are imported when they are used, so `--help` and the other
    commands do not pay for torch. `lazy` maps a subcommand name to "module:attribute" (a command) or
    to "module:factory(module:argument)" (a command made by the factory); `summaries` gives the
    one-line help shown for a subcommand that is not imported yet (else help imports it)."""

    def __init__(self, *args, lazy: dict[str, str] | None = None, summaries: dict[str, str] | None = None,
                 **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.lazy, self.summaries = dict(lazy or {}), dict(summaries or {})

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(set(super().list_commands(ctx)) | set(self.lazy))

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        if name in self.commands or name not in self.lazy:
            return super().get_command(ctx, name)
        module, _, attr = self.lazy[name].partition(":")
        factory, _, argument = attr.partition("(")
        target = getattr(importlib.import_module(module, __package__), factory)
        if argument:
            arg_module, _, arg_attr = argument.rstrip(")").partition(":")
            target = target(getattr(importlib.import_module(arg_module, __package__), arg_attr))
        self.add_command(target, name)
        return target

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        rows = []
        for name in self.list_commands(ctx):
            if name not in self.commands and name in self.summaries:
                rows.append((name, self.summaries[name]))
                continue
            command = self.get_command(ctx, name)
            if command is not None and not command.hidden:
                rows.append((name, command.get_short_help_str(formatter.width - 6 - len(name))))
        if rows:
            with formatter.section("Commands"):
                formatter.write_dl(rows)
