"""Assembling and running one session: clock, bus, recorder, robot, screens, wizard, runner.

`run_session(options)` owns every background task (robot events, screen events, recorder
flushing, the wizard) and cancels them explicitly at the end. Whatever ends the session —
finished, aborted by the wizard, Ctrl-C, SIGTERM, an error — the `finally` path makes the robot
still and silent (stop speech and motion, keep standing), blanks both screens, logs the end and
closes the MCAP log properly.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import secrets
import signal
import sys
import tempfile
import traceback
from collections.abc import Callable, Coroutine
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from runtime import __version__
from runtime.core.bus import EventBus, PrivacyFilter
from runtime.core.clock import SessionClock, run_with_clock
from runtime.core.errors import UserError
from runtime.core.events import SCREEN_EVENT, SESSION
from runtime.core.facts import SessionFacts
from runtime.core.paths import make_private_folder, open_private
from runtime.core.security import CurveKeys
from runtime.robots.factory import make_robot_backend
from runtime.robots.port import Robot, RobotBackend, RobotLinkError
from runtime.screens.factory import make_screen_backend
from runtime.screens.port import SCREEN_NAMES, ScreenBackend, Screens
from runtime.session.console import LineConsole, SessionStatus
from runtime.session.contracts import Runner, SessionOptions, SessionParts

if TYPE_CHECKING:
    from runtime.log.writer import McapRecorder
    from runtime.session.panels import WebPanels
    from runtime.viewer.live import RerunView

T = TypeVar("T")

SAFE_STOP_TIMEOUT_S = 3.0
BLACK_REPORT_WAIT_S = 0.5  # how long the end of a session waits for the pages' last report


@dataclass
class SessionResult:
    session_id: str
    outcome: str
    log_path: Path | None
    facts: SessionFacts
    seed: int
    session_s: float = 0.0  # length on the session clock


def new_session_id(participant: int) -> str:
    stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%d-%H%M%S")
    return f"{stamp}-p{participant:03d}-{secrets.token_hex(3)}"


def open_robot(options: SessionOptions) -> RobotBackend:
    """The robot backend `--robot` names, set up for the scenario (calibration, language, phrases)."""
    program = options.program
    keys = CurveKeys.load(options.curve_keys) if options.curve_keys else None
    if keys is None and options.robot.kind == "zmq":
        keys = program.curve_keys()
    return make_robot_backend(
        options.robot,
        calibration=program.calibration,
        language=program.language,
        vocabulary=program.vocabulary(),
        curve_keys=keys,
    )


class _Session:
    """One running session's parts and background tasks."""

    def __init__(self, options: SessionOptions) -> None:
        self.options = options
        loop = asyncio.get_running_loop()
        self.clock = SessionClock(loop, virtual=options.clock == "virtual")
        self.seed = options.seed if options.seed is not None else secrets.randbits(32)
        self.session_id = new_session_id(options.participant)
        self.started_utc = dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
        self.bus = EventBus(self.clock, PrivacyFilter(options.child_name, keep_name=options.log_child_name))
        self.facts = SessionFacts()
        self.bus.subscribe(self.facts, SessionFacts.TOPICS)
        self.status = SessionStatus(self.clock.now)
        if options.wizard != "simulated" or options.panels is not None:  # the console's and the panels' status
            self.bus.subscribe(self.status)
        self.tasks: list[asyncio.Task[None]] = []
        self.recorder: McapRecorder | None = None
        self.done = asyncio.Event()
        self.rerun: RerunView | None = None
        self.pause: Callable[[str], None] | None = None  # the runner's, once it exists
        self.panels: WebPanels | None = None  # --wizard web / --coder web

    def metadata(self, backend: str) -> dict[str, str]:
        from runtime.log.writer import sha256_of  # the log's (mcap) code only for a session that records

        scenario = self.options.program
        files = {f"{label}_path": str(path.resolve()) for label, path in scenario.attachments().items()}
        hashes = {f"{label}_sha256": sha256_of(path) for label, path in scenario.attachments().items()}
        return {
            "session_id": self.session_id,
            "version": __version__,
            **files,
            **hashes,
            "seed": str(self.seed),
            "participant": str(self.options.participant),
            "clock": self.options.clock,
            "robot_backend": backend,
            "wizard": self.options.wizard,
            "screens": self.options.screens.text,
            "child_name_logged": str(self.options.log_child_name).lower(),
            "sim_child": ",".join(f"{k}={v}" for k, v in self.options.sim_child.items())
            if self.options.wizard == "simulated"
            else "",
            **({"sim_child_model": str(self.options.child_model)} if self.options.child_model is not None else {}),
            "title": scenario.title,
            "started_utc": self.started_utc,
            **({"coder": "web"} if self.options.panels is not None and self.options.panels.coder else {}),
        }

    def start_recorder(self, backend: str) -> None:
        if not self.options.record:
            return
        from runtime.log.writer import McapRecorder

        path = self.options.log_dir / f"{self.session_id}.mcap"
        self.recorder = McapRecorder(
            path,
            metadata=self.metadata(backend),
            attachments={p.name: p for p in self.options.program.attachments().values()},
        )
        self.bus.subscribe(self.recorder)
        if not self.clock.virtual:
            self.spawn(self._flush_periodically(), "log flusher")

    def spawn(self, coro: Coroutine[Any, Any, None], name: str) -> None:
        """A background task the session owns; one that dies of an error is reported and pauses the session."""
        task = asyncio.create_task(coro, name=name)
        task.add_done_callback(self._report_death)
        self.tasks.append(task)

    def _report_death(self, task: asyncio.Task[None]) -> None:
        if task.cancelled() or task.exception() is None or self.done.is_set():
            return
        exc = task.exception()
        if isinstance(exc, (KeyboardInterrupt, SystemExit)):  # the process is being stopped, not a part
            return
        reason = f"the {task.get_name()} stopped ({type(exc).__name__}: {exc}): the session is paused"
        self.bus.publish(SESSION, {"kind": "warning", "reason": reason})
        print(f"nao-session: {reason}", file=sys.stderr, flush=True)
        if self.pause is not None:
            self.pause(reason)

    async def _flush_periodically(self) -> None:
        assert self.recorder is not None
        while True:
            await asyncio.sleep(0.1)
            self.recorder.tick()

    async def cancel_tasks(self) -> None:
        for task in self.tasks:
            task.cancel()
        for task in self.tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        self.tasks.clear()


