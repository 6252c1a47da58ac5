"""Commands that run sessions: `run`, `demo`, `validate`."""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from runtime.core.errors import UserError
from runtime.core.events import TASKS
from runtime.core.paths import make_private_folder

if TYPE_CHECKING:
    from runtime.screens.spec import ScreensSpec
    from runtime.session.contracts import PanelSpec, Program, SessionOptions, WizardKind
    from runtime.session.run import SessionResult

DEMO_SCENARIO = Path("scenarios") / "storytelling.toml"
SIM_TASKS = TASKS
DEFAULT_SIM_CHILD = "JATT=2,NAME=2"
CHILD_NAME_MAX = 40  # characters: the robot says it in every NAME prompt
DEMO_RERUN = "save=auto"
PANELS_PORT = 8766  # the web panels' own server (without browser screens, which would serve them)


def parse_sim_child(text: str) -> dict[str, int]:
    """'JATT=2,NAME=3' → {"JATT": 2, "NAME": 3}; each 1–4, both tasks required."""
    profile: dict[str, int] = {}
    for item in filter(None, (p.strip() for p in text.split(","))):
        task, sep, value = item.partition("=")
        task = task.strip().upper()
        if not sep or task not in SIM_TASKS:
            raise UserError(
                f"expected TASK=LEVEL items with TASK in {', '.join(SIM_TASKS)}, got {item!r}", where="--sim-child"
            )
        if not value.strip().isdigit() or not 1 <= int(value) <= 4:
            raise UserError(f"the level of {task} must be 1, 2, 3 or 4, got {value.strip()!r}", where="--sim-child")
        profile[task] = int(value)
    missing = [t for t in SIM_TASKS if t not in profile]
    if missing:
        raise UserError(f"missing {', '.join(missing)} (example: JATT=2,NAME=3)", where="--sim-child")
    return profile


def check_child_name(name: str | None) -> str | None:
    """`--child-name`: left out means 'friend'; given, it must have letters the robot can say."""
    if name is None:
        return None
    if not name.strip():
        raise UserError(
            "is empty: give the child's first name, or leave --child-name out for 'friend'", where="--child-name"
        )
    if not name.isprintable():  # a newline or a terminal escape would be said, shown and logged
        raise UserError(
            "has a control character (a newline, a tab, an escape): give the name as it is said", where="--child-name"
        )
    if len(name.strip()) > CHILD_NAME_MAX:
        raise UserError(
            f"is {len(name.strip())} characters long: a first name has at most {CHILD_NAME_MAX}", where="--child-name"
        )
    return name.strip()


def check_seed(seed: int | None) -> None:
    """A seed reproduces a session: any whole number from 0 (numpy's seed sequences take no negative one)."""
    if seed is not None and seed < 0:
        raise UserError(f"must be a whole number from 0 up, got {seed}", where="--seed")


def check_log_dir(path: Path) -> None:
    """The log folder must exist or be creatable, and be writable, before anything starts."""
    if path.exists() and not path.is_dir():
        raise UserError(f"{path} is a file, not a folder", where="--log-dir")
    try:
        make_private_folder(path)  # 0700 when made here: the logs are about a child
    except OSError as exc:
        raise UserError(f"cannot create the log folder {path}: {exc.strerror or exc}", where="--log-dir") from None
    if not path.is_dir() or not os.access(path, os.W_OK | os.X_OK):
        raise UserError(f"the log folder {path} is not a writable folder", where="--log-dir")


def parse_panels(wizard: str, coder: str | None, screens: ScreensSpec) -> tuple[WizardKind, PanelSpec | None]:
    """`--wizard` and `--coder` → the wizard kind and the web panels to serve (None: no page)."""
    from runtime.screens.factory import parse_screens_address
    from runtime.session.contracts import PanelSpec

    text = wizard.strip()
    kinds: dict[str, WizardKind] = {"keyboard": "keyboard", "simulated": "simulated"}
    web = text.removeprefix("keyboard,")
    if text in kinds:
        kind, address = kinds[text], None
    elif web == "web" or web.startswith("web:"):
        kind, address = ("keyboard,web" if text.startswith("keyboard,") else "web"), web.removeprefix("web")
    else:
        raise UserError(
            f"unknown wizard {wizard!r}: expected keyboard, simulated, web[:[HOST:]PORT] or keyboard,web[:[HOST:]PORT]",
            where="--wizard",
        )
    if coder is not None and coder.strip() != "web":
        raise UserError(f"unknown coder {coder!r}: expected web", where="--coder")
    if address is None and coder is None:
        return kind, None
    host, port = parse_screens_address(f"web{address or ''}", prefix="web", where="--wizard", port=PANELS_PORT)
    if address and screens.kind == "browser":
        raise UserError(
            f"the browser screens' server ({screens.host}:{screens.port}) serves the wizard's page too: "
            "give --wizard web without an address",
            where="--wizard",
        )
    return kind, PanelSpec(wizard=address is not None, coder=coder is not None, host=host, port=port)


