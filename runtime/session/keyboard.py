"""The wizard console: the hidden operator's keyboard, in the terminal (prompt_toolkit).

The keys are data (`KEYMAP`), shown on screen. Every key press becomes a wizard input handed
to the runner, which logs it on `/wizard` with whether it was accepted. Above the keys the
console shows the session status (`runtime.session.console.SessionStatus`): phase, task, mode, the
planned sequence with the current trial, the timeout countdown, the robot link and screens.
"""
from __future__ import annotations

import asyncio
import os
import signal
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from runtime.session.console import SessionStatus


@dataclass(frozen=True)
class Key:
    key: str        # prompt_toolkit key name
    label: str      # as printed on the console
    action: str     # wizard action
    help: str
    value: int | None = None


KEYMAP: tuple[Key, ...] = (
    Key("space", "SPACE", "success", "the child showed the goal behaviour"),
    Key("p", "p", "pause", "pause (robot stops; the trial restarts on resume)"),
    Key("r", "r", "resume", "resume after a pause"),
    Key("s", "s", "skip", "skip the current story part or task"),
    Key("a", "a", "abort", "abort the session (then y to confirm, n to cancel)"),
    Key("y", "y", "confirm_abort", "confirm the abort"),
    Key("n", "n", "cancel_abort", "cancel the abort"),
    Key("c", "c", "child_answered", "greeting: the child answered its name"),
    Key("o", "o", "parent_answered", "greeting: the parent answered"),
    Key("1", "1", "imitation", "imitation: satisfactory", 1),
    Key("2", "2", "imitation", "imitation: below average", 2),
    Key("3", "3", "imitation", "imitation: poor", 3),
    Key("m", "m", "mark", "annotation mark in the log"),
    Key("enter", "ENTER", "confirm", "confirm a precondition (child looks at robot / screen)"),
)

def input_record(action: str, accepted: bool, *, source: str, key: str | None = None, value: int | None = None,
                 reason: str = "", **context: Any) -> dict[str, Any]:
    """The `/wizard` message for one input: what was pressed, by whom, and whether it counted."""
    data: dict[str, Any] = {"action": action, "accepted": accepted, "source": source}
    for name, item in (("key", key), ("value", value), ("reason", reason or None)):
        if item is not None:
            data[name] = item
    data.update(context)
    return data


Submit = Callable[..., bool]  # submit(action, *, source, key, value) -> accepted


class KeyboardWizard:
    """A full-terminal console; `run()` until `stop()` is called at the end of the session."""

    def __init__(self, status: SessionStatus, submit: Submit, title: str,
                 keymap: tuple[Key, ...] | None = None) -> None:
        from prompt_toolkit.application import Application
        from prompt_toolkit.key_binding import KeyBindings
        from prompt_toolkit.layout import HSplit, Layout, Window
        from prompt_toolkit.layout.controls import FormattedTextControl

        self._status = status
        self._submit = submit
        self._title = title
        self._keymap = keymap or KEYMAP  # a scenario kind may bring its own keys (receiver tasks)
        bindings = KeyBindings()
        for key in self._keymap:
            bindings.add(key.key)(self._handler(key))
        # The terminal is in raw mode, so Ctrl-C arrives as a key: make it the same immediate safe
        # stop as a SIGINT from outside (robot still and silent, screens black, exit 130).
        bindings.add("c-c")(lambda event: os.kill(os.getpid(), signal.SIGINT))
        body = Window(FormattedTextControl(self._render), wrap_lines=True)
        self.app: Application[Any] = Application(layout=Layout(HSplit([body])), key_bindings=bindings,
                                                 full_screen=False, refresh_interval=0.1)

    def _handler(self, key: Key) -> Callable[[Any], None]:
        def handle(event: Any) -> None:
            self._submit(key.action, source="keyboard", key=key.label, value=key.value)
        return handle

    def _render(self) -> str:
        keys = "  ".join(f"{k.label}={k.action if k.value is None else f'{k.action} {k.value}'}" for k in self._keymap)
        lines = [f"nao-session wizard — {self._title}", *self._status.lines(), "", keys]
        return "\n".join(lines)

    async def run(self) -> None:
        # SIGINT stays with the session (its safe-stop handler), not prompt_toolkit.
        await self.app.run_async(handle_sigint=False)

    def stop(self) -> None:
        if self.app.is_running:
            self.app.exit()


async def run_keyboard(wizard: KeyboardWizard, done: asyncio.Event) -> None:
    """Run the console until the session is done."""
    console = asyncio.create_task(wizard.run())
    await done.wait()
    wizard.stop()
    await asyncio.wait({console}, timeout=1.0)
