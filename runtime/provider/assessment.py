"""Child profile assessment (thesis §2.1.4, eq. 2.1).

For each task, every assessment instance gives one sample: the level of its first success, or
`NO_SUCCESS` (5) when none of the four levels succeeded. The feature (RJA from JATT, RNA from
NAME) is the rounded mean of the samples; when the mean lies exactly halfway between two levels
the first sample (the one most affected by novelty) is dropped and the rest averaged.

A tie that *remains* after dropping the first sample cannot happen with whole-number samples:
with n samples the mean can only end in .5 when n is even, and then n − 1 is odd. It can only
arise with fewer than two samples left, which the rule never produces. Should non-integer
samples ever be passed, a remaining tie rounds *up*, towards the more explicit level: in
Therapy mode that errs on the side of prompts the child is known to answer.
"""

from __future__ import annotations

import math
from collections.abc import Sequence


def round_half_up(x: float) -> int:
    return math.floor(x + 0.5)


def _is_half(x: float) -> bool:
    return math.isclose(x - math.floor(x), 0.5, abs_tol=1e-9)


def estimate_feature(samples: Sequence[float]) -> int | None:
    """Eq. 2.1; None when there are no samples (assessment skipped or aborted)."""
    if not samples:
        return None
    mean = sum(samples) / len(samples)
    if _is_half(mean) and len(samples) > 1:
        mean = sum(samples[1:]) / (len(samples) - 1)
    return round_half_up(mean)
