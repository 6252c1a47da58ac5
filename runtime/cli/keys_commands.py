"""`nao-session keys generate DIR`: CURVE key pairs for ZeroMQ links on a lab network.

The keys are made by `runtime.core.security.generate` (zmq is imported only when it runs).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_commands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    keys = sub.add_parser("keys", help="CURVE keys for ZeroMQ links on a lab network")
    actions = keys.add_subparsers(dest="keys_command", metavar="ACTION")
    gen = actions.add_parser("generate", help="create server and client key pairs in DIR (with a README)")
    gen.add_argument("dir", type=Path)
    gen.add_argument("--force", action="store_true", help="replace keys that already exist in DIR")
    gen.set_defaults(handler=_generate_command)
    keys.set_defaults(handler=lambda args: _usage(keys))


def _usage(parser: argparse.ArgumentParser) -> int:
    parser.print_help()
    return 2


def _generate_command(args: argparse.Namespace) -> int:
    from runtime.core.security import README_NAME, generate

    written = generate(args.dir, force=args.force)
    print(f"wrote {len(written)} files to {args.dir}:")
    for path in written:
        print(f"  {path.relative_to(args.dir)}")
    print(f"see {args.dir / README_NAME} for which file goes on which machine")
    return 0
