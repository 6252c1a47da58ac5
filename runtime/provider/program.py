"""A storytelling scenario as the session runs it: the `Program` contract of `runtime.session`.

`load_storytelling(path, raw)` reads the file (`runtime.provider.scenario`), checks the planning
parameters mode 'optimal' would use, and returns a `StorytellingProgram`, which builds the
`StorytellingRunner` for each session.
"""

from __future__ import annotations

from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

from runtime.core.errors import UserError
from runtime.core.events import TASKS
from runtime.core.validation import file_at
from runtime.provider.modes import LEVELS
from runtime.provider.scenario import LoadedScenario, Scenario, read_storytelling
from runtime.robots.vocabulary import FALLBACK_VOCABULARY
from runtime.screens.spec import ScreenSetup

if TYPE_CHECKING:
    from behaviours.action_scales import ActionScale
    from runtime.core.security import CurveKeys
    from runtime.planning.belief import AdaptivePlanner
    from runtime.provider.modes import OptimalPlanner
    from runtime.provider.runner import StorytellingRunner
    from runtime.robots.spec import RobotSpec
    from runtime.session.contracts import KindOptions, SessionParts

DEFAULT_CHILD_NAME = "friend"  # what the robot calls a child whose name was not given
PLANNED_TASKS = TASKS


class StorytellingProgram(LoadedScenario):
    """The loaded scenario, plus what a session of it needs: the runner, the planner, the keys."""

    def with_scenario(self, scenario: Scenario) -> StorytellingProgram:
        """The same file and story with other settings (`simulate --modes/--params`), checked."""
        program = StorytellingProgram(scenario, self.path, self.story)
        check_params(program)
        return program

    def build_runner(self, parts: SessionParts) -> StorytellingRunner:
        from runtime.provider.runner import StorytellingRunner  # the runner's behaviours only when a session runs

        options = parts.options
        return StorytellingRunner(
            scenario=self,
            bus=parts.bus,
            robot=parts.robot,
            screens=parts.screens,
            scales=self._action_scales,
            rng=parts.rng,
            participant=options.participant,
            child_name=options.child_name or DEFAULT_CHILD_NAME,
            optimal=self.optimal_planner,
            learner=self.adaptive_planner.session() if self.adaptive_planner is not None else None,
        )

    def prepare_sessions(self) -> None:
        """Build now what every session of this program reads and keeps (the runner's code, the
        action scales, the screens' media, the planners): `simulate` calls it before it forks its
        workers, which then share all of it instead of each building it at its first session."""
        import runtime.provider.runner  # noqa: F401 - what `build_runner` imports

        self._action_scales  # noqa: B018 - cached_property
        self.screen_setup()
        self.adaptive_planner  # noqa: B018 - cached_property
        self.optimal_planner  # noqa: B018 - cached_property

    def vocabulary(self) -> list[str]:
        """The wizard, not the robot, hears the child: the recogniser gets table 5.1's phrases."""
        return list(FALLBACK_VOCABULARY)

    def screen_setup(self) -> ScreenSetup:
        screens = self.scenario.screens
        return ScreenSetup(self.story.screen_media(), brightness=screens.brightness, jatt_sound=screens.jatt_sound)

    def curve_keys(self) -> CurveKeys | None:
        relative = self.scenario.security.curve_keys
        if not relative:
            return None
        from runtime.core.security import CurveKeys

        return CurveKeys.load(self.path.parent / relative, file=self.path, where="security.curve_keys")

    def describe_lines(self) -> list[str]:
        cfg = self.scenario
        return [
            f"{self.path}: ok — {cfg.session.title}",
            f"  story: {self.story.path} ({len(self.story.story.parts)} parts, all media present)",
            f"  assessment: {cfg.assessment.parts} parts; main: {cfg.main.parts} parts, modes {cfg.main.modes}",
            f"  timeout {cfg.timing.trial_timeout_s} s, horizon {cfg.timing.horizon}",
        ]

    def coder_grace_s(self) -> float:
        return self.scenario.timing.coder_grace_s

    def check(self, options: KindOptions, robot: RobotSpec) -> None:
        if options.profile or options.perception_script:
            raise UserError(
                'only receiver scenarios (kind = "receiver") take this option',
                where="--profile" if options.profile else "--perception-script",
            )

    # Both are made once per loaded scenario and shared by its sessions (`simulate` runs many):
    # the scales are read-only data, and the planner's answers depend only on its arguments.
    @cached_property
    def _action_scales(self) -> dict[str, ActionScale]:
        from behaviours.action_scales import load_action_scales

        return load_action_scales()

    @cached_property
    def optimal_planner(self) -> OptimalPlanner | None:
        """OAssistMe's plans for mode 'optimal' (None when the scenario does not use it), cached."""
        main = self.scenario.main
        if "optimal" not in main.modes:
            return None
        from runtime.planning import oassistme as planning

        params = planning.load_params(self.resolve(main.params) if main.params else None)
        reward = main.reward if main.reward is not None else params.reward
        plans: dict[tuple[str, int, int], tuple[int, ...]] = {}  # planning costs 0.5-2 ms a call

        def plan(task: str, profile: int, horizon: int) -> list[int]:
            key = (task, profile, horizon)
            if key not in plans:
                plans[key] = tuple(planning.plan(params.task(task), profile, horizon, reward).sequence)
            return list(plans[key])

        return plan

    @cached_property
    def adaptive_planner(self) -> AdaptivePlanner | None:
        """The prior grids mode 'adaptive' learns on (None when the scenario does not use it); each
        session gets its own posteriors from it."""
        main = self.scenario.main
        if "adaptive" not in main.modes:
            return None
        from runtime.planning import oassistme as planning
        from runtime.planning.belief import AdaptivePlanner

        params = planning.load_params(self.resolve(main.params) if main.params else None)
        reward = main.reward if main.reward is not None else params.reward
        return AdaptivePlanner(params, PLANNED_TASKS, reward)


