"""Counterbalancing (thesis §2.3.3), reproducible from the session's seeded generator.

* Assessment: the JATT screen alternates between instances; the first screen is
  counterbalanced across participants.
* Main phase: screens in random order with equal left/right counts (the extra one, for an odd
  count, drawn at random) and never more than `max_run` instances in a row on the same screen.
* The first mode of the main phase's alternation is counterbalanced across participants.

The two counterbalanced factors are *crossed* (`docs/design.md` has the table): participants
1-4 get the four combinations of (first screen, first mode), and so on every four; any two
consecutive participants (1-2, 3-4, …) also balance each factor on its own:

    participant  1       2        3        4        5 …
    first screen left    right    left     right    (as 1 …)
    first mode   modes[0] modes[1] modes[1] modes[0]
"""

from __future__ import annotations

import itertools

import numpy as np

SCREENS = ("left", "right")


def _cell(participant: int) -> int:
    """The participant's place in the block of four (0-3)."""
    return (participant - 1) % 4


def first_screen(participant: int) -> str:
    return SCREENS[_cell(participant) % 2]


def first_mode_index(participant: int, n_modes: int) -> int:
    """Which listed mode starts the main phase: 0, 1, 1, 0 for participants 1-4 (crossed with the
    screen). With one mode there is nothing to counterbalance; with more than two, the first two
    take turns starting as with two."""
    if n_modes == 1:
        return 0
    cell = _cell(participant)
    return (cell % 2) ^ (cell // 2)


def assessment_screens(count: int, first: str) -> list[str]:
    start = SCREENS.index(first)
    return [SCREENS[(start + i) % 2] for i in range(count)]


def _longest_run(seq: list[str]) -> int:
    return max((len(list(group)) for _, group in itertools.groupby(seq)), default=0)


def main_screens(count: int, rng: np.random.Generator, max_run: int = 2) -> list[str]:
    """A random balanced sequence with no run longer than `max_run` (uniform over valid ones)."""
    if count == 0:
        return []
    lefts = count // 2 + (int(rng.integers(0, 2)) if count % 2 else 0)
    base = ["left"] * lefts + ["right"] * (count - lefts)
    for _ in range(10_000):
        order = [base[i] for i in rng.permutation(count)]
        if _longest_run(order) <= max_run:
            return order
    raise ValueError(f"cannot place {count} instances with at most {max_run} in a row on one screen")


def mode_order(modes: list[str], count: int, participant: int, first_mode: str) -> list[str]:
    """The mode of each main-phase part: the listed modes alternate, starting as counterbalanced."""
    if first_mode == "counterbalanced":
        start = first_mode_index(participant, len(modes))
    else:
        start = modes.index(first_mode)
    return [modes[(start + i) % len(modes)] for i in range(count)]
