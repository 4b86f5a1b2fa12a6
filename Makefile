# The two commands of a fresh machine: `make run` (set up, start on the synthetic rig) and
# `make test` (set up, run the whole suite). Everything installs into .venv from pyproject.toml;
# the tests also need Debian's chromium (the live view's end-to-end test), installed when missing.
# Setup ends with `armcapd warm`: numba's cache filled, so the first `armcapd run` starts at once.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

$(BIN)/armcapd: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q -U pip setuptools wheel
	$(BIN)/pip install -q -e '.[test,lsl]'
	$(BIN)/armcapd warm
	touch $@

setup: $(BIN)/armcapd

run: setup
	$(BIN)/armcapd run

chromium:
	command -v chromium >/dev/null || (apt-get update -q && apt-get install -y -q chromium)

test: setup chromium
	$(BIN)/python -m pytest -q

# every benchmark; one whose data are absent (../shared/data, not in the repo) exits 77: it is
# named as skipped and the rest go on; any other failure fails the target at the end
bench: setup
	$(BIN)/pip install -q -e '.[bench]'
	@failed=""; skipped=""; \
	for s in scripts/bench_*.py; do \
	  echo "== $$s"; $(BIN)/python $$s; rc=$$?; \
	  if [ $$rc -eq 77 ]; then skipped="$$skipped $$s"; elif [ $$rc -ne 0 ]; then failed="$$failed $$s"; fi; \
	done; \
	[ -z "$$skipped" ] || echo "skipped (their data are absent):$$skipped"; \
	[ -z "$$failed" ] || { echo "FAILED:$$failed"; exit 1; }

.PHONY: setup run test bench chromium