def load_storytelling(path: Path, raw: dict[str, Any]) -> StorytellingProgram:
    scenario, story = read_storytelling(path, raw)
    program = StorytellingProgram(scenario, path, story)
    check_params(program)
    return program


def check_params(program: StorytellingProgram) -> None:
    """`[main] params` is loaded exactly as a session loads it and planned with as a session plans
    (mode 'optimal': every task at every profile; mode 'adaptive': every task's first plan), so
    `validate` catches what `run` would only find at the first task in a planned mode."""
    main = program.scenario.main
    relative = main.params
    if relative is None:
        return
    params_path = file_at(program.path.parent, relative)
    if params_path is None:
        raise UserError(f"parameter file not found: {relative}", file=program.path, where="main.params")
    import numpy as np

    try:
        with np.errstate(over="raise", invalid="raise", divide="raise"):  # weights too extreme to plan with
            _plan_as_sessions_do(program, params_path)
    except (ValueError, FloatingPointError) as exc:  # a probability of 0, or numbers past float's range
        raise UserError(f"cannot plan with these weights: {exc}", file=params_path) from None
    except UserError as exc:
        if exc.file is not None:
            raise
        raise UserError(
            f"{exc.problem} (modes 'optimal' and 'adaptive' plan {' and '.join(PLANNED_TASKS)} with the 'basic' model)",
            file=params_path,
        ) from None


def _plan_as_sessions_do(program: StorytellingProgram, params_path: Path) -> None:
    """Mode 'optimal': every task at every profile; mode 'adaptive': every level with some chance
    on the prior over the profile, and every task's first plan."""
    from runtime.planning import oassistme as planning

    adaptive = program.adaptive_planner  # builds the grids: refuses a file mode 'adaptive' cannot learn on
    planner = program.optimal_planner  # (cached: the plans made here are the sessions' own)
    if planner is None and adaptive is None:  # no mode plans, but the file named must still be right
        planning.load_params(params_path)
        return
    if adaptive is not None:
        adaptive.check()
    horizon = program.scenario.timing.horizon
    for task in PLANNED_TASKS:
        if planner is not None:
            for profile in range(1, LEVELS + 1):
                planner(task, profile, horizon)
        if adaptive is not None:
            adaptive.session().plan(task, horizon)
