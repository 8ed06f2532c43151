# The two commands of the README, and their parts. Every target sets itself up first.
SHELL := /bin/bash
ENV := source scripts/env.sh
PYTEST_ARGS ?=

.PHONY: demo test lint setup clean

demo: setup  ## run the end-to-end demo (results in results/demo/)
	@$(ENV) && automerge demo --out results/demo

test: lint  ## run the whole test suite: lint and type checks first (seconds), then pytest
	@$(ENV) && python -m pytest -q $(PYTEST_ARGS)

lint: setup  ## ruff and mypy (pyproject.toml), both reported; fails on any finding
	@$(ENV) && { ruff check --output-format concise; r=$$?; mypy; m=$$?; exit $$((r || m)); }

setup:  ## idempotent: Debian packages, pinned venv, colcon build
	@bash scripts/setup.sh

clean:  ## remove build outputs (the cached virtual environment stays)
	rm -rf build install log
