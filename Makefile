# Everything a fresh machine needs: `make run` (the main job on the bundled default) and `make test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
# torch is pinned: 2.13.0 is the CPU build on this disk; an unpinned torch pulls a multi-GB CUDA build.
TORCH ?= torch==2.13.0
EXTRAS ?= dev,metaworld,libero,train,plots,ray
export MUJOCO_GL ?= egl

.PHONY: run test bench install clean

$(VENV)/.installed: pyproject.toml Makefile
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q --disable-pip-version-check $(TORCH)
	$(PIP) install -q --disable-pip-version-check -e '.[$(EXTRAS)]'
	touch $@

install: $(VENV)/.installed

# The main job: the bundled multimodal policy on its MetaWorld tasks, the paper's solver set, 10 episodes x 5
# seeds, two worker processes. Results go to runs/default; rerunning resumes (and just prints when done).
run: $(VENV)/.installed
	$(VENV)/bin/probeflow-eval run --workers 2 --out runs/default

test: $(VENV)/.installed
	$(PY) -m pytest -q

bench: $(VENV)/.installed
	$(PY) benchmarks/solver_overhead.py

clean:
	rm -rf $(VENV) build *.egg-info
