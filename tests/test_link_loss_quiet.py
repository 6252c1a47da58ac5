"""A link loss that lands in the same loop pass as a pause leaves no stray asyncio error behind
(the wizard's console once showed "Future exception was never retrieved … RobotLinkError")."""
from __future__ import annotations

import asyncio
import gc
from typing import Any

from conftest import FakeRobotProcess

from runtime.robots.fake import ZmqFakeRobot


def test_link_loss_during_a_cancelled_command_is_not_reported_as_unretrieved(fake_robot: FakeRobotProcess) -> None:
    async def scenario() -> list[dict[str, Any]]:
        loop = asyncio.get_running_loop()
        stray: list[dict[str, Any]] = []
        loop.set_exception_handler(lambda _loop, context: stray.append(context))
        robot = ZmqFakeRobot(fake_robot.address)
        await robot.connect()
        try:
            command = asyncio.ensure_future(robot.execute("say", {"text": "A long line that is still being said."}))
            while not robot._pending:          # the command is on its way to the robot
                await asyncio.sleep(0.01)
            robot._link_lost("lost")           # the heartbeat watchdog fires …
            command.cancel()                   # … in the same pass as the wizard's pause
            try:
                await command
            except (asyncio.CancelledError, Exception):
                pass
        finally:
            await robot.close()
        del command
        gc.collect()
        await asyncio.sleep(0)
        return stray

    stray = asyncio.run(scenario())
    assert [c.get("message") for c in stray] == []
