# Two commands from a fresh clone: `make demo` and `make test`. Each creates .venv when missing and is quick after.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
SOURCES := cooplift app agents simhost planner bridge viewer benchmarks tests

.PHONY: demo test test-fast lint bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

$(VENV)/.installed-run: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -q -e .
	touch $@

$(VENV)/.installed-test: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $@ $(VENV)/.installed-run

demo: $(VENV)/.installed-run
	$(BIN)/cooplift demo

# Four workers on two cores, test by test (pytest-xdist); tests that share a fixture which flies a mission keep to
# one worker (xdist_group). Many tests wait on a realtime clock or a wall-clock pace (MAVLink, the realtime faults),
# so two workers left the cores idle: 9:24-9:55 with -n 2, 8:27 with -n 3, 7:15-8:13 with -n 4 (342 tests, one
# afternoon); beside `stress-ng --cpu 2` -n 4 passed too (10:29). Today's figures: README, Tests.
# The sources are byte-compiled first: where PYTHONDONTWRITEBYTECODE is set (as on this machine) each of the suite's
# ~300 processes would otherwise compile them again on import (0.1 CPU-s each).
test: $(VENV)/.installed-test
	$(BIN)/python -m compileall -q -j 0 $(SOURCES)
	$(BIN)/python -m pytest -q -n 4 --dist loadgroup --durations=15

# The edit loop: unit and property tests, no mission flown, no process started (under a minute).
test-fast: $(VENV)/.installed-test
	$(BIN)/python -m compileall -q -j 0 $(SOURCES)
	$(BIN)/python -m pytest -q -n 2 --dist loadgroup -m "not slow and not network and not browser"

lint: $(VENV)/.installed-test
	$(BIN)/ruff check .

bench: $(VENV)/.installed-test
	$(BIN)/cooplift bench sim --json runs/bench-sim.json
	$(BIN)/cooplift bench mpc --json runs/bench-mpc.json

clean:
	rm -rf $(VENV) runs
