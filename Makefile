# Two entry points: `make demo` (flies the bundled policy, no torch) and `make test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip

.PHONY: demo test lint install-fly install-dev env-demo clean

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip

# Only what flying needs: the base package plus the mock autopilot, and matplotlib for the
# demo's plot (the plot extra). No torch.
install-fly: $(PY)
	$(PIP) install --quiet -e '.[sitl,plot]'

# MAVProxy is the signing router (docs/safety.md). Its own requirements pull in vtk and
# opencv-python, which would shadow opencv-python-headless: its few real needs are in the
# `signing` extra, MAVProxy itself goes in without its dependencies.
install-dev: $(PY)
	$(PIP) install --quiet -e '.[sitl,train,dev]'
	$(PIP) install --quiet --no-deps 'MAVProxy==1.8.75'

# COURSE: a bundled course (thesis, slalom, loop); thesis is the default course of before.
COURSE ?= thesis
demo: install-fly
	$(PY) -m onboard.demo --course $(COURSE)

env-demo: install-dev
	$(VENV)/bin/kfrl-env-demo --out runs/env_demo.png

lint: install-dev
	$(VENV)/bin/ruff check .

test: install-dev
	$(VENV)/bin/ruff check .
	$(VENV)/bin/pytest -q

clean:
	rm -rf runs .pytest_cache .ruff_cache *.egg-info
