# Two entry points for a fresh machine: `make run` (the main job) and `make test`.
# Both create .venv on first use; torch is pinned to the CPU build that lies on this machine's disk.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: run test lint bench clean

$(STAMP): pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "torch==2.13.0"
	$(PY) -m pip install -q -e ".[dev]"
	# the editable install's own sources, byte-compiled once: every process of a flight then starts without
	# compiling them (also where PYTHONDONTWRITEBYTECODE is set; a stale file is ignored by Python)
	$(PY) -m compileall -q sr_mav sim companion
	touch $(STAMP)

run: $(STAMP)
	$(VENV)/bin/sr-mav fly --governor baseline --seed 0

test: $(STAMP)
	$(PY) -m pytest

lint: $(STAMP)
	$(VENV)/bin/ruff check sr_mav sim companion tests bench docs/examples

bench: $(STAMP)
	$(PY) bench/bench_sr_cycle.py

clean:
	rm -rf $(VENV) build *.egg-info
