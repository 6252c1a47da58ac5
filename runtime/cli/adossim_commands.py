"""`nao-session ados-sim`: ADOS-Sim (thesis §4.4, fig. 4.8–4.9) on the command line or as a page.

See docs/adossim.md. The work is in `runtime.adossim.simulator` (and `runtime.adossim.server`
for ``--serve``), imported inside the handler so `nao-session --help` stays fast.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from runtime.cli.profiles_commands import seed_argument
from runtime.core.errors import UserError

DEFAULT_PORT = 8770  # runtime.adossim.server.DEFAULT_PORT, repeated so --help imports nothing heavy


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of years, not {text!r}") from None


def _whole(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, not {text!r}") from None


def _port(text: str) -> int:
    value = _whole(text)
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"a port is 0–65535 (0: any free port), not {value}")
    return value


def add_commands(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    sim = subparsers.add_parser(
        "ados-sim",
        help="ADOS-Sim: from a child's descriptors to the behaviours seen in each ADOS task",
        description="Thesis §4.4: age, severity and speech → a total score in the conversion table's range → "
        "a DB-MMS feature vector with that total → per ADOS task, compatible behaviours (GBS). "
        "With --serve, the same as a page (fig. 4.9). See docs/adossim.md.",
    )
    sim.add_argument("--age", type=_number, metavar="Y", help="chronological age, 2–14 years")
    sim.add_argument("--severity", type=_whole, metavar="S", help="severity, 1–10")
    sim.add_argument("--speech", choices=("none", "some"), help="language ability: none (no words) or some words")
    sim.add_argument(
        "--model",
        type=Path,
        metavar="MODEL.json",
        help="profile model from `profiles fit` (default: the shipped one, fitted on SYNTHETIC data)",
    )
    sim.add_argument(
        "--conversion",
        type=Path,
        metavar="TABLE.csv",
        help="severity conversion table (default: the shipped ILLUSTRATIVE one, invented numbers)",
    )
    sim.add_argument(
        "--behaviours",
        type=Path,
        metavar="FILE",
        help="behaviour database (TOML, the format of runtime/adossim/behaviour_database.toml), checked on load",
    )
    sim.add_argument(
        "--seed", type=seed_argument, help="random seed: the same seed gives the same run (default: fresh)"
    )
    sim.add_argument("--json", action="store_true", help="print one JSON object")
    sim.add_argument(
        "--features", action="store_true", help="also show the feature value behind each behaviour (for trainers)"
    )
    sim.add_argument(
        "--serve",
        nargs="?",
        const=DEFAULT_PORT,
        type=_port,
        metavar="PORT",
        help=f"serve the page instead (default port {DEFAULT_PORT}; 0: any free port), until Ctrl-C",
    )
    sim.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1, loopback)")
    sim.add_argument(
        "--allow-network",
        action="store_true",
        help="allow a --host reachable from the network (the page has no login)",
    )
    sim.set_defaults(handler=_ados_sim)


def _ados_sim(args: argparse.Namespace) -> int:
    descriptors = {"age": args.age, "severity": args.severity, "speech": args.speech}
    if args.serve is not None:
        given = [name for name, value in descriptors.items() if value is not None]
        if given or args.json or args.features:
            extra = (
                [f"--{n}" for n in given]
                + (["--json"] if args.json else [])
                + (["--features"] if args.features else [])
            )
            raise UserError(f"{', '.join(extra)} go with a single run, not with --serve (the page asks for them)")
        return _serve(args)
    if args.host != "127.0.0.1" or args.allow_network:
        raise UserError("--host and --allow-network go with --serve")
    missing = [f"--{name}" for name, value in descriptors.items() if value is None]
    if missing:
        raise UserError(f"missing {', '.join(missing)} (or use --serve for the page)")
    import numpy as np

    from runtime.adossim.simulator import Simulator, check_descriptors, format_simulation

    try:
        check_descriptors(args.age, args.severity, args.speech)
    except UserError as exc:
        raise UserError(exc.problem, where=f"--{exc.where}") from None
    simulator = Simulator(args.model, args.conversion, args.behaviours)
    simulation = simulator.simulate(args.age, args.severity, args.speech, np.random.default_rng(args.seed))
    if args.json:
        payload: dict[str, Any] = simulation.as_json()
        json.dump(payload, sys.stdout, ensure_ascii=False)
        sys.stdout.write("\n")
        return 0
    print(format_simulation(simulation, show_features=args.features))
    return 0


def _serve(args: argparse.Namespace) -> int:
    import asyncio

    from runtime.adossim.server import AdosSimServer, check_bind
    from runtime.adossim.simulator import Simulator

    check_bind(args.host, args.allow_network)
    simulator = Simulator(args.model, args.conversion, args.behaviours)

    async def serve() -> None:
        server = AdosSimServer(
            simulator, host=args.host, port=args.serve, seed=args.seed, allow_network=args.allow_network
        )
        await server.start()
        try:
            print(f"ADOS-Sim page: {server.url}  (Ctrl-C to stop)", flush=True)
            await asyncio.Event().wait()
        finally:
            await server.close()

    try:
        asyncio.run(serve())
    except KeyboardInterrupt:
        print("ADOS-Sim page stopped", file=sys.stderr)
    return 0
