"""Options several commands share (`report`'s and `simulate`'s output, whole-number options), in a
module of their own so that a command imports only these, not the other command's module."""

from __future__ import annotations

import argparse
from pathlib import Path

from runtime.core.errors import UserError


def add_output_options(p: argparse.ArgumentParser) -> None:
    out = p.add_mutually_exclusive_group()
    out.add_argument("--json", action="store_true", help="print one JSON object")
    out.add_argument("--csv", type=Path, metavar="FILE", help="write one row per mode and task")


def int_option(text: str, option: str, low: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise UserError(f"not an integer: {text!r}", where=option) from None
    if value < low:
        raise UserError(f"must be at least {low}, got {value}", where=option)
    return value
