# nao-session: `make demo` and `make test` bootstrap their own virtual environment.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test bench venv clean media

venv: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --disable-pip-version-check -e '.[test]'
	@# qi (libqi-python) has wheels only for CPython 3.10-3.12 on Linux x86_64: optional.
	$(BIN)/pip install --quiet --disable-pip-version-check -e '.[naoqi]' || echo "qi not installable here: NAOqi tests will be skipped"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/nao-session demo

test: $(STAMP)
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/python -m benchmarks

clean:
	rm -rf $(VENV) build *.egg-info
