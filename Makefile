# Two entry points on a fresh machine (see README): `make run` and `make test`.
# Both create .venv and install the package with its test extras from pyproject.toml first.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run sim test stress-test lint bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/ecp-rt run --backend sim --duration 10

sim: $(STAMP)
	$(BIN)/ecp-rt sim --scenario unperturbed --controller hinf --compare hinf-nominal

test: $(STAMP)
	$(MAKE) -C firmware_bridge test sanitize
	$(MAKE) -C firmware_bridge fuzz-if-available FUZZ_SECONDS=20
	$(MAKE) lint
	$(BIN)/python -m pytest

stress-test: $(STAMP)
	mkdir -p build
	bench/stress_test.sh

lint: $(STAMP)
	$(BIN)/ruff check ecp_rt hil bench tests firmware_bridge
	$(BIN)/ruff format --check ecp_rt hil bench tests firmware_bridge
	$(BIN)/mypy

bench: $(STAMP)
	$(BIN)/python bench/bench_control.py
	$(BIN)/python bench/bench_loop.py
	$(BIN)/python bench/bench_link.py
	$(MAKE) -C firmware_bridge bench

clean:
	rm -rf $(VENV) build *.egg-info
	$(MAKE) -C firmware_bridge clean