async def _follow_robot(robot: Robot, runner: Runner) -> None:
    async for event in robot.events():  # logged there; after a link loss the robot is stopped again
        kind = event.get("kind")
        if kind == "link_lost":
            runner.on_link(False, str(event.get("address", "")))
        elif kind == "link_restored":
            runner.on_link(True, str(event.get("address", "")))


SCREEN_WARNINGS = ("replaced", "page_refused", "page_flood")  # see runtime/screens/browser.py


async def _follow_screens(backend: ScreenBackend, session: _Session) -> None:
    """Log the pages' reports; `screen_lost` when a page drops, `screen_restored` only when a lost one is back.

    A page's first connection is not a restoration: it is logged as its `/screen/event` `connected` only.
    """
    for screen in SCREEN_NAMES:  # the console's screens line starts from the truth, not "connected"
        session.status.screens[screen] = "connected" if backend.connected(screen) else "not connected"
    lost: set[str] = set()
    async for event in backend.events():
        kind, screen = event.get("kind"), str(event.get("screen"))
        session.bus.publish(SCREEN_EVENT, dict(event))
        if kind == "disconnected":
            lost.add(screen)
            session.bus.publish(SESSION, {"kind": "screen_lost", "reason": f"{screen} screen"})
        elif kind == "connected" and screen in lost:
            lost.discard(screen)
            session.bus.publish(SESSION, {"kind": "screen_restored", "reason": f"{screen} screen"})
        elif kind in SCREEN_WARNINGS:  # the operator is told who took a screen, and of refused page data
            session.bus.publish(SESSION, {"kind": "warning", "reason": f"{screen} screen: {event.get('reason', kind)}"})


def execute(options: SessionOptions) -> SessionResult:
    """Run one session to its end on the clock it asks for (real or virtual)."""

    async def main() -> SessionResult:
        return await run_session(options)

    return run_with_clock(main, virtual=options.clock == "virtual")


async def run_session(options: SessionOptions) -> SessionResult:
    session = _Session(options)
    backend = open_robot(options)
    try:
        await backend.connect()
    except RobotLinkError as exc:
        raise UserError(str(exc), where="--robot") from None
    try:
        screen_backend = make_screen_backend(options.screens, session.clock, options.program.screen_setup())
        mount = _prepare_panels(session, screen_backend)
        await screen_backend.start()
        try:
            await _serve_panels(session, screen_backend, mount)
            return await _run_connected(session, backend, screen_backend)
        finally:
            if session.panels is not None:
                with contextlib.suppress(Exception):
                    async with asyncio.timeout(2.0):
                        await session.panels.close()
            with contextlib.suppress(Exception):
                async with asyncio.timeout(2.0):
                    await screen_backend.close()
    finally:
        with contextlib.suppress(Exception):
            async with asyncio.timeout(2.0):
                await backend.close()


