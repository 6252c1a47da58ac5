"""The `nao-session` command line.

Every command's parser and entry point is in a module of `runtime.cli` (`<area>_commands.py`),
which calls the library packages to do the work; this module only gathers them. A command
module exposes ``add_commands(subparsers)``, which adds its sub-parsers and sets
``handler=<callable(args) -> int>`` on each; a module whose commands are not neighbours in
`--help` exposes one adder per command instead, named as ``"module:adder"``.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
from collections.abc import Callable, Iterator, Sequence
from typing import TYPE_CHECKING, NoReturn

from runtime import __version__
from runtime.cli import (
    adossim_commands,
    keys_commands,
    log_commands,
    plan_commands,
    profiles_commands,
    report_commands,
    robot_commands,
    screens_commands,
    session_commands,
    sim_commands,
)
from runtime.core.errors import EXIT_USER_ERROR, UserError

if TYPE_CHECKING:
    Subparsers = argparse._SubParsersAction[argparse.ArgumentParser]  # what every command's adder takes

# The sub-commands, in the order they appear in `--help`; each adder adds its sub-parsers and sets
# `handler=<callable(args) -> int>` on each. The command modules import their heavy libraries
# inside the handlers, so importing them all here costs little.
COMMANDS: tuple[Callable[[Subparsers], None], ...] = (
    session_commands.add_commands,  # run, demo, validate
    robot_commands.add_commands,  # fake-robot, naoqi-emulator
    log_commands.add_inspect,  # inspect
    plan_commands.add_commands,  # plan
    report_commands.add_commands,  # fit, report
    sim_commands.add_commands,  # simulate, sweep
    profiles_commands.add_commands,  # profiles
    adossim_commands.add_commands,  # ados-sim
    screens_commands.add_commands,  # screens-check
    log_commands.add_replay,  # replay
    keys_commands.add_commands,  # keys
    log_commands.add_recover,  # recover
)


class _Parser(argparse.ArgumentParser):
    """argparse that reports bad options with exit code 2 and our one-line style."""

    def error(self, message: str) -> NoReturn:
        self.print_usage(sys.stderr)
        print(f"nao-session: error: {message}", file=sys.stderr)
        raise SystemExit(EXIT_USER_ERROR)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="nao-session", description="Session runtime for NAO in autism therapy research.")
    parser.add_argument("--version", action="version", version=f"nao-session {__version__}")
    parser.set_defaults(handler=None)
    sub: Subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for add in COMMANDS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.handler is None:
        parser.print_help()
        return EXIT_USER_ERROR
    try:
        with _sigterm_as_ctrl_c():
            return int(args.handler(args) or 0)
    except UserError as exc:
        print(f"nao-session: error: {exc.format()}", file=sys.stderr)
        return EXIT_USER_ERROR
    except BrokenPipeError:  # output piped into `head` and the like
        sys.stderr.close()
        return 0
    except KeyboardInterrupt:
        print("nao-session: interrupted", file=sys.stderr)
        return 130


@contextlib.contextmanager
def _sigterm_as_ctrl_c() -> Iterator[None]:
    """SIGTERM ends any command as Ctrl-C does (exit 130, "interrupted", through every `finally`).

    Commands that drive a robot or screens install their own asyncio handlers for both signals
    while they run (the safe-stop path); this covers the rest, e.g. a virtual-clock session.
    """

    def interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    try:
        previous = signal.signal(signal.SIGTERM, interrupt)
    except ValueError:  # not the main thread (the CLI called from a test's worker thread)
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
