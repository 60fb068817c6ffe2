# tsgm: the whole set-up is `make demo` (main job) and `make test` (tests).
# Both work on a fresh Debian/Ubuntu machine as root from a clean clone: they create .venv,
# install the EGL + Mesa libraries MuJoCo's CPU rendering needs, a C compiler (the native
# graph step) and the package.
SHELL := /bin/bash
.SHELLFLAGS := -eo pipefail -c
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.tsgm-installed
# EGL + Mesa for MuJoCo's CPU rendering; a C compiler for the native graph step (tsgm/memory/native)
APT_PACKAGES := libegl1 libopengl0 libgl1-mesa-dri gcc libc6-dev
# torch/torchvision pinned to the builds that lie on this project's machines (see README)
TORCH_PINS := torch==2.14.1 torchvision==0.29.1
export MUJOCO_GL ?= egl
# pip on these machines warns once per missing local index entry: keep the log readable
PIP_FILTER := { grep -v '^WARNING: Location' || true; }

.PHONY: demo reproduce explore test test-slow test-all lint system-deps install episodes bench graph clean

system-deps:
	@if ! dpkg -s $(APT_PACKAGES) >/dev/null 2>&1; then \
	  echo "installing $(APT_PACKAGES)"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && \
	  DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq --no-install-recommends $(APT_PACKAGES) >/dev/null; \
	fi

$(STAMP): pyproject.toml
	@$(MAKE) --no-print-directory system-deps
	@[ -x $(PY) ] || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip 2>&1 | $(PIP_FILTER)
	$(PY) -m pip install -q $(TORCH_PINS) 2>&1 | $(PIP_FILTER)
	@# the build's own warnings (setuptools on the config folders it ships as data, the
	@# experimental ext-modules table) go to a log, shown in full when the install fails
	$(PY) -m pip install -q -e '.[dev,launchers]' > $(VENV)/pip-install.log 2>&1 \
	  || { $(PIP_FILTER) < $(VENV)/pip-install.log; exit 1; }
	@touch $(STAMP)

install: $(STAMP)

# the main job: collect -> pretrain -> BC (TSGM, VGM, RGBD+RL) -> PPO -> evaluate -> report,
# ~20 min on 2 cores, into outputs/pipeline/<date>/ (report/report.md). ARGS: more overrides,
# e.g. ARGS="hydra.run.dir=outputs/pipeline/<date>" resumes a killed run.
demo: install
	$(VENV)/bin/tsgm-pipeline preset=demo $(ARGS)

# the same pipeline at every stage's 2-core cpu preset, four agents (~2.5-3 h on 2 cores)
reproduce: install
	$(VENV)/bin/tsgm-pipeline preset=reproduce $(ARGS)

# a quick look (about a minute): a house, the oracle, maps, panoramas, the graph memory
explore: install
	$(VENV)/bin/tsgm-explore
	$(VENV)/bin/tsgm-draw-graph

# one pytest-xdist worker per core (most tests are single-threaded stage runs); a test file's
# tests stay on one worker (--dist loadfile), so module fixtures such as the wheel build run once
PYTEST := $(VENV)/bin/pytest -n auto --dist loadfile -q

test: install
	$(PYTEST) -m "not slow"

test-slow: install
	$(PYTEST) -m slow

test-all: install
	$(PYTEST)

lint: install
	$(VENV)/bin/ruff check src tests benchmarks

episodes: install
	$(VENV)/bin/tsgm-episodes generate-all

# the graph memory along an oracle episode: make graph ARGS="episodes=test_mini episode_index=3"
graph: install
	$(VENV)/bin/tsgm-draw-graph $(ARGS)

bench: install
	$(PY) benchmarks/env_fps.py

clean:
	rm -rf $(VENV) outputs/* .pytest_cache
