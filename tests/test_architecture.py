"""The layout promises of docs/architecture.md that import-linter does not check.

import-linter (`make check`) holds the dependency rule itself; these hold the rest: the CLI
starts without the heavy libraries, the packages stay small and say what they own.
"""
from __future__ import annotations

import ast
import json
import os
import subprocess
import sys

import pytest

from tests.conftest import REPO

RUNTIME = REPO / "runtime"
HEAVY = ("numpy", "scipy", "pydantic", "rerun", "aiohttp", "qi", "mcap", "zmq", "networkx", "fastjsonschema",
         "jsonschema", "prompt_toolkit", "PIL", "av", "dask", "distributed")
SUBPACKAGES = ("core", "robots", "screens", "log", "viewer", "provider", "receiver", "session", "planning",
               "analysis", "adossim", "sim", "cli")


def _imported_by(code: str) -> list[str]:
    probe = f"import sys\n{code}\nprint(__import__('json').dumps(sorted(sys.modules)))"
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60, cwd=REPO)
    assert done.returncode == 0, done.stderr
    return list(json.loads(done.stdout.splitlines()[-1]))


def test_help_imports_none_of_the_heavy_libraries() -> None:
    loaded = _imported_by("from runtime.cli.main import build_parser\nbuild_parser().format_help()")
    heavy = sorted({m.split(".")[0] for m in loaded} & set(HEAVY))
    assert heavy == [], f"`nao-session --help` imports {heavy}: import them inside the command handlers"
    # and the probe itself is not vacuous: the parser was really built from every command module
    assert "runtime.cli.session_commands" in loaded and "runtime.cli.plan_commands" in loaded


def test_each_command_name_builds_the_parser_of_its_own_module_only() -> None:
    """`main` builds, for a command it is given, only that command's module's sub-parsers (start-up
    time); the names listed for each module in COMMANDS are exactly the ones it adds."""
    from runtime.cli.main import COMMANDS, build_parser

    def names(parser: object) -> list[str]:
        return list(parser._subparsers._group_actions[0].choices)  # type: ignore[attr-defined]

    everything = names(build_parser())
    assert everything == [name for listed, _ in COMMANDS for name in listed]
    for listed, adder in COMMANDS:
        module = adder.partition(":")[0]
        for name in listed:
            assert [n for n in names(build_parser(name)) if n in listed] == list(listed), (name, adder)
            same_module = [n for group, a in COMMANDS if a.partition(":")[0] == module for n in group]
            assert set(names(build_parser(name))) <= set(same_module), (name, adder)
    assert names(build_parser("no-such-command")) == everything


def test_simulate_imports_no_other_command_module() -> None:
    loaded = _imported_by("from runtime.cli.main import build_parser\nbuild_parser('simulate').format_help()")
    commands = sorted(m for m in loaded if m.startswith("runtime.cli.") and m.endswith("_commands"))
    assert commands == ["runtime.cli.sim_commands"]


@pytest.mark.parametrize("preset, expected", [(None, "1"), ("3", "3")])
def test_the_command_uses_one_blas_thread_unless_the_user_set_it(preset: str | None, expected: str) -> None:
    probe = ("import os, sys\nsys.argv = ['nao-session', 'simulate', '--help']\nfrom runtime.cli.main import main\n"
             "try:\n    main()\nexcept SystemExit:\n    pass\nprint('blas', os.environ.get('OPENBLAS_NUM_THREADS'))")
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    if preset is not None:
        env["OPENBLAS_NUM_THREADS"] = preset
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60, cwd=REPO, env=env)
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines()[-1] == f"blas {expected}"


def test_the_probe_sees_a_heavy_import() -> None:
    assert "numpy" in _imported_by("import runtime.planning.oassistme")


def test_module_counts() -> None:
    top = sorted(p.name for p in RUNTIME.glob("*.py"))
    assert len(top) <= 6, top
    for package in SUBPACKAGES:
        modules = sorted(p.name for p in (RUNTIME / package).glob("*.py") if p.name != "__init__.py")
        assert 1 <= len(modules) <= 15, (package, modules)
    found = sorted(p.name for p in RUNTIME.iterdir() if (p / "__init__.py").exists())
    assert found == sorted(SUBPACKAGES), "a new subpackage belongs in docs/architecture.md and this list"


@pytest.mark.parametrize("package", SUBPACKAGES)
def test_every_subpackage_says_what_it_owns(package: str) -> None:
    docstring = ast.get_docstring(ast.parse((RUNTIME / package / "__init__.py").read_text(encoding="utf-8")))
    assert docstring and len(docstring.split()) >= 8, f"runtime/{package}/__init__.py needs a docstring"


def test_architecture_doc_names_every_layer() -> None:
    text = (REPO / "docs" / "architecture.md").read_text(encoding="utf-8")
    for package in SUBPACKAGES:
        assert f"runtime.{package}" in text, package
    layers = (REPO / "pyproject.toml").read_text(encoding="utf-8")
    assert all(f"runtime.{package}" in layers for package in SUBPACKAGES)


def test_no_getattr_on_contracts() -> None:
    """Contracts are typed: nothing in the session or the CLI asks an object what it is."""
    offenders = []
    for path in [*(RUNTIME / "session").glob("*.py"), *(RUNTIME / "cli").glob("*.py"), RUNTIME / "scenarios.py"]:
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in ("getattr", "hasattr"):
                offenders.append(f"{path.relative_to(REPO)}:{node.lineno}")
    assert offenders == []


def test_python_m_runtime_cli_is_the_command() -> None:
    done = subprocess.run([sys.executable, "-m", "runtime.cli", "--version"], capture_output=True, text=True,
                          timeout=60, cwd=REPO)
    assert done.returncode == 0 and done.stdout.startswith("nao-session ")


def test_parser_defaults_written_in_the_cli_match_the_library() -> None:
    """Where a command names a library default without importing the library (start-up time)."""
    from runtime.cli import robot_commands
    from runtime.cli.main import build_parser
    from runtime.robots import fake
    from runtime.screens.check import CheckOptions

    assert robot_commands.WATCHDOG_DEFAULT_S == fake.WATCHDOG_S
    check = build_parser()._subparsers._group_actions[0].choices["screens-check"]  # type: ignore[union-attr]
    helps = {action.option_strings[0]: action.help or "" for action in check._actions if action.option_strings}
    defaults = CheckOptions()
    for option, value in (("--pattern-s", defaults.pattern_s), ("--still-s", defaults.still_s),
                          ("--wait-s", defaults.wait_s)):
        assert helps[option].endswith(f"(default {value:g})"), (option, helps[option])
