# The README's two commands: `make demo` and `make test`. Both run the idempotent `make setup` first.
VENV ?= .venv
PY := $(VENV)/bin/python
PYTEST_ARGS ?=
# pytest-xdist workers: the suite is CPU-bound and one process used one of this machine's two cores
# (0: in one process). loadfile keeps each file's module fixtures (a loaded policy, a built env) in one worker.
TEST_WORKERS ?= 2

.PHONY: setup demo test bench clean-venv

setup:
	@bash scripts/setup.sh

demo: setup
	$(VENV)/bin/opa demo

test: setup
	$(PY) -m pytest -n $(TEST_WORKERS) --dist loadfile $(PYTEST_ARGS)

bench: setup
	$(VENV)/bin/opa bench policy --json runs/bench/policy.json

clean-venv:
	rm -rf $(VENV) .setup-stamp
