# Two entry points for a fresh machine: `make run` (the main job) and `make test`.
# Both create .venv on first use; torch is pinned to the CPU build that lies on this machine's disk.
# The install says in one line what it does; pip's own output goes to .venv/install.log, printed if it fails.
# Last, the editable install's own sources are byte-compiled once: every process of a flight then starts
# without compiling them (also where PYTHONDONTWRITEBYTECODE is set; a stale file is ignored by Python).
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
INSTALL_LOG := $(VENV)/install.log

.PHONY: run test lint bench clean

$(STAMP): pyproject.toml
	@echo "installing sr-mav and its dependencies into $(VENV) (first run only, a few minutes)..."
	@echo "(pip's output goes to $(INSTALL_LOG))"
	@python3 -m venv $(VENV)
	@{ $(PY) -m pip install --upgrade pip \
	  && $(PY) -m pip install "torch==2.13.0" \
	  && $(PY) -m pip install -e ".[dev]" \
	  && $(PY) -m compileall -q sr_mav sim companion; } > $(INSTALL_LOG) 2>&1 \
	  || { cat $(INSTALL_LOG); echo "make: the install failed; pip's output is above and in $(INSTALL_LOG)" >&2; exit 1; }
	@touch $(STAMP)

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
