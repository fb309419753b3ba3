# make setup | test-deps | test | test-fast | test-no-bf16 | run | demo    (script arguments: make run ARGS="--seed 1")

PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.requirements.stamp
TEST_CMD := $(PY) -m pytest -q tests
TEST_FAST_CMD := $(PY) -m pytest -q -n auto -m "not slow" tests
GL_PACKAGES := libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri libglx-mesa0 libglvnd0 libosmesa6
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)

RUN_CMD := $(PY) sac_fudrl.py --task door-open --lam 80
DEMO_CMD := $(PY) sac_fudrl.py --task door-open --vlm random:tiny --render-quality fast \
	--total-timesteps 3000 --learning-starts 1000
DEMO_NOTE := Its VLM has random weights (--vlm random:tiny): the VLM reward is meaningless.

.PHONY: setup gl-libs test-deps test test-fast test-no-bf16 run demo mutants

setup: gl-libs $(STAMP)

# MuJoCo's headless rendering: EGL, and OSMesa where EGL fails (fudrl_utils/rendering.py); installed only when missing.
gl-libs:
	@command -v dpkg >/dev/null || { echo "no dpkg: install EGL and Mesa GL libraries yourself"; exit 0; }; \
	missing=""; for p in $(GL_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
		echo "installing$$missing"; \
		$(SUDO) apt-get update && $(SUDO) env DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends $$missing; \
	fi

# Python 3.11 to 3.13 (the range of the pinned packages: numpy 2.4 needs 3.11, metaworld 3.1 below 3.14), with venv
$(PY):
	@$(PYTHON) -c 'import sys; sys.exit(not (3, 11) <= sys.version_info[:2] <= (3, 13))' 2>/dev/null || { \
		echo "error: $(PYTHON) is Python $$($(PYTHON) -c 'import platform; print(platform.python_version())' 2>/dev/null \
		|| echo '(not found)'): the project needs 3.11 to 3.13 (make setup PYTHON=python3.11)"; exit 1; }
	@$(PYTHON) -c 'import ensurepip, venv' 2>/dev/null || { \
		echo "error: $(PYTHON) has no venv module: install python3-venv (Debian/Ubuntu: sudo apt-get install python3-venv)"; \
		exit 1; }
	$(PYTHON) -m venv $(VENV)

$(STAMP): requirements.txt | $(PY)
	$(PY) -m pip install -r requirements.txt
	touch $@

# The suite's one-node Slurm cluster (tests/kit/test_slurm_cluster.py): slurm-wlm and munge, installed only when missing.
# Its daemons run as root, so those tests run only in a suite run as root; elsewhere they skip and say why.
test-deps:
	@command -v dpkg >/dev/null || { echo "no dpkg: install slurm-wlm and munge yourself"; exit 0; }; \
	missing=""; for p in slurm-wlm munge; do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
		echo "installing$$missing"; \
		$(SUDO) apt-get update && $(SUDO) env DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends $$missing; \
	fi

test: setup
	$(TEST_CMD)

# the edit loop: everything but the end-to-end runs (tests marked slow), one pytest worker per core
test-fast: setup
	$(TEST_FAST_CMD)

# the suite as a CPU without native bfloat16 runs it (AVX2, as an AMD Zen 2): oneDNN capped, and the code's own
# question (fudrl_utils.hardware.cpu_has_bf16) answers no, so the float32 image tower and its tests run
test-no-bf16: setup
	ONEDNN_MAX_CPU_ISA=AVX2 $(TEST_CMD)

run: setup
	$(RUN_CMD) $(ARGS)

demo: setup
	@echo "========================================================================================"
	@echo " DEMO: a 3,000-step smoke run on door-open, not an experiment: nothing is learnt here."
	@echo " $(DEMO_NOTE)"
	@echo "========================================================================================"
	$(DEMO_CMD) $(ARGS)

# Mutation testing of the modules with fast tests (setup.cfg's [mutmut]); not part of `make test`. Installs mutmut
# (requirements-dev.txt). MUTANTS: which mutants, by module glob (MUTANTS="fudrl_utils.metrics*"; default: all);
# JOBS: parallel test processes. It ends with the score of each module (tests/mutation_scores.py, which leaves out the
# mutants of tests/mutants_left_out.txt); `$(PY) -m mutmut show NAME` prints a survivor. No file may grow past 2 GB
# (ulimit -f, in 1 KiB blocks): a mutant of the tiny test CLIP's sizes can write checkpoints of 12 GB each until the
# disk is full, and every later mutant's tests would then fail for want of space.
MUTANTS ?=
JOBS ?= 2
mutants: setup
	$(PY) -m pip install -q -r requirements-dev.txt
	ulimit -f 2097152 && MUJOCO_GL=egl OMP_NUM_THREADS=1 $(PY) -m mutmut run --max-children $(JOBS) $(MUTANTS)
	$(PY) tests/mutation_scores.py
