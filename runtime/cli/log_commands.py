"""`nao-session inspect`, `replay` and `recover`: a session log read back, shown in rerun, repaired.

The work is done by `runtime.log.inspection`, `runtime.viewer.replay` and `runtime.log.recover`.
mcap and rerun are imported only when a command runs, so `nao-session --help` stays fast.
The three commands are not neighbours in `--help`, so this module has one adder per command
(`add_inspect`, `add_replay`, `add_recover`), each listed in `runtime.cli.main.COMMANDS`.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from runtime.core.errors import UserError
from runtime.log.recover import RECOVERED_SUFFIX, recover

# --- inspect ----------------------------------------------------------------------------------


def add_inspect(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("inspect", help="show a session log's phases, task instances and trials")
    p.add_argument("log", type=Path)
    out = p.add_mutually_exclusive_group()
    out.add_argument("--json", action="store_true", help="print everything as one JSON object")
    out.add_argument("--csv", type=Path, metavar="FILE", help="write one row per trial (SPSS/Excel/pandas)")
    p.set_defaults(handler=_inspect_command)


def _inspect_command(args: argparse.Namespace) -> int:
    from runtime.log.inspection import as_json, is_receiver_session, load, receiver_note, table, write_csv
    from runtime.log.reader import printable

    contents, facts = load(args.log)
    if args.json:
        print(json.dumps(as_json(contents, facts), indent=2))
    elif args.csv:
        n = write_csv(args.csv, contents, facts)
        why = f" (only the header: {receiver_note(args.log)})" if is_receiver_session(contents, facts) else ""
        print(f"wrote {n} trials to {args.csv}{why}")
    else:
        print("\n".join(printable(line) for line in table(contents, facts)))
    return 0


# --- replay -----------------------------------------------------------------------------------


def add_replay(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("replay", help="replay a session log (MCAP) in rerun: to an .rrd file and/or a viewer")
    p.add_argument("log", type=Path, metavar="LOG.mcap")
    p.add_argument(
        "--save",
        type=Path,
        metavar="OUT.rrd",
        help="write a rerun recording (default, when no viewer is asked for: LOG.rrd next to the log)",
    )
    viewer = p.add_mutually_exclusive_group()
    viewer.add_argument("--spawn", action="store_true", help="start a rerun viewer and stream to it")
    viewer.add_argument(
        "--connect",
        nargs="?",
        const="",
        metavar="ADDR",
        help="stream to a running viewer (default rerun+http://127.0.0.1:9876/proxy)",
    )
    p.add_argument("--force", action="store_true", help="replace the --save file if it exists")
    p.set_defaults(handler=_replay_command)


def _replay_command(args: argparse.Namespace) -> int:
    from runtime.viewer.replay import replay

    if args.log.suffix.lower() != ".mcap" and args.log.exists():
        raise UserError("expected an MCAP session log (.mcap)", file=args.log)
    save = args.save
    if save is None and not args.spawn and args.connect is None:
        save = args.log.with_suffix(".rrd")
    if save is not None and save.suffix.lower() != ".rrd":
        raise UserError(f"the rerun recording should end in .rrd, got {save.name!r}", where="--save")
    if save is not None:
        from runtime.viewer.convert import checked_rrd_path

        checked_rrd_path(save, where="--save")
        if args.save is not None and save.exists() and not args.force:
            raise UserError("already exists (use --force to replace it)", file=save, where="--save")
    result = replay(args.log, save=save, spawn=args.spawn, connect=args.connect)
    if result.damaged:
        print(
            f"nao-session: warning: {args.log}: the log was not closed properly (its writer was killed?): "
            f"replaying the {result.events} events that could be read ({result.damage.lstrip('; ')})",
            file=sys.stderr,
        )
    for problem in result.problems:
        print(f"nao-session: warning: rerun: {problem}", file=sys.stderr)
    where = f" → {result.saved}" if result.saved is not None else ""
    print(
        f"replayed session {result.session_id}: {result.events} events, {result.rows} rerun rows"
        f"{where} in {result.seconds:.2f} s"
    )
    return 0


# --- recover ----------------------------------------------------------------------------------


def add_recover(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("recover", help="rewrite a damaged log (writer killed) into a valid MCAP")
    p.add_argument("log", type=Path, metavar="DAMAGED.mcap")
    p.add_argument(
        "-o",
        "--output",
        type=Path,
        metavar="FIXED.mcap",
        default=None,
        help=f"where to write (default: next to it, *{RECOVERED_SUFFIX})",
    )
    p.add_argument("--force", action="store_true", help="replace the output file if it exists")
    p.set_defaults(handler=_recover_command)


def _recover_command(args: argparse.Namespace) -> int:
    from runtime.core.paths import is_folder

    if args.output is not None and is_folder(args.output):
        raise UserError(
            f"{args.output} is a folder: give the file to write (e.g. "
            f"{args.output / (args.log.stem + RECOVERED_SUFFIX)})",
            where="-o",
        )
    result = recover(args.log, args.output, force=args.force)
    state = "was damaged" if result.was_damaged else "was complete (rewritten anyway)"
    print(
        f"{result.source} {state}: wrote {result.messages} messages, {result.metadata} metadata records, "
        f"{result.attachments} attachments to {result.output}"
    )
    for note in result.notes:
        print(f"  {note}")
    for mismatch in result.mismatches:  # copied as found, with the recorded hash: still visible in the copy
        print(
            f"nao-session: warning: {result.source}: {mismatch}; copied as it is, the mismatch stays visible",
            file=sys.stderr,
        )
    return 0
