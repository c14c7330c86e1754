# Everything a fresh machine needs: `make run` (the main job on the bundled default) and `make test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
# torch is pinned: 2.13.0 is the CPU build on this disk; an unpinned torch pulls a multi-GB CUDA build.
TORCH ?= torch==2.13.0
EXTRAS ?= dev,metaworld,libero,train,plots,ray,video
export MUJOCO_GL ?= egl
# LeRobot's policies (lerobot:PATH_OR_HUB_ID) need lerobot 0.7, which needs Python 3.12: a second env beside .venv.
# Its torch (2.14.1, a CUDA build for cp312, from PyPI) and lerobot pins are fixed; ~2.5 min and ~8 GB from clean.
LEROBOT_VENV ?= .venv-lerobot
LEROBOT_PYTHON ?= $(shell p=$$(pyenv prefix 3.12.1 2>/dev/null) && echo $$p/bin/python3.12 || command -v python3.12)
LEROBOT_PY := $(LEROBOT_VENV)/bin/python
LEROBOT_TORCH ?= torch==2.14.1 torchvision==0.29.1
LEROBOT_EXTRAS ?= dev,metaworld,libero,lerobot,video
LEROBOT_TESTS := tests/lerobot_adapter

.PHONY: run test test-fast bench install lerobot clean

$(VENV)/.installed: pyproject.toml Makefile
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q --disable-pip-version-check $(TORCH)
	$(PIP) install -q --disable-pip-version-check -e '.[$(EXTRAS)]'
	touch $@

install: $(VENV)/.installed

$(LEROBOT_VENV)/.installed: pyproject.toml Makefile
	test -x $(LEROBOT_PY) || $(LEROBOT_PYTHON) -m venv $(LEROBOT_VENV)
	$(LEROBOT_PY) -m pip install -q --disable-pip-version-check $(LEROBOT_TORCH) -e '.[$(LEROBOT_EXTRAS)]'
	touch $@

# Run LeRobot checkpoints with .venv-lerobot/bin/probeflow-eval run --policy lerobot:PATH_OR_HUB_ID ...
lerobot: $(LEROBOT_VENV)/.installed

# The main job: the bundled multimodal policy on its MetaWorld tasks, the paper's solver set, 10 episodes x 5
# seeds, two worker processes. Results go to runs/default; rerunning resumes (and just prints when done).
run: $(VENV)/.installed
	$(VENV)/bin/probeflow-eval run --workers 2 --out runs/default

# Lint and format check (ruff, settings in pyproject.toml), the main suite in .venv, then the LeRobot adapter's
# tests in .venv-lerobot; fails if any fails.
test: $(VENV)/.installed $(LEROBOT_VENV)/.installed
	status=0; \
	$(VENV)/bin/ruff check . && $(VENV)/bin/ruff format --check . || status=1; \
	$(PY) -m pytest -q --ignore=$(LEROBOT_TESTS) || status=1; \
	$(LEROBOT_PY) -m pytest -q $(LEROBOT_TESTS) || status=1; \
	exit $$status

# The fast loop while working: lint, then the tests that need no simulator (not marked sim, slow or system), without
# building .venv-lerobot. `make test` is the whole suite, what CI runs.
test-fast: $(VENV)/.installed
	$(VENV)/bin/ruff check . && $(VENV)/bin/ruff format --check .
	$(PY) -m pytest -q -m "not sim and not slow and not system" --ignore=$(LEROBOT_TESTS)

bench: $(VENV)/.installed
	$(PY) benchmarks/solver_overhead.py

clean:
	rm -rf $(VENV) $(LEROBOT_VENV) build *.egg-info
