# AINS top-level make targets. Every target sets up what it needs from a fresh clone.
PYTHON   ?= python3
VENV     := .venv
PY       := $(VENV)/bin/python
STAMP    := $(VENV)/.installed

.PHONY: all setup deps mcu test bench sim fuzz clean

all: test

# Debian packages the C builds and the test tiers need (installed only when missing, only as root).
deps:
	@bash tools/install_deps.sh

# pip's own progress (Collecting ..., Downloading ..., a bar on a terminal): the first run
# downloads OpenCV, numpy, matplotlib and the test tools, a few minutes on a slow line.
$(STAMP): pyproject.toml
	@echo "setting up $(VENV): the Python packages of pyproject.toml (first run: a few minutes)"
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --progress-bar on --upgrade pip
	$(PY) -m pip install --progress-bar on -e '.[test]'
	@touch $@

setup: deps $(STAMP) mcu

mcu: deps
	$(MAKE) -C mcu all

test: setup
	$(PY) -m pytest -q

bench: setup
	$(PY) -m bench

sim: $(STAMP)
	$(MAKE) -C mcu host
	$(PY) -m tests.hil_sim run --report build/sim/report.json --plot build/sim/run.png $(if $(CONSOLE),--console $(CONSOLE))

# A fuzz campaign (docs/reliability.md): FUZZ_RUNS libFuzzer executions in FUZZ_JOBS processes (or,
# with FUZZ_RUNS=0, FUZZ_SECONDS) from the
# kept corpus, merged back into mcu/fuzz/corpus/, then the Python targets; figures in build/fuzz.json.
FUZZ_SECONDS  ?= 2400
FUZZ_RUNS     ?= 10000000
FUZZ_JOBS     ?= 2
FUZZ_EXAMPLES ?= 2000
fuzz: $(STAMP)
	$(MAKE) -C mcu fuzz
	$(PY) mcu/fuzz/campaign.py --seconds $(FUZZ_SECONDS) --runs $(FUZZ_RUNS) --jobs $(FUZZ_JOBS) \
	    --examples $(FUZZ_EXAMPLES)

clean:
	rm -rf build mcu/build
