# Two entry points on a fresh machine (see README): `make run` and `make test`.
# Both create .venv and install the package with its test extras from pyproject.toml first.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run sim test stress-test lint bench clean vendor-uplot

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

# The dashboard's chart library, vendored so that `pip install` needs no Node: uPlot (MIT) from
# the npm registry, pinned by version and by the tarball's sha256. `make vendor-uplot` fetches it
# again (needs npm) and copies its built files and licence into the package's static assets.
UPLOT_VERSION := 1.6.32
UPLOT_SHA256 := 4b8a8191e425658e3ea8c8c1314b0fc679c861ee3a1af2b20c7b16ba50b5133d
UPLOT_DIR := ecp_rt/service/static/vendor

vendor-uplot:
	rm -rf build/uplot && mkdir -p build/uplot
	cd build/uplot && npm pack --silent uplot@$(UPLOT_VERSION)
	echo "$(UPLOT_SHA256)  build/uplot/uplot-$(UPLOT_VERSION).tgz" | sha256sum -c -
	tar -xzf build/uplot/uplot-$(UPLOT_VERSION).tgz -C build/uplot
	cp build/uplot/package/dist/uPlot.iife.min.js build/uplot/package/dist/uPlot.min.css $(UPLOT_DIR)/
	cp build/uplot/package/LICENSE $(UPLOT_DIR)/uPlot.LICENSE

clean:
	rm -rf $(VENV) build *.egg-info
	$(MAKE) -C firmware_bridge clean
