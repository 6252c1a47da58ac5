"""Where things are around the robot, in its own frame: the calibration a scenario gives.

The screens, the child, the familiar person, the therapist, the object and the snacks, each a
direction (yaw, pitch) and a distance; the defaults follow the study's layout (thesis fig. 2.1).
Both scenario kinds carry a `Calibration`; the NAOqi backend turns it into joint angles.
"""

from __future__ import annotations

from pydantic import Field

from runtime.core.validation import Strict


class Place(Strict):
    yaw: float = Field(ge=-119.5, le=119.5, description="degrees, positive to the robot's left")
    pitch: float = Field(default=0.0, ge=-38.5, le=29.5, description="degrees, positive down")
    distance_m: float = Field(default=1.0, gt=0, le=10)


def _place(yaw: float, pitch: float, distance: float = 1.0) -> Place:
    return Place(yaw=yaw, pitch=pitch, distance_m=distance)


class Calibration(Strict):
    """Where things are in the robot's frame; defaults follow the study's layout (fig. 2.1)."""

    child: Place = _place(0, 5, 0.6)
    screen_left: Place = _place(35, 0, 1.2)
    screen_right: Place = _place(-35, 0, 1.2)
    familiar: Place = _place(55, -10, 1.5)
    therapist: Place = _place(-55, -10, 1.5)
    object: Place = _place(0, 20, 0.5)
    snack_left: Place = _place(20, 25, 0.4)
    snack_right: Place = _place(-20, 25, 0.4)
