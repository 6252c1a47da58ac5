# nao-session: `make demo` and `make test` bootstrap their own virtual environment.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test check bench venv clean media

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

clean:
	rm -rf $(VENV) build *.egg-info