def _prepare_panels(session: _Session, screen_backend: ScreenBackend) -> bool:
    """The web panels, if asked for; mounted on the browser screens' server when there is one (True)."""
    spec, program = session.options.panels, session.options.program
    if spec is None:  # the browser screens' code (aiohttp) only for a session that serves pages
        return False
    from runtime.screens.browser import BrowserScreens
    from runtime.session.panels import WebPanels

    session.panels = WebPanels(spec, session.bus, session.status, program.title, program.coder_grace_s() or 0.0)
    session.bus.subscribe(session.panels)
    if isinstance(screen_backend, BrowserScreens):
        screen_backend.mounts.append(session.panels.mount)
        return True
    return False


async def _serve_panels(session: _Session, screen_backend: ScreenBackend, mounted: bool) -> None:
    panels = session.panels
    if panels is None:
        return
    from runtime.screens.browser import BrowserScreens

    if mounted and isinstance(screen_backend, BrowserScreens):
        panels.served_by(screen_backend.guard, screen_backend.host, screen_backend.port)
    else:
        await panels.start_own_server()
    panels.announce()


async def _run_connected(session: _Session, backend: RobotBackend, screen_backend: ScreenBackend) -> SessionResult:
    """The session proper, once the robot and the screens are there (they are closed by the caller)."""
    options = session.options
    session_rng, child_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(session.seed).spawn(2))
    robot = Robot(backend, session.bus)
    screens = Screens(screen_backend, session.bus, options.program.clip_durations())
    outcome = "error"
    loop = asyncio.get_running_loop()
    main_task = asyncio.current_task()
    restore = _install_signal_handlers(loop, main_task, session)
    started = loop.time()
    try:
        session.start_recorder(backend.name)
        if options.rerun != "off":
            from runtime.viewer.live import RerunView

            log_path = session.recorder.path if session.recorder else None
            session.rerun = await _off_the_loop(
                session,
                lambda: RerunView.start(options.rerun, session.bus, session.metadata(backend.name), log_path=log_path),
                abandoned=lambda view: view.close(),
            )
        parts = SessionParts(
            bus=session.bus, robot=robot, screens=screens, rng=session_rng, child_rng=child_rng, options=options
        )
        runner = options.program.build_runner(parts)
        if options.on_start is not None:
            options.on_start(parts, runner)
        _start_listeners(session, parts, runner, backend, screen_backend)
        if session.panels is not None and options.wizard == "web":
            await session.panels.wait_for_wizard()
        outcome = await runner.run()
    except asyncio.CancelledError:
        outcome = "interrupted"
        if main_task is not None:
            main_task.uncancel()
    except KeyboardInterrupt:  # Ctrl-C or SIGTERM where no asyncio handler is installed (virtual clock)
        outcome = "interrupted"
        raise
    except UserError:
        outcome = "refused"
        raise
    except Exception as exc:  # a bug, not a user mistake: log it, stop safely, report
        outcome = "error"
        session.bus.publish(SESSION, {"kind": "error", "reason": f"{type(exc).__name__}: {exc}"})
        _write_crash_report(session, exc)
    finally:
        try:
            await _safe_stop(robot, screens, session)
            session.bus.publish(SESSION, {"kind": "end", "outcome": outcome})
            session.done.set()
            await session.cancel_tasks()
            restore()
            if session.rerun is not None:
                await _off_the_loop(session, session.rerun.close)
        finally:  # whatever failed above (even the terminal gone), the log is closed and readable
            if session.recorder is not None:
                session.recorder.close()
    return SessionResult(
        session.session_id,
        outcome,
        session.recorder.path if session.recorder else None,
        session.facts,
        session.seed,
        session_s=loop.time() - started,
    )


