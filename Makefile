# `make demo` and `make test` create or reuse .venv and install the project from the committed
# lock (requirements.lock, exact versions of every dependency, transitive ones included), so a
# fresh machine gets the environment the tests passed with. pyproject.toml keeps compatible
# ranges for people who `pip install radarslam` into their own environment.
#
#   make lock         re-resolve the newest versions the ranges allow into requirements.lock
#   make test-latest  the suite in .venv-latest with the newest versions the ranges allow
#                     (run before `make lock`, and whenever a dependency has a new release)
PY ?= python3
VENV := .venv
LOCK := requirements.lock
STAMP := $(VENV)/.installed-stamp
UV := $(VENV)/bin/uv
# uv bootstraps itself with pip at the version the lock names
UV_VERSION := $(shell sed -n 's/^uv==//p' $(LOCK))
LOCK_PYTHON := 3.11
LATEST := .venv-latest
SRC_DIRS := radarslam backend frontend eval datasets

.PHONY: demo test test-latest lint bench lock clean bytecode

$(UV):
	test -x $(VENV)/bin/python || $(PY) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet --disable-pip-version-check 'uv==$(UV_VERSION)'

$(STAMP): pyproject.toml $(LOCK) | $(UV)
	$(UV) pip sync --quiet --compile-bytecode --python $(VENV)/bin/python $(LOCK)
	$(UV) pip install --quiet --python $(VENV)/bin/python --no-deps -e .
	touch $(STAMP)

# The project's own bytecode, refreshed where a source file changed: with PYTHONDONTWRITEBYTECODE
# set (as on some machines) Python would otherwise compile every module again in every process.
bytecode: $(STAMP)
	$(VENV)/bin/python -m compileall -q $(SRC_DIRS)

demo: bytecode
	$(VENV)/bin/radarslam demo

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

test: bytecode lint
	$(VENV)/bin/pytest -q tests

test-latest: | $(UV)
	test -x $(LATEST)/bin/python || $(PY) -m venv $(LATEST)
	$(UV) pip install --quiet --python $(LATEST)/bin/python --refresh --upgrade -e '.[dev]'
	$(UV) pip list --python $(LATEST)/bin/python | grep -i -E '^(numpy|scipy|gtsam|kiss-icp|finufft|open3d-cpu) '
	$(LATEST)/bin/pytest -q tests

lock: | $(UV)
	$(UV) pip compile --quiet --upgrade --python-version $(LOCK_PYTHON) --extra dev pyproject.toml -o $(LOCK)

bench: bytecode
	$(VENV)/bin/python bench/run.py

clean:
	rm -rf $(VENV) $(LATEST) build *.egg-info
