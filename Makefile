# nao-session: `make demo` and `make test` bootstrap their own virtual environment.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test check bench venv clean media mutate

venv: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --disable-pip-version-check -e '.[test,dev]'
	@# qi (libqi-python) has wheels only for CPython 3.10-3.12 on Linux x86_64: optional.
	$(BIN)/pip install --quiet --disable-pip-version-check -e '.[naoqi]' || echo "qi not installable here: NAOqi tests will be skipped"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/nao-session demo

# The whole suite, in parallel over the machine's cores (each test has its own ports and folders);
# the slowest tests are listed at the end.
test: $(STAMP)
	$(BIN)/python -m pytest -q -n auto --durations=15

# Lint and format (ruff), strict types (mypy), and the dependency rule of docs/architecture.md (import-linter).
check: $(STAMP)
	$(BIN)/ruff check runtime behaviours
	$(BIN)/ruff format --check runtime behaviours
	$(BIN)/mypy
	$(BIN)/lint-imports

bench: $(STAMP)
	$(BIN)/python -m benchmarks

# Mutation testing (docs/testing.md) of the modules that decide what a child experiences and what
# the data says; [tool.mutmut] in pyproject.toml names the files and the fast tests. The larger
# modules are scoped to the functions that hold the rules (trial logic, pause, stop paths, flush).
MUTATE ?= 'runtime.provider.assessment.*' 'runtime.provider.modes.*' 'runtime.provider.counterbalance.*' \
	'behaviours.action_scales.xǁActionScaleǁperform*' 'behaviours.action_scales.xǁActionContextǁplace*' \
	'behaviours.action_scales.x__arm_towards*' 'runtime.core.concurrency.*' \
	'runtime.log.writer.xǁMcapRecorderǁon_event*' 'runtime.log.writer.xǁMcapRecorderǁflush*' \
	'runtime.log.writer.xǁMcapRecorderǁtick*' 'runtime.log.writer.xǁMcapRecorderǁclose*' 'runtime.log.writer.x__ns*' \
	'runtime.provider.runner.xǁStorytellingRunnerǁ_run_trial__*' 'runtime.provider.runner.xǁStorytellingRunnerǁ_run_instance__*' \
	'runtime.provider.runner.xǁStorytellingRunnerǁ_finish_instance__*' 'runtime.provider.runner.xǁStorytellingRunnerǁ_hold_while_paused__*' \
	'runtime.provider.runner.xǁStorytellingRunnerǁrequest_pause__*' \
	'runtime.robots.port.xǁRobotǁstop__*' 'runtime.robots.port.xǁRobotǁ_restop__*' 'runtime.robots.port.xǁRobotǁ_stopped_before__*' \
	'runtime.robots.port.x_stop_outcome__*' 'runtime.robots.port.x_unconfirmed__*'

mutate: $(STAMP)
	NAO_SESSION_MUTATING=1 $(BIN)/mutmut run --max-children $${MUTATE_JOBS:-2} $(MUTATE)
	$(BIN)/python scripts/mutation_summary.py

clean:
	rm -rf $(VENV) build *.egg-info
