# Two entry points for people: `make demo` and `make test`. Each installs what it needs first.
# `make test-fast` is the edit-run loop: ruff and the tests that start no server and run no simulation.
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: install system-deps browser test test-fast lint typecheck demo container-test clean

system-deps:
	@# open3d-cpu needs libusb at import time; the Debian package is the only system dependency.
	@if ! ldconfig -p | grep -q libusb-1.0.so.0; then \
		apt-get update -qq && apt-get install -y -qq libusb-1.0-0; fi

$(STAMP): pyproject.toml clients/pyproject.toml | system-deps
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]' -e ./clients
	touch $(STAMP)

install: system-deps $(STAMP)

# Headless Chromium for the viewer page's test (Debian's package); only the full suite needs it.
browser:
	@if ! command -v chromium >/dev/null; then \
		apt-get update -qq && apt-get install -y -qq chromium; fi

lint: install
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

typecheck: install
	$(VENV)/bin/mypy slprnet service model_export clients/slprnet_client

# The whole suite (CI's command) on both cores (pytest-xdist; a test file stays on one worker, so its
# module fixtures are built once), with the 25 slowest tests listed at the end.
test: install browser lint typecheck
	$(VENV)/bin/python -m pytest -q -ra -n 2 --dist loadfile --durations=25

# The tiers are markers (pyproject.toml, tests/conftest.py): no server, no pybullet, nothing slow.
test-fast: install lint
	$(VENV)/bin/python -m pytest -q -ra -n 2 --dist loadfile -m "not server and not sim and not slow" --durations=10

demo: install
	$(VENV)/bin/slprnet demo

container-test: install
	bash docker/container_test.sh

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
