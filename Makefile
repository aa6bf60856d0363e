# cdpr-bridge: `make demo` runs the main job on simulated drives, `make test` runs the test suite.
# Both are self-sufficient on a fresh Debian machine: they create .venv and install the project.
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

.PHONY: demo test test-fast vcan bench clean

$(STAMP): pyproject.toml
	bash tools/bootstrap.sh $(VENV)
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/cdpr demo

test: $(STAMP)
	$(PY) tools/run_tests.py

test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not vcan and not slow"

bench: $(STAMP)
	$(PY) -m tools.bench

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis demo.rrd demo.log
