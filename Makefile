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
SPEC_FILE := $(VENV)/.torch-spec

.PHONY: demo test setup clean bench browser FORCE

$(PY):
	$(PYTHON) -m venv $(VENV)

# The torch spec of the last install: rewritten only when TORCH_SPEC changes, so changing it reinstalls.
$(SPEC_FILE): FORCE | $(PY)
	@echo '$(TORCH_SPEC)' | cmp -s - $@ || echo '$(TORCH_SPEC)' > $@

# Install torch first and explicitly (the CPU wheel on disk); an unpinned torch would pull a multi-GB CUDA build.
$(STAMP): pyproject.toml $(SPEC_FILE) | $(PY)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q "$(TORCH_SPEC)"
	$(PIP) install -q -e ".[test]"
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/crispdrive demo --out $(DEMO_OUT)

test: $(STAMP) browser
	$(PY) -m pytest -q -n 2 tests

# Debian's Chromium, for the test that renders `crispdrive report`'s HTML headless (tests/report). Installed only when
# missing; never fatal: without apt (or without the rights to use it) that one test is skipped and the rest run.
CHROMIUM ?= /usr/bin/chromium
browser:
	@test -x $(CHROMIUM) || { \
	  if command -v apt-get >/dev/null 2>&1; then \
	    echo "make: installing Debian's chromium for the report's rendering test (apt-get install -y chromium)"; \
	    SUDO=; [ "$$(id -u)" = 0 ] || SUDO="sudo -n"; \
	    $$SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium >/dev/null 2>&1 || \
	    { $$SUDO env DEBIAN_FRONTEND=noninteractive apt-get update -q >/dev/null 2>&1 && \
	      $$SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium >/dev/null 2>&1; } || \
	    echo "make: could not install chromium; tests/report skips its browser test"; \
	  else echo "make: no apt-get here; tests/report skips its browser test"; fi; }

bench: $(STAMP)
	$(PY) benchmarks/bench_env.py

clean:
	rm -rf $(VENV) $(DEMO_OUT) .pytest_cache
