"""A receiver scenario as the session runs it: the `Program` contract of `runtime.session`.

`load_receiver(path, raw)` reads the file (`runtime.receiver.scenario`) and returns a
`ReceiverProgram`, which checks the receiver's own options (`--profile`, `--perception-script`)
and builds the `ReceiverRunner` for each session.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from runtime.core.errors import UserError
from runtime.core.validation import read_toml
from runtime.receiver.profiles import profile_spec_for, sample_profile
from runtime.receiver.scenario import LoadedReceiverScenario, read_receiver
from runtime.receiver.scripts import load_perception_script

if TYPE_CHECKING:
    from runtime.core.security import CurveKeys
    from runtime.receiver.runner import ReceiverRunner
    from runtime.robots.spec import RobotSpec
    from runtime.screens.spec import ScreenSetup
    from runtime.session.contracts import KindOptions, SessionParts


class ReceiverProgram(LoadedReceiverScenario):
    """The loaded scenario, plus what a session of it needs: its runner and its option checks."""

    def build_runner(self, parts: SessionParts) -> ReceiverRunner:
        from runtime.receiver.runner import ReceiverRunner  # the runner's behaviours only when a session runs

        return ReceiverRunner(self, parts)

    def screen_setup(self) -> ScreenSetup | None:
        return None  # the reversed tasks have no screens (thesis §5.2)

    def curve_keys(self) -> CurveKeys | None:
        return None

    def coder_grace_s(self) -> None:
        return None  # the trainee's codings are the reversed tasks' second observer (training.py)

    def check(self, options: KindOptions, robot: RobotSpec) -> None:
        """`--profile` and `--perception-script` checked before the session starts (errors exit 2)."""
        profile, script = options.profile, options.perception_script
        spec = profile_spec_for(self.scenario.profile.default, self.path.parent, profile)
        if spec.kind == "sampled":
            if spec.model is None or not spec.model.is_file():
                raise UserError(f"model file not found: {spec.model}", where="--profile")
            sample_profile(spec, seed=0)  # a dry run: a bad model or an unreachable total fails here, not mid-session
        if script is not None:
            load_perception_script(script)
            if not robot.feeds_perception_scripts:
                raise UserError(
                    "a perception script feeds the fake robot: use --robot fake or fake+tcp://HOST:PORT",
                    where="--perception-script",
                )
        if options.sim_child is not None:
            raise UserError(
                "only storytelling scenarios have a simulated child; in a receiver scenario the robot "
                "plays the child (give its profile with --profile)",
                where="--sim-child",
            )


def load_receiver(path: Path, raw: dict[str, Any] | None = None) -> ReceiverProgram:
    path = Path(path)
    loaded = read_receiver(path, read_toml(path) if raw is None else raw)
    return ReceiverProgram(loaded.scenario, loaded.path, loaded.library)