def _add_session_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", default="fake", help="fake | fake+tcp://HOST:PORT | naoqi://HOST[:PORT]")
    p.add_argument(
        "--wizard",
        default="keyboard",
        metavar="KIND",
        help="keyboard (default) | simulated | web[:[HOST:]PORT] (a touch page, default 127.0.0.1:8766 or the "
        "browser screens' server) | keyboard,web[:…] (both)",
    )
    p.add_argument(
        "--coder",
        default=None,
        metavar="web",
        help="storytelling: a page for an independent coder, whose taps the report compares to the wizard's (§2.4.1)",
    )
    p.add_argument(
        "--sim-child",
        default=None,
        metavar="JATT=L,NAME=L",
        help=f"storytelling scenarios: the simulated child's true response profile, 1-4 per task "
        f"(default {DEFAULT_SIM_CHILD})",
    )
    p.add_argument(
        "--child-model",
        type=Path,
        default=None,
        metavar="FILE",
        help="with --wizard simulated: how the simulated child answers, a parameter file written by `fit` "
        "(as simulate --child-model); default the study's basic weights",
    )
    p.add_argument("--child-name", default=None, help="the name the robot uses (kept out of logs); default 'friend'")
    p.add_argument("--participant", type=int, default=1, help="participant number (counterbalancing)")
    p.add_argument("--seed", type=int, default=None, help="seed: the same seed reproduces the session")
    p.add_argument("--clock", choices=("real", "virtual"), default="real")
    p.add_argument("--log-dir", type=Path, default=Path("logs"))
    p.add_argument("--log-child-name", action="store_true", help="write the child's real name into the log")
    p.add_argument("--screens", default=None, help="fake | browser[:[HOST:]PORT] (default: fake)")
    p.add_argument("--rerun", default=None, help="off | spawn | connect[=ADDR] | save=PATH (default off)")
    p.add_argument("--curve-keys", metavar="DIR", default=None, help="CURVE keys for ZeroMQ links")
    p.add_argument("--quiet", action="store_true", help="print only the summary")


def add_commands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    run = sub.add_parser("run", help="run a session from a scenario file")
    run.add_argument("scenario", type=Path)
    _add_session_options(run)
    run.add_argument(
        "--profile",
        default=None,
        metavar="RNA=v,RJA=v,LANG=v,PNT=v|random|customisations|sampled:MODEL.json",
        help="receiver scenarios: the robot's simulated-child profile (default: the scenario's)",
    )
    run.add_argument(
        "--perception-script",
        type=Path,
        default=None,
        metavar="FILE",
        help="receiver scenarios: timed perception events (JSON lines) fed to the fake robot",
    )
    run.set_defaults(handler=_run_command)

    demo = sub.add_parser("demo", help="the bundled storytelling session: fake robot, simulated child, virtual time")
    demo.add_argument("--seed", type=int, default=1)
    demo.add_argument("--log-dir", type=Path, default=Path("logs"))
    demo.add_argument("--rerun", default=None, help="default: save=<log>.rrd next to the MCAP")
    demo.set_defaults(handler=_demo_command)

    validate = sub.add_parser("validate", help="check a scenario and its story and media")
    validate.add_argument("scenario", type=Path)
    validate.set_defaults(handler=_validate_command)


def options_from_args(args: argparse.Namespace) -> SessionOptions:
    """The `run` command's options, each checked, parsed once into the session's typed options."""
    from runtime.robots.factory import parse_robot
    from runtime.scenarios import load_scenario
    from runtime.screens.factory import parse_screens
    from runtime.session.contracts import KindOptions, SessionOptions

    if args.participant < 1:
        raise UserError("must be a positive number", where="--participant")
    robot = parse_robot(args.robot)
    check_seed(args.seed)
    check_log_dir(args.log_dir)
    if args.rerun and args.rerun != "off":
        from runtime.viewer.convert import parse_target

        parse_target(args.rerun, Path("session.mcap"))  # a bad value exits 2 before anything starts
    if args.curve_keys is not None and robot.kind != "zmq":  # an option without effect is refused, not ignored
        raise UserError(
            "only a fake robot over ZeroMQ (--robot fake+tcp://HOST:PORT) uses CURVE keys", where="--curve-keys"
        )
    screens = parse_screens(args.screens or "fake")
    wizard, panels = parse_panels(args.wizard, args.coder, screens)
    if args.clock == "virtual" and (wizard != "simulated" or panels is not None or not robot.in_process):
        raise UserError(
            "virtual time needs --wizard simulated and --robot fake (in-process): "
            "a person or an outside process cannot keep up with a clock that jumps",
            where="--clock",
        )
    program = load_scenario(args.scenario)
    if args.clock == "virtual" and screens.kind != "fake":
        raise UserError("virtual time needs --screens fake", where="--screens")
    if screens.kind != "fake" and program.screen_setup() is None:
        raise UserError(
            f"{program.kind} scenarios use no screens (the robot alone plays the child): leave --screens out",
            where="--screens",
        )
    if wizard in ("keyboard", "keyboard,web") and not sys.stdin.isatty():
        raise UserError("the keyboard wizard needs a terminal (or use --wizard simulated or web)", where="--wizard")
    if panels is not None and panels.coder and program.coder_grace_s() is None:
        raise UserError(f"{program.kind} scenarios have no coder's page (the trainee codes there)", where="--coder")
    if args.profile is not None and not args.profile.strip():
        raise UserError(
            "is empty: give RNA=v,RJA=v,LANG=v,PNT=v, random, customisations or sampled:MODEL.json, "
            "or leave --profile out for the scenario's default",
            where="--profile",
        )
    program.check(
        KindOptions(sim_child=args.sim_child, profile=args.profile, perception_script=args.perception_script), robot
    )
    return SessionOptions(
        program=program,
        robot=robot,
        wizard=wizard,
        panels=panels,
        sim_child=parse_sim_child(args.sim_child or DEFAULT_SIM_CHILD),
        child_model=_child_model(args.child_model, wizard, program),
        child_name=check_child_name(args.child_name),
        participant=args.participant,
        seed=args.seed,
        clock=args.clock,
        log_dir=args.log_dir,
        log_child_name=args.log_child_name,
        screens=screens,
        rerun=args.rerun or "off",
        console=not args.quiet,
        curve_keys=args.curve_keys,
        profile=args.profile,
        perception_script=args.perception_script,
        auto_resume=True,
    )


