"""Loading TOML/JSON files into pydantic models with errors a scenario author can act on.

Every problem becomes a `UserError` naming the file, the key path (``timing.trial_timeout_s``,
``parts[3].still``) or the line, and what is expected — in plain words ("must be a whole
number", "must be a table with keys …"), never pydantic's ("valid dictionary or instance of").
All the problems of a file are named at once, the first one first.

File models are strict: a number must be written as a number (`horizon = true` or
`horizon = "4"` is refused, never read as 1 or 4); a whole number is accepted where a decimal
one is expected.
"""

from __future__ import annotations

import contextlib
import re
import tomllib
import types
import typing
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from pydantic import BaseModel, ConfigDict, ValidationError

from runtime.core.errors import UserError
from runtime.core.paths import is_file, is_folder

if TYPE_CHECKING:
    from pydantic_core import ErrorDetails

M = TypeVar("M", bound=BaseModel)
SHOWN_MAX = 60  # characters of a wrong value quoted in a message


class Strict(BaseModel):
    """Base for file models: unknown keys are errors (they are usually typos), and no value is
    converted to a field's type (true is not 1, "4" is not 4; 4 is still a fine 4.0)."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


def read_toml(path: Path) -> dict[str, Any]:
    if is_folder(path):
        raise UserError("is a directory, expected a TOML file", file=path)
    if not is_file(path):  # missing, a name no file system accepts, a device
        raise UserError("file not found", file=path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise UserError(f"not UTF-8 text (byte {exc.start})", file=path) from None
    except OSError as exc:  # unreadable: permissions, a vanished network share
        raise UserError(f"cannot read: {exc.strerror or exc}", file=path) from None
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


def _is_branch(part: Any) -> bool:
    """A location part pydantic adds for a union branch or a validator, not a key of the file."""
    text = str(part)
    return "[" in text or text.startswith(("function-", "tagged-union")) or text in _BRANCH_NAMES


_BRANCH_NAMES = frozenset({"int", "float", "str", "bool", "none", "list", "dict"})


def key_path(loc: tuple[Any, ...]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif not _is_branch(part):
            out += ("." if out else "") + str(part)
    return out or "(top level)"


def validate(model: type[M], data: Any, file: Path) -> M:
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        problems = describe_errors(model, exc)
        (where, problem), *others = problems
        raise UserError(problem, file=file, where=where, also=others) from None


def describe_errors(model: type[BaseModel], exc: ValidationError) -> list[tuple[str, str]]:
    """Every problem of `exc` as (key path, plain words); the branches of a union at one key merged."""
    by_place: dict[str, list[ErrorDetails]] = {}
    for error in exc.errors():
        by_place.setdefault(key_path(tuple(error["loc"])), []).append(error)
    return [(where, _describe_place(model, errors)) for where, errors in by_place.items()]


def _describe_place(model: type[BaseModel], errors: list[ErrorDetails]) -> str:
    literals = [e for e in errors if e["type"] == "literal_error"]
    if len(literals) > 1:
        allowed = [v for e in literals for v in _expected_values(e)]
        return f"must be one of {', '.join(allowed)}{_got(literals[0])}"
    return describe_error(model, errors[0])


def _expected_values(error: ErrorDetails) -> list[str]:
    expected = str((error.get("ctx") or {}).get("expected", ""))
    return re.findall(r"'[^']*'", expected) or [expected]


def describe_error(model: type[BaseModel], error: ErrorDetails) -> str:
    """One pydantic error in plain words, with the value given when it helps."""
    kind = error["type"]
    ctx = error.get("ctx") or {}
    loc = tuple(p for p in error["loc"] if not _is_branch(p))
    if kind == "extra_forbidden":
        known = _keys_of(_model_at(model, loc[:-1]))
        hint = f" (known: {', '.join(known)})" if known else " (check the spelling)"
        return f'unknown key "{loc[-1]}"{hint}' if loc else f"unknown key{hint}"
    if kind == "missing":
        return "required key is missing"
    if kind in ("value_error", "assertion_error"):  # our own validators: their message names the value
        return str(error["msg"]).removeprefix("Value error, ").removeprefix("Assertion failed, ")
    if kind in ("model_type", "dict_type", "model_attributes_type"):
        keys = _keys_of(_model_at(model, loc))
        return f"must be a table{f' with keys {_listed(keys)}' if keys else ''}{_got(error)}"
    if kind == "literal_error":
        return f"must be one of {', '.join(_expected_values(error))}{_got(error)}"
    plain = _PLAIN.get(kind)
    if plain is not None:
        with contextlib.suppress(KeyError, IndexError, ValueError):
            return plain.format(**{k: f"{v:g}" if isinstance(v, float) else v for k, v in ctx.items()}) + _got(error)
    message = str(error["msg"]).replace("Input should be", "must be")
    return message + _got(error)


_PLAIN = {
    "int_type": "must be a whole number",
    "int_parsing": "must be a whole number",
    "int_from_float": "must be a whole number",
    "float_type": "must be a number",
    "float_parsing": "must be a number",
    "finite_number": "must be a finite number",
    "bool_type": "must be true or false",
    "bool_parsing": "must be true or false",
    "string_type": "must be text (in quotes)",
    "list_type": "must be a list [ … ]",
    "greater_than": "must be greater than {gt}",
    "greater_than_equal": "must be at least {ge}",
    "less_than": "must be less than {lt}",
    "less_than_equal": "must be at most {le}",
    "string_too_short": "must have at least {min_length} character(s)",
    "string_too_long": "must have at most {max_length} characters",
    "string_pattern_mismatch": "must match the pattern {pattern}",
    "too_short": "must have at least {min_length} item(s)",
    "too_long": "must have at most {max_length} items",
}


def _got(error: ErrorDetails) -> str:
    if "input" not in error or isinstance(error["input"], (dict, list)):
        return ""
    return f", got {shown(error['input'])}"


def shown(value: Any) -> str:
    """A value as the user wrote it (true, not True), cut when long."""
    text = ("true" if value else "false") if isinstance(value, bool) else repr(value)
    return text if len(text) <= SHOWN_MAX else text[: SHOWN_MAX - 1] + "…"


def _listed(keys: list[str]) -> str:
    return keys[0] if len(keys) == 1 else f"{', '.join(keys[:-1])} and {keys[-1]}"


def _keys_of(model: Any) -> list[str]:
    return list(model.model_fields) if isinstance(model, type) and issubclass(model, BaseModel) else []


def _model_at(model: Any, loc: tuple[Any, ...]) -> Any:
    """The type found by following `loc` (keys and list indices) from `model`; None when lost."""
    current = _unwrapped(model)
    for part in loc:
        if isinstance(part, int):
            args = typing.get_args(current)
            current = _unwrapped(args[-1]) if typing.get_origin(current) in (list, tuple, dict) and args else None
        elif isinstance(current, type) and issubclass(current, BaseModel) and part in current.model_fields:
            current = _unwrapped(current.model_fields[part].annotation)
        else:
            return None
    return current


def _unwrapped(annotation: Any) -> Any:
    """`X | None` → X, `Annotated[X, …]` → X."""
    origin = typing.get_origin(annotation)
    if origin is typing.Annotated:
        return _unwrapped(typing.get_args(annotation)[0])
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        return _unwrapped(args[0]) if len(args) == 1 else annotation
    return annotation
