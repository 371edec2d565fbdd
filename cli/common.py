"""What both command-line tools share: one-line errors with a non-zero exit, logging, progress."""
from __future__ import annotations

import contextlib
import importlib
import logging
import math
import re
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


#: the last line of a traceback that torch's DataLoader puts into the message of an exception it
#: re-raises from a worker process: "package.module.ErrorType: message"
_WORKER_TRACEBACK = re.compile(r"\nOriginal Traceback \(most recent call last\):\n")
_QUALIFIED_ERROR = re.compile(r"^[A-Za-z_][\w.]*(Error|Exception|Interrupt): ")


def error_message(exc: BaseException) -> str:
    """The one line a user sees for a bad-input exception.

    A DataLoader worker's exception arrives with the worker's traceback in its message; the line
    shown is then the worker's own message. An OSError names its file. Only the first line of a
    message is shown."""
    if isinstance(exc, KeyError) and exc.args:
        text = str(exc.args[0])
    elif isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        target = f" -> {exc.filename2}" if exc.filename2 is not None else ""
        text = f"{exc.filename}{target}: {exc.strerror}"
    else:
        text = str(exc)
    if _WORKER_TRACEBACK.search(text):
        last = [line for line in text.splitlines() if line.strip()][-1]
        text = _QUALIFIED_ERROR.sub("", last)
    lines = text.strip().splitlines()
    return lines[0] if lines else type(exc).__name__


def run_cli(group: click.Group, prog: str, argv: list[str] | None = None) -> None:
    """Run a click group; bad input becomes one line on stderr and exit status 2; Ctrl-C exits 130.

    Bad input is a RimrError, an unknown registry name (KeyError), any OSError (a missing,
    unreadable or misplaced file), or a usage error of the command line (an unknown option, a
    number out of its range), which names the option."""
    logging.basicConfig(level=logging.INFO, format=f"{prog}: %(message)s", stream=sys.stderr)
    try:
        with _noting_ctrl_c():
            group.main(args=argv, prog_name=prog, standalone_mode=False)
    except click.exceptions.Abort:
        click.echo(f"{prog}: interrupted", err=True)
        sys.exit(130)
    except click.ClickException as exc:
        lines = exc.format_message().strip().splitlines() or [type(exc).__name__]
        click.echo(f"{prog}: error: {lines[0]}", err=True)
        sys.exit(exc.exit_code)
    except KeyboardInterrupt:
        click.echo(f"{prog}: interrupted", err=True)
        sys.exit(130)
    except (RimrError, KeyError, OSError) as exc:
        click.echo(f"{prog}: error: {error_message(exc)}", err=True)
        sys.exit(EXIT_BAD_INPUT)


class Number(click.ParamType):
    """An integer or a finite float within bounds; a value outside them is a usage error that names
    the option and the bound ("--workers must be >= 1, got 0")."""

    def __init__(self, kind: type = int, low: float | None = None, high: float | None = None,
                 low_open: bool = False, high_open: bool = False) -> None:
        self.kind, self.low, self.high, self.low_open, self.high_open = kind, low, high, low_open, high_open
        self.name = "integer" if kind is int else "number"

    def convert(self, value, param, ctx):
        number = (click.INT if self.kind is int else click.FLOAT).convert(value, param, ctx)
        option = param.opts[0] if param is not None and param.opts else "value"
        if not math.isfinite(number):
            raise click.UsageError(f"{option} must be a finite number, got {value}", ctx)
        if self.low is not None and (number < self.low or (self.low_open and number == self.low)):
            raise click.UsageError(f"{option} must be {'>' if self.low_open else '>='} {self.low:g}, got {number:g}",
                                   ctx)
        if self.high is not None and (number > self.high or (self.high_open and number == self.high)):
            raise click.UsageError(f"{option} must be {'<' if self.high_open else '<='} {self.high:g}, got "
                                   f"{number:g}", ctx)
        return number


#: counts that must be at least 1 (orientations, workers, batch sizes, steps, shards)
POSITIVE_INT = Number(int, 1)
#: seeds, indices and counts that may be 0 (DataLoader workers, figures)
NON_NEGATIVE_INT = Number(int, 0)


def finite_float(low: float | None = None, high: float | None = None, *, min_open: bool = False,
                max_open: bool = False) -> Number:
    """A finite float option within [low, high] (open ends as asked)."""
    return Number(float, low, high, min_open, max_open)


def mesh_override_options(command):
    """--category, --scale-to-m, --up and --forward: what a command may override in every mesh's
    sidecar import settings (generate, meshes)."""
    for option in reversed((
            click.option("--category", default=None, help="Override the category of every mesh."),
            click.option("--scale-to-m", type=finite_float(0.0, min_open=True), default=None,
                         help="Override the file-unit-to-metre scale."),
            click.option("--up", default=None, help="Override the up axis of the mesh files (x, -y, ...)."),
            click.option("--forward", default=None, help="Override the forward (length) axis of the mesh files."))):
        command = option(command)
    return command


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
