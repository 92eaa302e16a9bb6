# Two commands on a fresh machine (README): `make demo` and `make test`.
# Both create .venv, install the package with every extra (pinned stack: docs/protocol.md),
# check the system libraries for headless rendering, then run.
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= $(MUJOCO_GL)
export HF_HUB_OFFLINE := 1
export TRANSFORMERS_OFFLINE := 1
export TF_CPP_MIN_LOG_LEVEL := 2
PYTEST_WORKERS ?= 2

.PHONY: demo test test-slow lint format bench install sysdeps clean

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; assert sys.version_info >= (3, 11), "Python >= 3.11 is needed, found " + sys.version' 
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	@# torch through pip: it takes the CPU wheel a machine keeps on disk, where uv would download
	@# a CUDA build; then uv resolves and installs the rest in seconds (pip alone: minutes), compiled
	@# to bytecode as pip does (without it every fresh interpreter compiles jax and flax again).
	$(PY) -m pip install -q "torch==2.13.0" "uv==0.9.30"
	$(VENV)/bin/uv pip install --python $(PY) --compile-bytecode -q -e ".[all]" || $(PY) -m pip install -q -e ".[all]"
	@touch $(STAMP)

install: $(STAMP) sysdeps

# MuJoCo renders headless over EGL (OSMesa as the fallback). Install the libraries when they are
# missing and we may (root with apt-get); otherwise say exactly what to install.
sysdeps:
	@if ldconfig -p 2>/dev/null | grep -q 'libEGL.so.1' && ldconfig -p | grep -q 'libGL.so.1'; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	  echo "installing EGL/OSMesa libraries for headless rendering"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libgl1 libgles2 libosmesa6 >/dev/null; \
	else echo "headless rendering needs EGL (apt-get install libegl1 libgl1) or OSMesa (libosmesa6, then MUJOCO_GL=osmesa)"; exit 1; fi

demo: install
	$(PY) -m experiments.quickstart

# One enforced style (ruff format + ruff check) and the import layers (import-linter), settings in
# pyproject.toml; `make test` runs it first.
lint: $(STAMP)
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/ruff check .
	$(VENV)/bin/lint-imports --no-cache --no-logo

format: $(STAMP)
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

test: install lint
	$(PY) -m pytest -q -n $(PYTEST_WORKERS) --dist loadfile -p no:cacheprovider --durations=30

test-slow: install
	$(PY) -m pytest -q -m slow -p no:cacheprovider --durations=15

clean:
	rm -rf $(VENV) runs
