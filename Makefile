# The README's two commands: `make demo` and `make test`. Both run the idempotent `make setup` first.
VENV ?= .venv
PY := $(VENV)/bin/python
PYTEST_ARGS ?=

.PHONY: setup demo test bench clean-venv

setup:
	@bash scripts/setup.sh

demo: setup
	$(VENV)/bin/opa demo

test: setup
	$(PY) -m pytest $(PYTEST_ARGS)

bench: setup
	$(VENV)/bin/opa bench policy --json runs/bench/policy.json

clean-venv:
	rm -rf $(VENV) .setup-stamp
