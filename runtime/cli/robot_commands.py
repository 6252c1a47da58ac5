"""`nao-session fake-robot` and `naoqi-emulator`: a robot for tests and rehearsals, as its own process.

The servers are `runtime.robots.fake.serve` (ZeroMQ) and `runtime.robots.naoqi_emulator.serve`
(libqi); zmq and qi are imported only when a command runs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from runtime.core.errors import UserError

# The fake robot's own default (runtime.robots.fake.WATCHDOG_S), written here so that building the
# parser imports no asyncio; tests/test_architecture.py keeps the two equal.
WATCHDOG_DEFAULT_S = 1.0


def add_commands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("fake-robot", help="run the fake robot as its own process (ZeroMQ)")
    p.add_argument("--bind", default="tcp://127.0.0.1:5590", help="ZeroMQ address to bind (loopback by default)")
    p.add_argument(
        "--watchdog",
        type=float,
        default=WATCHDOG_DEFAULT_S,
        help="seconds without the runtime's heartbeat before a safe stop (default %(default)s)",
    )
    p.add_argument("--curve-keys", metavar="DIR", help="require CURVE authentication with keys from DIR")
    p.add_argument(
        "--time-scale",
        type=float,
        default=1.0,
        help="multiply every primitive's duration (0.25 = four times faster; for quick tests)",
    )
    p.add_argument(
        "--receipts",
        type=Path,
        default=None,
        metavar="FILE.jsonl",
        help="write a JSON line per command received, stamped with the monotonic clock (benchmarks)",
    )
    p.set_defaults(handler=_fake_robot_command)

    p = sub.add_parser("naoqi-emulator", help="serve NAOqi-named services from a standalone libqi session (tests)")
    p.add_argument("--listen", default="tcp://127.0.0.1:9559", help="tcp://HOST:PORT (default %(default)s)")
    p.add_argument(
        "--record", type=Path, default=None, metavar="CALLS.jsonl", help="write every call as a JSON line to this file"
    )
    p.add_argument(
        "--time-scale",
        type=float,
        default=1.0,
        help="multiply every simulated duration (below 1: faster, for quick tests; default %(default)s)",
    )
    p.set_defaults(handler=_naoqi_emulator_command)


def _fake_robot_command(args: argparse.Namespace) -> int:
    import asyncio

    from runtime.robots.fake import serve

    curve = None
    if args.curve_keys:
        from runtime.core.security import CurveKeys

        curve = CurveKeys.load(args.curve_keys)
    from runtime.core.security import require_curve_off_loopback
    from runtime.robots.factory import zmq_endpoint

    zmq_endpoint(args.bind, where="--bind", expected="expected tcp://HOST:PORT or ipc://PATH")
    require_curve_off_loopback(args.bind, curve, where="--bind")
    if args.watchdog <= 0:
        raise UserError("must be a positive number of seconds", where="--watchdog")
    if not 0 < args.time_scale <= 100:
        raise UserError(f"must be greater than 0 and at most 100, got {args.time_scale:g}", where="--time-scale")
    if args.receipts is None:
        return asyncio.run(serve(args.bind, args.watchdog, curve, args.time_scale))
    try:
        receipts = args.receipts.open("w", encoding="utf-8")
    except OSError as exc:
        raise UserError(f"cannot write the receipts: {exc.strerror or exc}", file=args.receipts) from None
    with receipts:
        return asyncio.run(serve(args.bind, args.watchdog, curve, args.time_scale, receipts))


def _naoqi_emulator_command(args: argparse.Namespace) -> int:
    try:
        import qi  # noqa: F401
    except ImportError:
        raise UserError("the NAOqi emulator needs the 'qi' package; install nao-session[naoqi]") from None
    import os
    import signal
    import threading

    from runtime.robots.naoqi_emulator import serve

    if not 0 < args.time_scale <= 100:
        raise UserError(f"must be greater than 0 and at most 100, got {args.time_scale:g}", where="--time-scale")
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    code = serve(args.listen, args.record, time_scale=args.time_scale, stop=stop)
    print("naoqi-emulator: stopped", file=sys.stderr, flush=True)
    sys.stdout.flush()
    # libqi's threads may still be tearing down: interpreter finalisation then sometimes aborts
    # the process (SIGABRT, seen 1 run in 6). Everything is closed and flushed: leave at once.
    os._exit(code)
