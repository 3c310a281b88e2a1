# Two commands on a fresh machine with Python 3.11, make and Node 20 + npm (npm installs the
# Foxglove client of tests/test_foxglove.py from tests/foxglove_client/package-lock.json):
#   make demo        the main job on the embedded default (the loopback rig)
#   make test        ruff + the whole test suite (what CI runs, .ci/run)
# and, while editing:
#   make test-fast   ruff + the tests not marked slow (no daemon, no study or
#                    identification run, no wall-clock board simulator; what slow means:
#                    tests/conftest.py) with fewer fuzz examples: a check between edits in
#                    well under a minute, not a substitute for `make test` before a push
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
# the Foxglove WebSocket client of tests/test_foxglove.py (@foxglove/ws-protocol, npm)
FOXJS  := tests/foxglove_client
NPMSTAMP := $(FOXJS)/node_modules/.installed

.PHONY: venv demo test test-fast lint bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test,bench]'
	touch $(STAMP)

$(NPMSTAMP): $(FOXJS)/package.json $(FOXJS)/package-lock.json
	npm ci --prefix $(FOXJS) --no-audit --no-fund --loglevel=error
	touch $(NPMSTAMP)

venv: $(STAMP) $(NPMSTAMP)

demo: $(STAMP)
	$(BIN)/python -m shovel.daemon.cli.demo

lint: $(STAMP)
	$(BIN)/ruff check .

test: $(STAMP) $(NPMSTAMP)
	$(BIN)/ruff check .
	$(BIN)/pytest -q

test-fast: $(STAMP) $(NPMSTAMP)
	$(BIN)/ruff check .
	SHOVEL_FUZZ_EXAMPLES=40 $(BIN)/pytest -q -m "not slow"

bench: $(STAMP)
	$(BIN)/python bench/planner.py

clean:
	rm -rf $(VENV) out .pytest_cache $(FOXJS)/node_modules
