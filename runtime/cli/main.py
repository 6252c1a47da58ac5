"""The `nao-session` command line.

Every command's parser and entry point is in a module of `runtime.cli` (`<area>_commands.py`),
which calls the library packages to do the work; this module only gathers them. A command
module exposes ``add_commands(subparsers)``, which adds its sub-parsers and sets
``handler=<callable(args) -> int>`` on each; a module whose commands are not neighbours in
`--help` exposes one adder per command instead, named as ``"module:adder"``.

`main` imports only the module of the command it is given (`nao-session simulate …` does not
import the ten other command modules: 30-50 ms of a short batch); `--help`, no command or an
unknown one build the whole parser.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import os
import pkgutil
import signal
import sys
from collections.abc import Callable, Iterator, Sequence
from typing import TYPE_CHECKING, NoReturn

from runtime import __version__
from runtime.core.errors import EXIT_USER_ERROR, UserError

if TYPE_CHECKING:
    Subparsers = argparse._SubParsersAction[argparse.ArgumentParser]  # what every command's adder takes

# The sub-commands, in the order they appear in `--help`: the names each adder adds, and the
# adder ("module:function" in `runtime.cli`), which adds those sub-parsers and sets
# `handler=<callable(args) -> int>` on each. The command modules import their heavy libraries
# inside the handlers, so importing them all (`--help`) costs little; a command imports only its own.
COMMANDS: tuple[tuple[tuple[str, ...], str], ...] = (
    (("run", "demo", "validate"), "session_commands:add_commands"),
    (("fake-robot", "naoqi-emulator"), "robot_commands:add_commands"),
    (("inspect",), "log_commands:add_inspect"),
    (("plan",), "plan_commands:add_commands"),
    (("fit", "report"), "report_commands:add_commands"),
    (("simulate", "sweep"), "sim_commands:add_commands"),
    (("profiles",), "profiles_commands:add_commands"),
    (("ados-sim",), "adossim_commands:add_commands"),
    (("screens-check",), "screens_commands:add_commands"),
    (("replay",), "log_commands:add_replay"),
    (("keys",), "keys_commands:add_commands"),
    (("recover",), "log_commands:add_recover"),
)


def _adder(name: str) -> Callable[[Subparsers], None]:
    """`"module:function"` in `runtime.cli`, imported now (as entry points are named and resolved)."""
    adder: Callable[[Subparsers], None] = pkgutil.resolve_name(f"runtime.cli.{name}")
    return adder


class _Parser(argparse.ArgumentParser):
    """argparse that reports bad options with exit code 2 and our one-line style."""

    def error(self, message: str) -> NoReturn:
        self.print_usage(sys.stderr)
        print(f"nao-session: error: {message}", file=sys.stderr)
        raise SystemExit(EXIT_USER_ERROR)


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The whole parser; with `command`, one with only the sub-parsers of that command's module
    (the same sub-parser, so the same options, help and errors), when it is one."""
    parser = _Parser(prog="nao-session", description="Session runtime for NAO in autism therapy research.")
    parser.add_argument("--version", action="version", version=f"nao-session {__version__}")
    parser.set_defaults(handler=None)
    sub: Subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    wanted = [adder for names, adder in COMMANDS if command in names]
    for adder in wanted or [adder for _, adder in COMMANDS]:
        _adder(adder)(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """The command `argv` names (default: this process's arguments), its exit code."""
    if argv is None:  # the process's entry point, before numpy is imported:
        # one BLAS thread (unless the user says otherwise). The project's arrays are small; a BLAS
        # thread per CPU, started (and spinning) at numpy's import, cost 60 ms of a short
        # `simulate` on 2 CPUs, and `--jobs` workers are the parallelism (Dask's workers do the same).
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    code = _main(list(sys.argv[1:] if argv is None else argv))
    if argv is None:  # the process's entry point, about to end:
        # leave what the command built (modules, numpy, pydantic's models: some 40,000 objects)
        # to the operating system instead of the two full collections of it at interpreter exit
        # (50-80 ms of a short `simulate`). What the command opened is closed by now (logs, robot
        # links, pages); streams are still flushed and `atexit` handlers still run.
        gc.freeze()
    return code


def _main(arguments: list[str]) -> int:
    parser = build_parser(arguments[0] if arguments else None)
    args = parser.parse_args(arguments)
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
