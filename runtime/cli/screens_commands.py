"""`nao-session screens-check SCENARIO`: the screens check (`runtime.screens.check`) before a child
comes in.

The scenario is loaded here (`runtime.scenarios`, imported when the command runs) and the check is
given its story and screen settings, so the screens layer never reads a scenario itself.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from runtime.core.errors import UserError

if TYPE_CHECKING:
    from runtime.screens.check import CheckResult

EXIT_INTERRUPTED = 130


def add_commands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("screens-check", help="show the test pattern and play every media file on the screen pages")
    p.add_argument("scenario", type=Path)
    p.add_argument("--screens", default="browser", help="browser[:[HOST:]PORT] as for `run` (default port 8765)")
    # Defaults: runtime.screens.check.CheckOptions (None here: building the parser imports no asyncio).
    p.add_argument("--pattern-s", type=float, default=None, help="seconds the test pattern stays up (default 5)")
    p.add_argument("--still-s", type=float, default=None, help="seconds each still stays up (default 2)")
    p.add_argument("--clip-max-s", type=float, default=None, help="cut each clip after this many seconds")
    p.add_argument("--wait-s", type=float, default=None, help="how long to wait for both pages (default 300)")
    p.set_defaults(handler=_screens_check_command)


def _screens_check_command(args: argparse.Namespace) -> int:
    seconds = {
        "--pattern-s": args.pattern_s,
        "--still-s": args.still_s,
        "--wait-s": args.wait_s,
        "--clip-max-s": args.clip_max_s,
    }
    for option, value in seconds.items():
        if value is not None and not 0 <= value <= 3600:
            raise UserError("must be between 0 and 3600 seconds", where=option)
    if not args.screens.startswith("browser"):
        raise UserError("the check drives browser pages: use browser[:[HOST:]PORT]", where="--screens")
    from runtime.core.clock import run_with_clock
    from runtime.scenarios import load_scenario
    from runtime.screens.check import CheckOptions, check_screens

    given = {"pattern_s": args.pattern_s, "still_s": args.still_s, "wait_s": args.wait_s}
    options = CheckOptions(
        screens=args.screens,
        clip_max_s=args.clip_max_s,
        **{name: value for name, value in given.items() if value is not None},
    )

    program = load_scenario(args.scenario)
    setup = program.screen_setup()
    if setup is None:
        raise UserError("this scenario has no story whose media could be checked", file=args.scenario)
    durations = program.clip_durations()
    result = run_with_clock(lambda: check_screens(setup, durations, options), virtual=False)
    if result.interrupted:
        print(
            f"nao-session: {result.interrupted}: screens check stopped; {_blank_summary(result)}",
            file=sys.stderr,
            flush=True,
        )
        return EXIT_INTERRUPTED
    for problem in result.problems:
        print(f"problem: {problem}", flush=True)
    print("screens check: " + ("ok" if not result.problems else f"{len(result.problems)} problem(s)"), flush=True)
    return 0 if not result.problems else 1


def _blank_summary(result: CheckResult) -> str:
    if result.unblanked:
        return f"the {' and '.join(result.unblanked)} screen did not confirm black"
    return "both screens black"
