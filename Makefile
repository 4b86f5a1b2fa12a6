# The two commands of a fresh machine: `make run` (set up, start on the synthetic rig) and
# `make test` (set up, run the whole suite). Everything installs into .venv from pyproject.toml;
# the tests also need Debian's chromium (the live view's end-to-end test), installed when missing.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

$(BIN)/armcapd: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q -U pip setuptools wheel
	$(BIN)/pip install -q -e '.[test,lsl]'
	touch $@

setup: $(BIN)/armcapd

run: setup
	$(BIN)/armcapd run

chromium:
	command -v chromium >/dev/null || (apt-get update -q && apt-get install -y -q chromium)

test: setup chromium
	$(BIN)/python -m pytest -q

bench: setup
	$(BIN)/pip install -q -e '.[bench]'
	for s in scripts/bench_*.py; do $(BIN)/python $$s || exit 1; done

.PHONY: setup run test bench chromium
