# Two commands from a fresh clone: `make demo` and `make test`. Each creates .venv when missing and is quick after.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin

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

# Both cores, test by test (pytest-xdist); tests that share a fixture which flies a mission keep to one worker
# (xdist_group). Four workers were 20 % faster but loaded the machine to 10 runnable processes per core, and the
# realtime fault and MAVLink tests then failed.
test: $(VENV)/.installed-test
	$(BIN)/python -m pytest -q -n 2 --dist loadgroup --durations=15

# The edit loop: unit and property tests, no mission flown, no process started (under a minute).
test-fast: $(VENV)/.installed-test
	$(BIN)/python -m pytest -q -n 2 --dist loadgroup -m "not slow and not network and not browser"

lint: $(VENV)/.installed-test
	$(BIN)/ruff check .

bench: $(VENV)/.installed-test
	$(BIN)/cooplift bench sim --json runs/bench-sim.json
	$(BIN)/cooplift bench mpc --json runs/bench-mpc.json

clean:
	rm -rf $(VENV) runs
