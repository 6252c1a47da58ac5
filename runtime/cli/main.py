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
import importlib
import signal
import sys
from collections.abc import Iterator, Sequence

from runtime import __version__
from runtime.core.errors import EXIT_USER_ERROR, UserError

# Modules (or "module:adder") that contribute sub-commands, in the order they appear in `--help`.
COMMAND_MODULES: tuple[str, ...] = (
    "runtime.cli.session_commands",          # run, demo, validate
    "runtime.cli.robot_commands",            # fake-robot, naoqi-emulator
    "runtime.cli.log_commands:add_inspect",  # inspect
    "runtime.cli.plan_commands",             # plan
    "runtime.cli.report_commands",           # fit, report, simulate
    "runtime.cli.profiles_commands",         # profiles
    "runtime.cli.screens_commands",          # screens-check
    "runtime.cli.log_commands:add_replay",   # replay
    "runtime.cli.keys_commands",             # keys
    "runtime.cli.log_commands:add_recover",  # recover
)


class _Parser(argparse.ArgumentParser):
    """argparse that reports bad options with exit code 2 and our one-line style."""

    def error(self, message: str) -> None:  # noqa: D401 - argparse API
        self.print_usage(sys.stderr)
        print(f"nao-session: error: {message}", file=sys.stderr)
        raise SystemExit(EXIT_USER_ERROR)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="nao-session", description="Session runtime for NAO in autism therapy research.")
    parser.add_argument("--version", action="version", version=f"nao-session {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for entry in COMMAND_MODULES:
        name, _, adder = entry.partition(":")
        getattr(importlib.import_module(name), adder or "add_commands")(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "handler", None):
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
