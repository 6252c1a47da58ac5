"""The wizard console: the hidden operator's keyboard, in the terminal (prompt_toolkit).

The keys are data (each runner's `keymap`), shown on screen. Every key press becomes a wizard input handed
to the runner, which logs it on `/wizard` with whether it was accepted. Above the keys the
console shows the session status (`runtime.session.console.SessionStatus`): phase, task, mode, the
planned sequence with the current trial, the timeout countdown, the robot link and screens.
"""

from __future__ import annotations

import asyncio
import os
import signal
from collections.abc import Callable
from typing import TYPE_CHECKING

from runtime.session.console import SessionStatus
from runtime.session.wizard_control import Key, Press

if TYPE_CHECKING:
    from prompt_toolkit.application import Application
    from prompt_toolkit.key_binding import KeyPressEvent


class KeyboardWizard:
    """A full-terminal console; `run()` until `stop()` is called at the end of the session."""

    def __init__(self, status: SessionStatus, submit: Press, title: str, keymap: tuple[Key, ...]) -> None:
        from prompt_toolkit.application import Application
        from prompt_toolkit.key_binding import KeyBindings
        from prompt_toolkit.layout import HSplit, Layout, Window
        from prompt_toolkit.layout.controls import FormattedTextControl

        self._status = status
        self._submit = submit
        self._title = title
        self._keymap = keymap  # each scenario kind brings its own keys (its runner's `keymap`)
        bindings = KeyBindings()
        for key in self._keymap:
            bindings.add(key.key)(self._handler(key))
        # The terminal is in raw mode, so Ctrl-C arrives as a key: make it the same immediate safe
        # stop as a SIGINT from outside (robot still and silent, screens black, exit 130).
        bindings.add("c-c")(lambda event: os.kill(os.getpid(), signal.SIGINT))
        body = Window(FormattedTextControl(self._render), wrap_lines=True)
        self.app: Application[None] = Application(
            layout=Layout(HSplit([body])), key_bindings=bindings, full_screen=False, refresh_interval=0.1
        )

    def _handler(self, key: Key) -> Callable[[KeyPressEvent], None]:
        def handle(event: KeyPressEvent) -> None:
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
