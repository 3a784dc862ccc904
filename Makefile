# deep_speed_ins: the two commands of the README are `make demo` and `make test`.
# Each creates .venv when missing and installs the pinned dependencies once; a second run
# installs nothing (the stamp file is newer than every requirements file and setup.py).

PYTHON3 ?= python3
VENV    ?= .venv
PY      := $(VENV)/bin/python
STAMP   := $(VENV)/.deep_speed_ins-installed
REQS    := requirements/ros.txt requirements/base.txt requirements/dev.txt
NS      := scripts/loopback_ns.sh
# The filter's kernels compiled ahead of time (deep_speed_ins/ekf/compiled.py): after any change in ekf/
# the build checks the digest of its sources (compiled.KERNEL_SOURCES) and compiles only when they
# changed; where it cannot be built (no C compiler) the kernels run JIT-compiled, with a warning, and
# the next make tries again.
KERNELS := $(VENV)/.deep_speed_ins-kernels
KERNEL_SRCS := $(wildcard deep_speed_ins/ekf/*.py)
PIP_FLAGS ?= -q --disable-pip-version-check

.PHONY: help venv test lint typecheck pytest demo bench results faults clean

help:
	@echo "make demo   - simulate a walk, run the package on it, write demo-out/"
	@echo "make test   - lint, type-check and run the whole test suite (DDS tests in a loopback-only netns)"
	@echo "make bench  - run every benchmark and write bench-out/bench.json"
	@echo "make results - leave-sequences-out evaluation on ../shared/data, regenerates docs/RESULTS.md"
	@echo "make faults - run the fault-tolerance suite (pytest -m faults), regenerates docs/FAULTS.md"

$(STAMP): $(REQS) setup.py
	@test -x $(PY) || $(PYTHON3) -m venv $(VENV)
	$(PY) -m pip install $(PIP_FLAGS) -r requirements/ros.txt -r requirements/base.txt -r requirements/dev.txt
	$(PY) -m pip install $(PIP_FLAGS) --no-deps --no-build-isolation -e .
	@touch $@

$(KERNELS): $(STAMP) $(KERNEL_SRCS)
	@if $(PY) -m deep_speed_ins.ekf.build_kernels --if-stale; then touch $@; \
	else echo "warning: the filter's kernels stay JIT-compiled (numba at run time)"; fi

venv: $(STAMP) $(KERNELS)

lint: $(STAMP)
	$(VENV)/bin/ruff check deep_speed_ins test scripts launch setup.py
	$(VENV)/bin/ruff format --check deep_speed_ins test scripts launch setup.py

typecheck: $(STAMP)
	$(VENV)/bin/mypy

pytest: $(STAMP) $(KERNELS)
	$(NS) $(PY) -m pytest -q --durations=25 test

test: lint typecheck pytest

demo: $(STAMP) $(KERNELS)
	$(NS) $(PY) -m deep_speed_ins.cli demo --out demo-out

bench: $(STAMP) $(KERNELS)
	$(NS) $(PY) -m deep_speed_ins.cli bench --out bench-out/bench.json

results: $(STAMP) $(KERNELS)
	PYTHON=$(PY) scripts/make_results.sh

# The table is rendered even when tests fail (they show as FAILED); the target then fails too.
FAULTS_DIR := build/faults
faults: $(STAMP) $(KERNELS)
	@mkdir -p $(FAULTS_DIR) && rm -f $(FAULTS_DIR)/faults.jsonl $(FAULTS_DIR)/junit.xml
	$(NS) env DEEP_SPEED_INS_FAULT_REPORT=$(CURDIR)/$(FAULTS_DIR)/faults.jsonl DEEP_SPEED_INS_LOAD_S=60 \
	  $(PY) -m pytest -q -m faults \
	  --junitxml=$(FAULTS_DIR)/junit.xml test; status=$$?; \
	$(PY) scripts/render_faults.py $(FAULTS_DIR)/faults.jsonl --junit $(FAULTS_DIR)/junit.xml \
	  --out docs/FAULTS.md --command "make faults" || status=1; exit $$status

clean:
	rm -rf build install log demo-out bench-out .mypy_cache .ruff_cache .pytest_cache
