# Two commands on a fresh machine: `make demo` (the main job) and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl
export HF_HUB_OFFLINE ?= 1
export TOKENIZERS_PARALLELISM ?= false

LEROBOT_VENV := .venv-lerobot
LEROBOT_STAMP := $(LEROBOT_VENV)/.installed
LEROBOT_POLICY_VENV := .venv-lerobot-policy
LEROBOT_POLICY_STAMP := $(LEROBOT_POLICY_VENV)/.installed
# LeRobot 0.5+ (whose π0 runs on stock transformers) needs Python >= 3.12: pyenv's 3.12, else python3.12 on PATH.
PY312 ?= $(or $(firstword $(wildcard $(HOME)/.pyenv/versions/3.12*/bin/python3.12)),python3.12)

.PHONY: install system-deps simpler-deps lerobot-venv lerobot-policy-venv demo demo-quick test test-slow lint clean mutation

system-deps:
	@if command -v apt-get >/dev/null 2>&1 && ! ldconfig -p | grep -q libEGL.so.1; then \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libgl1-mesa-dri libosmesa6 ffmpeg) \
	  || echo "warning: could not install the Debian packages for offscreen rendering (libegl1 libgl1-mesa-dri libosmesa6 ffmpeg)"; \
	fi

# SIMPLER (ManiSkill 3) renders on the CPU through Vulkan: lavapipe from bookworm-backports (Mesa 25);
# bookworm's own Mesa 22 lavapipe does not render ManiSkill's scenes. Skipped where a Vulkan ICD exists. The
# backports source copies the machine's own Debian source (same URI and keyring), with the suite replaced.
BACKPORTS := /etc/apt/sources.list.d/cover-bookworm-backports.sources
simpler-deps:
	@if command -v apt-get >/dev/null 2>&1 && ! ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null 2>&1; then \
	  if grep -q 'VERSION_CODENAME=bookworm' /etc/os-release && [ ! -e $(BACKPORTS) ]; then \
	    awk 'BEGIN { RS = ""; FS = "\n" } NR == 1 { for (i = 1; i <= NF; i++) { if ($$i ~ /^Suites:/) print "Suites: bookworm-backports"; else if ($$i !~ /^#/) print $$i } exit }' \
	      /etc/apt/sources.list.d/debian.sources > $(BACKPORTS); \
	  fi; \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers libvulkan1) \
	  || echo "warning: could not install the Vulkan driver for SIMPLER (mesa-vulkan-drivers libvulkan1 from bookworm-backports)"; \
	fi

$(STAMP): pyproject.toml
	$(MAKE) system-deps simpler-deps
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# torch first: 2.13.0 is the CPU build on this machine's disk; pyproject accepts a range.
	$(BIN)/python -m pip install -q "torch==2.13.0"
	$(BIN)/python -m pip install -q -e ".[dev,simpler]"
	touch $(STAMP)

install: $(STAMP)

# LeRobot's own dataset loader (lerobot-dataset pins numpy 2) in a side venv, used by the compatibility test.
# torchvision comes without its deps: only torchvision.transforms is needed to read image features.
$(LEROBOT_STAMP):
	test -x $(LEROBOT_VENV)/bin/python || $(PY) -m venv $(LEROBOT_VENV)
	$(LEROBOT_VENV)/bin/python -m pip install -q --upgrade pip
	$(LEROBOT_VENV)/bin/python -m pip install -q "torch==2.13.0"
	$(LEROBOT_VENV)/bin/python -m pip install -q "lerobot-dataset==0.4.4"
	$(LEROBOT_VENV)/bin/python -m pip install -q --no-deps "torchvision==0.28.0"
	touch $(LEROBOT_STAMP)

lerobot-venv: $(LEROBOT_STAMP)

# LeRobot's real SmolVLA / π0 code (torch 2.14, numpy 2, transformers 5) with cover installed beside it, for
# tests/test_policy_lerobot_real.py. About 6 GB; 4 min to build here on a quiet machine, 12 min under heavy load.
$(LEROBOT_POLICY_STAMP): pyproject.toml
	@command -v $(PY312) >/dev/null || { echo "error: $(LEROBOT_POLICY_VENV) needs Python 3.12 (set PY312=/path/to/python3.12)"; exit 1; }
	test -x $(LEROBOT_POLICY_VENV)/bin/python || $(PY312) -m venv $(LEROBOT_POLICY_VENV)
	$(LEROBOT_POLICY_VENV)/bin/python -m pip install -q --upgrade pip
	$(LEROBOT_POLICY_VENV)/bin/python -m pip install -q "lerobot[smolvla,pi]==0.7.1"
	$(LEROBOT_POLICY_VENV)/bin/python -m pip install -q -e ".[sim]"
	touch $(LEROBOT_POLICY_STAMP)

lerobot-policy-venv: $(LEROBOT_POLICY_STAMP)

demo: install
	$(BIN)/cover demo --preset full

demo-quick: install
	$(BIN)/cover demo --preset quick

test: install simpler-deps lerobot-venv lerobot-policy-venv
	$(BIN)/ruff check src tests benchmarks scripts
	COVER_LEROBOT_PYTHON=$(CURDIR)/$(LEROBOT_VENV)/bin/python \
	COVER_LEROBOT_POLICY_PYTHON=$(CURDIR)/$(LEROBOT_POLICY_VENV)/bin/python $(BIN)/python -m pytest -q

test-slow: install
	$(BIN)/python -m pytest -q -m slow

# Mutation testing of the core modules (mutmut, config in pyproject.toml [tool.mutmut]); not part of `make test`.
# A seeded sample of MUTATION_PER_MODULE mutants per module (scripts/mutation.py; about 10-20 min on 2 cores), niced,
# one torch thread; the per-module score with its 95 % interval and every surviving mutant's diff go to
# mutation-report.txt. Narrow it with e.g. `make mutation MUTATION_ARGS="--modules cover.loss --per-module 200"`,
# or run every mutant (hours) with MUTATION_ARGS=--all.
MUTATION_PER_MODULE ?= 60
MUTATION_ARGS ?=

mutation: install
	$(BIN)/python -m pip install -q "mutmut==3.10.0"
	OMP_NUM_THREADS=1 nice -n 15 $(BIN)/python scripts/mutation.py --per-module $(MUTATION_PER_MODULE) $(MUTATION_ARGS)

lint: install
	$(BIN)/ruff check src tests benchmarks scripts

clean:
	rm -rf $(VENV) $(LEROBOT_VENV) $(LEROBOT_POLICY_VENV) runs outputs artifacts