async def _off_the_loop(session: _Session, work: Callable[[], T], abandoned: Callable[[T], object] | None = None) -> T:
    """Blocking work (the rerun view's start and close wait for its process) in a thread on the
    real clock, so the robot link's heartbeat keeps beating meanwhile (the fake robot's watchdog
    fired on clean exits otherwise); inline on the virtual clock, which has no link to keep alive.
    If the session is cancelled meanwhile, the work is let finish and `abandoned` gets its result."""
    if session.clock.virtual:
        return work()
    future = asyncio.ensure_future(asyncio.to_thread(work))
    try:
        return await asyncio.shield(future)
    except asyncio.CancelledError:
        await asyncio.wait({future})
        if abandoned is not None and not future.cancelled() and future.exception() is None:
            with contextlib.suppress(Exception):
                await asyncio.to_thread(abandoned, future.result())
        raise


def _start_listeners(
    session: _Session, parts: SessionParts, runner: Runner, backend: RobotBackend, screen_backend: ScreenBackend
) -> None:
    """Background tasks the session owns: robot and screen events, and the wizard."""
    options = session.options
    session.pause = runner.request_pause
    session.spawn(_follow_robot(parts.robot, runner), "robot-link follower")
    session.spawn(_follow_screens(screen_backend, session), "screen-event follower")
    if session.panels is not None:
        session.panels.attach(runner)
    if options.wizard == "simulated":
        runner.attach_simulated_wizard(parts)
    if options.wizard in ("simulated", "web"):  # no console on the terminal: a line per notable event
        if options.console:
            session.bus.subscribe(LineConsole())
    else:
        from runtime.session.keyboard import KeyboardWizard, run_keyboard

        keyboard = KeyboardWizard(session.status, runner.wizard_input, options.program.title, keymap=runner.keymap)
        session.spawn(run_keyboard(keyboard, session.done), "wizard console")


async def _safe_stop(robot: Robot, screens: Screens, session: _Session) -> None:
    """Robot still and silent, screens black — on every exit path, never raising."""
    with contextlib.suppress(Exception, asyncio.CancelledError):
        async with asyncio.timeout(SAFE_STOP_TIMEOUT_S):
            await robot.stop()
    with contextlib.suppress(Exception, asyncio.CancelledError):
        async with asyncio.timeout(SAFE_STOP_TIMEOUT_S):
            await screens.both("black")
    with contextlib.suppress(Exception, asyncio.CancelledError):
        async with asyncio.timeout(BLACK_REPORT_WAIT_S):
            await _black_reported(screens, session)


async def _black_reported(screens: Screens, session: _Session) -> None:
    """Wait for connected pages to report the final black, so the log records what the child saw."""
    from runtime.screens.port import SCREEN_NAMES

    if screens.backend.name == "fake":
        return
    waiting = {s for s in SCREEN_NAMES if screens.backend.connected(s)}
    while waiting:
        event = await session.bus.wait_for(lambda e: e.topic == SCREEN_EVENT and e.data.get("kind") == "black_shown")
        waiting.discard(event.data.get("screen"))


def _install_signal_handlers(
    loop: asyncio.AbstractEventLoop, main: asyncio.Task[object] | None, session: _Session
) -> Callable[[], None]:
    """SIGINT/SIGTERM end the session through the safe-stop path (a second signal is ignored)."""
    if main is None or session.clock.virtual:
        return lambda: None
    fired = {"n": 0}

    def on_signal(name: str) -> None:
        fired["n"] += 1
        if fired["n"] == 1:
            print(f"\nnao-session: {name}: stopping the robot safely…", file=sys.stderr, flush=True)
            session.bus.publish(SESSION, {"kind": "warning", "reason": f"{name} received"})
            main.cancel()

    installed: list[signal.Signals] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, on_signal, sig.name)
            installed.append(sig)

    def restore() -> None:
        for sig in installed:
            loop.remove_signal_handler(sig)

    return restore


def _write_crash_report(session: _Session, exc: BaseException) -> None:
    text = "".join(traceback.format_exception(exc))
    privacy = PrivacyFilter(session.options.child_name, keep_name=session.options.log_child_name)
    path = session.options.log_dir / f"{session.session_id}.crash.txt"
    report = privacy.apply(text).encode("utf-8")
    try:
        make_private_folder(path.parent)
        with open_private(path) as out:  # a traceback can quote what was said to the child: 0600
            out.write(report)
    except OSError:  # the log folder went away: keep the report anyway
        path = Path(tempfile.gettempdir()) / path.name
        with contextlib.suppress(OSError), open_private(path) as out:
            out.write(report)
    with contextlib.suppress(OSError):  # the terminal may be gone (a closed pipe): the report is in the file
        print(
            f"nao-session: internal error ({type(exc).__name__}); the robot was stopped safely; details in {path}",
            file=sys.stderr,
        )
