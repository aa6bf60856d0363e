# cdpr-bridge: `make demo` runs the main job on simulated drives, `make test` runs the test suite.
# Both are self-sufficient on a fresh Debian machine: they create .venv and install the project.
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

.PHONY: demo test test-fast lint vcan bench clean system-deps

$(STAMP): pyproject.toml
	bash tools/bootstrap.sh $(VENV)
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/cdpr demo

# The Debian packages of the vcan tests (tools/system_deps.sh: installed as root; without root it
# prints the apt-get line, and the vcan part says it did not run, which CI=true counts as a failure).
system-deps:
	@bash tools/system_deps.sh || echo "make test: without those packages the vcan tests will not run (CI=true: a failure)"

# ruff and mypy as configured in pyproject.toml ([tool.ruff], [tool.mypy]); both come with the test extra.
# Both always run; the last line says which one failed.
lint: $(STAMP)
	@test -x $(VENV)/bin/ruff -a -x $(VENV)/bin/mypy || { echo "make lint: FAILED: ruff/mypy missing from $(VENV) (the test extra): rm $(STAMP) and run it again"; exit 1; }
	@failed=""; \
	$(VENV)/bin/ruff check --quiet --output-format concise . || failed="ruff"; \
	$(VENV)/bin/mypy || failed="$${failed:+$$failed and }mypy"; \
	if [ -n "$$failed" ]; then echo "make lint: FAILED: $$failed found the problems listed above"; exit 1; fi; \
	echo "make lint: ruff and mypy clean"

test: system-deps $(STAMP) lint
	$(PY) tools/run_tests.py

test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not vcan and not slow"

bench: $(STAMP)
	$(PY) -m tools.bench

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis .mypy_cache .ruff_cache demo.rrd demo.log
