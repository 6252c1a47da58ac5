"""Loading TOML/JSON files into pydantic models with errors a scenario author can act on.

Every problem becomes a `UserError` naming the file, the key path (``timing.trial_timeout_s``,
``parts[3].still``) or the line, and what is expected.
"""
from __future__ import annotations

import re
import tomllib
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ConfigDict, ValidationError

from runtime.errors import UserError

M = TypeVar("M", bound=BaseModel)


class Strict(BaseModel):
    """Base for file models: unknown keys are errors (they are usually typos)."""

    model_config = ConfigDict(extra="forbid", frozen=True)


def read_toml(path: Path) -> dict[str, Any]:
    if not path.exists():
        raise UserError("file not found", file=path)
    if path.is_dir():
        raise UserError("is a directory, expected a TOML file", file=path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise UserError(f"not UTF-8 text (byte {exc.start})", file=path) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        message = str(exc)
        match = re.search(r"\(at line (\d+), column (\d+)\)", message)
        where = f"line {match.group(1)}, column {match.group(2)}" if match else None
        problem = re.sub(r"\s*\(at line \d+, column \d+\)", "", message) or "invalid TOML"
        raise UserError(f"invalid TOML: {problem}", file=path, where=where) from None


def file_at(base: Path, relative: str) -> Path | None:
    """`base / relative`, resolved, if it is an existing file; None otherwise — also for names no file
    system accepts (too long, a NUL byte), which `Path.resolve()`/`is_file()` raise on."""
    try:
        path = (base / relative).resolve()
        return path if path.is_file() else None
    except (OSError, ValueError):
        return None


def key_path(loc: tuple[Any, ...]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif part in ("function-after", "function-before") or str(part).startswith(("function-", "tagged-union")):
            continue
        else:
            out += ("." if out else "") + str(part)
    return out or "(top level)"


def validate(model: type[M], data: Any, file: Path) -> M:
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        problem = _describe(first)
        more = len(exc.errors()) - 1
        if more:
            problem += f" (and {more} more problem{'s' if more > 1 else ''})"
        raise UserError(problem, file=file, where=key_path(tuple(first["loc"]))) from None


def _describe(error: dict[str, Any]) -> str:
    kind = error["type"]
    if kind == "extra_forbidden":
        return "unknown key (check the spelling)"
    if kind == "missing":
        return "required key is missing"
    message = error["msg"]
    message = message.removeprefix("Value error, ").removeprefix("Assertion failed, ")
    if "input" in error and kind not in ("missing",) and not isinstance(error["input"], (dict, list)):
        return f"{message}, got {error['input']!r}"
    return message
