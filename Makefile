# The two README commands: `make demo` (main job) and `make test` (whole suite).
# Each one creates the virtualenv and installs what it needs on a fresh machine.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
# protos/ installs non-editable (its build generates the Python code): a changed .proto reinstalls it.
PROTOS := protos/pyproject.toml protos/setup.py protos/strm_protos/__init__.py $(sort $(wildcard protos/strm/v1/*.proto))
STAMP := $(VENV)/.installed-$(shell cat pyproject.toml clients/python/pyproject.toml $(PROTOS) | sha1sum | cut -c1-12)

.PHONY: venv demo lint test test-fast bench bench-tracker soak clean

$(STAMP): pyproject.toml clients/python/pyproject.toml $(PROTOS)
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade "pip>=24,<27"
	$(BIN)/python -m pip install -q ./protos -e ".[train,tune,dev]" -e "clients/python[video,gpx]"
	rm -f $(VENV)/.installed-* && touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/strm demo

# The static checks (pyproject.toml): ruff ([tool.ruff]; no formatter), mypy ([tool.mypy]) and the import
# contracts (lint-imports, [tool.importlinter]; tests/test_layers.py runs it too). A few seconds each once
# mypy's cache (.mypy_cache) is warm; its first run, about a minute.
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy
	$(BIN)/lint-imports --no-cache

# The static checks, then the whole suite, one test file per worker (a module's servers and fixtures are
# started once), the 25 slowest tests listed at the end.
test: lint
	scripts/test-prereqs.sh
	$(BIN)/python -m pytest -q -n auto --dist loadfile --durations=25

# The unit tests only: no Redis, no server, no other process, no simulated world (the markers:
# pyproject.toml, tests/conftest.py).
test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -n auto -m "not slow and not service and not e2e"

# Every figure of BENCHMARKS.md, measured in one run (bench/results/*.json); ~70 s on an idle 2-core VM.
bench: $(STAMP)
	$(BIN)/python bench/suite.py

# Not in `make bench` (minutes: 64 tracked sessions in-process and over gRPC): the bundle as served with its
# tracker beside the same bundle without it, and where the tracker's time goes, bench/results/tracker.json.
bench-tracker: $(STAMP)
	$(BIN)/python bench/suite.py --only tracker

# Not in CI: 10 minutes at 32 streams (RSS growth and error responses), bench/results/soak.json.
soak: $(STAMP)
	$(BIN)/python bench/soak.py

clean:
	rm -rf $(VENV) build *.egg-info protos/build protos/*.egg-info
