# crispdrive: two commands do everything on a fresh machine.
#   make demo   -- set up .venv, install, run the main job at demo scale
#   make test   -- set up .venv, install, run the test suite
PYTHON ?= python3
VENV   ?= .venv
TORCH_SPEC ?= torch==2.13.0
PY     := $(VENV)/bin/python
PIP    := $(VENV)/bin/pip
DEMO_OUT ?= demo_out
STAMP  := $(VENV)/.stamp-install

.PHONY: demo test setup clean bench

$(PY):
	$(PYTHON) -m venv $(VENV)

# Install torch first and explicitly (the CPU wheel on disk); an unpinned torch would pull a multi-GB CUDA build.
$(STAMP): pyproject.toml | $(PY)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q "$(TORCH_SPEC)"
	$(PIP) install -q -e ".[test]"
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/crispdrive demo --out $(DEMO_OUT)

test: $(STAMP)
	$(PY) -m pytest -q -n 2 tests

bench: $(STAMP)
	$(PY) benchmarks/bench_env.py

clean:
	rm -rf $(VENV) $(DEMO_OUT) .pytest_cache
