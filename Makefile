# README command 1: `make demo` (the localizer on the bundled demo, end to end).
# README command 2: `make test` (the test suite; .ci/run calls exactly this).
SHELL := /bin/bash
ENV := source scripts/env.sh &&

.PHONY: setup demo test
setup:
	@bash scripts/setup.sh

demo: setup
	@$(ENV) gabl demo

test: setup
	@$(ENV) python -m pytest -q tests
