# Two entry points for a fresh machine: `make run` (the main job) and `make test`.
# Both create the virtual environment on first use and install what they need.
PYTHON ?= python3.11
VENV   ?= .venv
BIN     = $(VENV)/bin

.PHONY: run sim test test-fast bench clean

$(VENV)/.installed: pyproject.toml
	@command -v $(PYTHON) >/dev/null || { echo "moddec needs Python 3.11 ($(PYTHON) not found; set PYTHON=...)"; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	@touch $@

run: $(VENV)/.installed  ## the distributed trainer on this host: router, learner, watchdog with 2 actors, recorder
	$(BIN)/moddec train --actors 2

sim: $(VENV)/.installed  ## every scenario driven by the rule-based modular stack: GIFs, path plots, metrics in outputs/sim
	$(BIN)/moddec sim --scenario all --fps 5 --out outputs/sim

test: $(VENV)/.installed  ## static checks (undefined names, redefinitions, syntax), then the test suite
	$(BIN)/ruff check --select F,E9 common actor learner moddec tests
	$(BIN)/python -m pytest

test-fast: $(VENV)/.installed  ## day-to-day: the same checks without the tests marked slow (a few minutes)
	$(BIN)/ruff check --select F,E9 common actor learner moddec tests
	$(BIN)/python -m pytest -m "not slow"

bench: $(VENV)/.installed
	$(BIN)/moddec bench sim

clean:
	rm -rf outputs .pytest_cache