def _child_model(path: Path | None, wizard: str, program: Program) -> Path | None:
    """`--child-model FILE`, checked: only a simulated storytelling child answers with one."""
    if path is None:
        return None
    if wizard != "simulated":
        raise UserError("is the simulated child's: use it with --wizard simulated", where="--child-model")
    if program.kind != "storytelling":
        raise UserError(
            f"only storytelling scenarios have a simulated child (this one is {program.kind})", where="--child-model"
        )
    from runtime.sim.batch import check_child_model

    return check_child_model(path)


def bundled(relative: Path) -> Path:
    """A file the project ships (a scenario, a story): from the checkout when run from one, else
    from `<prefix>/share/nao-session/`, where the wheel installs them (pyproject's data-files)."""
    import site
    import sys
    import sysconfig

    package_root = Path(__file__).resolve().parents[2]  # the checkout, or site-packages
    installed_under = package_root.parents[2:3]  # site-packages is <prefix>/lib/pythonX.Y/site-packages
    user_base = [Path(site.USER_BASE)] if site.USER_BASE else []
    prefixes = (*installed_under, Path(sys.prefix), Path(sysconfig.get_path("data")), *user_base)
    for base in (package_root, *(prefix / "share" / "nao-session" for prefix in prefixes)):
        if (base / relative).is_file():
            return base / relative
    raise UserError(
        f"the bundled {relative} is not installed with this copy of nao-session "
        f"(looked in {package_root} and {sys.prefix}/share/nao-session)"
    )


def _print_result(result: SessionResult, wall_s: float) -> None:
    print(f"session {result.session_id} ({result.outcome}, {wall_s:.2f} s wall time, seed {result.seed})")
    for line in result.facts.summary_lines():
        print(f"  {line}")
    if result.log_path is not None:
        print(f"log: {result.log_path.resolve()}")


EXIT_CODES = {"finished": 0, "aborted": 0, "interrupted": 130, "error": 1}


def _exit_code(result: SessionResult) -> int:
    """0 when the session finished or the wizard aborted it; 130 for Ctrl-C/SIGTERM; 1 for an error."""
    return EXIT_CODES.get(result.outcome, 1)


def _run_command(args: argparse.Namespace) -> int:
    from runtime.session.run import execute

    options = options_from_args(args)
    started = time.perf_counter()
    result = execute(options)
    _print_result(result, time.perf_counter() - started)
    _print_timeline(options.rerun, result)
    return _exit_code(result)


def _demo_command(args: argparse.Namespace) -> int:
    check_seed(args.seed)
    check_log_dir(args.log_dir)
    from runtime.scenarios import load_scenario
    from runtime.session.contracts import SessionOptions
    from runtime.session.run import execute

    options = SessionOptions(
        program=load_scenario(bundled(DEMO_SCENARIO)),
        wizard="simulated",
        sim_child={"JATT": 2, "NAME": 3},
        child_name="Alex",
        participant=1,
        seed=args.seed,
        clock="virtual",
        log_dir=args.log_dir,
        console=False,
        rerun=args.rerun or DEMO_RERUN,
    )
    started = time.perf_counter()
    result = execute(options)
    _print_result(result, time.perf_counter() - started)
    _print_timeline(options.rerun, result)
    return _exit_code(result)


def _print_timeline(rerun: str, result: SessionResult) -> None:
    """Name the .rrd a `--rerun save=…` session wrote, as the log is named."""
    kind, _, where = rerun.partition("=")
    if kind != "save":
        return
    timeline = result.log_path.with_suffix(".rrd") if where == "auto" and result.log_path else Path(where)
    if timeline.exists():
        print(f"rerun timeline: {timeline.resolve()} (open it with `rerun {timeline.resolve()}`)")


def _validate_command(args: argparse.Namespace) -> int:
    from runtime.scenarios import load_scenario

    print("\n".join(load_scenario(args.scenario).describe_lines()))
    return 0
