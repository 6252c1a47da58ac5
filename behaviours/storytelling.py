"""Storytelling behaviours (thesis §2.2.1): a line told with a storyteller hand gesture.

Gestures alternate randomly between the left and right hand; the breathing idle (weight shifts,
about 30 per minute) runs underneath and is switched on by the session while it tells the story.
"""

from __future__ import annotations

import numpy as np

from runtime.core.concurrency import run_together
from runtime.robots.port import Robot

STORYTELLER_GESTURES = ("explain", "open_hand", "present", "enumerate")


async def tell_line(
    robot: Robot, text: str, rng: np.random.Generator, *, speed: float = 100.0, gesture_probability: float = 0.7
) -> None:
    """Say one line, with a storyteller gesture of a randomly chosen hand most of the time."""
    jobs = [robot.say(text, speed=speed)]
    if rng.random() < gesture_probability:
        side = "left" if rng.random() < 0.5 else "right"
        name = STORYTELLER_GESTURES[int(rng.integers(0, len(STORYTELLER_GESTURES)))]
        jobs.append(robot.gesture(name, side=side))
    await run_together(jobs)
