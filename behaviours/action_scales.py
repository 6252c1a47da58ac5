"""The provider tasks' action scales (table 2.1), read from action_scales.toml.

`ActionScale.perform(level, ctx)` executes one action on the robot and screens and returns
when it has finished executing (the moment the trial's timeout starts).
"""

from __future__ import annotations

import functools
import tomllib
from collections.abc import Coroutine
from dataclasses import dataclass
from importlib import resources
from typing import Any

from runtime.core.concurrency import run_together
from runtime.robots.port import Robot
from runtime.screens.port import Screens


@dataclass(frozen=True)
class ActionLevel:
    level: int
    gaze: str | None = None
    say: str | None = None
    point: str | None = None
    video: str | None = None
    still: bool = False
    lights: str | None = None
    wave: bool = False


@dataclass
class ActionContext:
    """What an action needs to know about the task instance it belongs to."""

    robot: Robot
    screens: Screens
    target_screen: str  # "left" | "right"
    child_name: str
    clip: str  # the part's clip, for the video elements
    still: str | None = None  # the part's still (the clip's first frame), for the `still` element
    clip_loops: bool = False
    speech_options: dict[str, Any] | None = None

    def place(self, where: str) -> str:
        return f"screen_{self.target_screen}" if where == "target_screen" else where


@dataclass(frozen=True)
class ActionScale:
    task: str
    goal: str
    levels: dict[int, ActionLevel]

    @functools.cached_property
    def top(self) -> int:
        return max(self.levels)

    async def perform(self, level: int, ctx: ActionContext) -> None:
        spec = self.levels[min(level, self.top)]
        if spec.still:
            await _show_still(ctx)
        if spec.gaze:
            await ctx.robot.look_at(ctx.place(spec.gaze))
        together: list[Coroutine[Any, Any, Any]] = []
        if spec.say:
            together.append(ctx.robot.say(spec.say.format(name=ctx.child_name), **(ctx.speech_options or {})))
        if spec.point:
            together.append(ctx.robot.point(ctx.place(spec.point), arm=_arm_towards(ctx.target_screen)))
        if spec.video:
            together.append(
                ctx.screens.clip(
                    ctx.target_screen,
                    ctx.clip,
                    muted=spec.video == "muted",
                    loop=ctx.clip_loops,
                    sound="localised" if spec.video == "localised_sound" else "none",
                )
            )
        if spec.lights:
            together.append(ctx.robot.leds(spec.lights, color="white", duration_s=1.0))
        if spec.wave:
            together.append(ctx.robot.wave("right"))
        await run_together(together)


async def _show_still(ctx: ActionContext) -> None:
    """Table 2.1, levels 1-2: a static picture on both screens. The other screen already shows the
    part's still (a clip only ever plays on the target screen); the target screen may still play
    the clip an earlier, higher level of the instance started: the still replaces (stops) it."""
    if ctx.still is None:
        return
    showing = ctx.screens.showing[ctx.target_screen]
    if showing.get("op") != "image" or showing.get("media") != ctx.still:
        await ctx.screens.image(ctx.target_screen, ctx.still)


def _arm_towards(screen: str) -> str:
    # Screens are named from the robot's point of view (calibration: screen_left has yaw > 0),
    # so the robot points at the left screen with its left arm.
    return "left" if screen == "left" else "right"


def load_action_scales() -> dict[str, ActionScale]:
    data = tomllib.loads(resources.files("behaviours").joinpath("action_scales.toml").read_text("utf-8"))
    scales: dict[str, ActionScale] = {}
    for task, spec in data.items():
        levels = {int(k): ActionLevel(level=int(k), **v) for k, v in spec["levels"].items()}
        scales[task] = ActionScale(task=task, goal=spec["goal"], levels=levels)
    return scales
