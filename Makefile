# The two set-up commands of the README. Each creates (or reuses) the virtual
# environment in .venv, reinstalling it when pyproject.toml changes.
#   make run   - the main job on its embedded default: HTARADrQ on scene A,
#                cpu preset, fast variant at a replay ratio of 0.25 (docs/performance.md,
#                "Learner speed": the fastest measured way to a good policy on
#                a 2-core machine; VARIANT=paper REPLAY_RATIO=1 for the
#                paper's schedule), a local learner and 2 actor processes on
#                a loopback Zenoh bus (no router), in runs/main (resumed if it
#                exists; Ctrl-C stops it with a checkpoint, `make run`
#                continues)
#   make test  - the test suite (what .ci/run calls), one pytest-xdist worker
#                per core (TEST_WORKERS): most tests keep one core busy, and
#                on 2 cores the suite takes about 11 minutes (20 in one process)
#   make demo  - the quick look: every scene flown by the baselines
#   make test-containers - build the image and run the compose file with
#                podman (minutes; needs podman, podman-compose, debootstrap;
#                PODMAN_BUILD_ARGS for extra `podman build` arguments)
PYTHON ?= python3
VENV ?= .venv
# The CPU build of torch that lies on the build machines; override for a GPU host.
TORCH_SPEC ?= torch==2.13.0
STAMP := $(VENV)/.installed

RUN_DIR ?= runs/main
ACTORS ?= 2
VARIANT ?= fast
REPLAY_RATIO ?= 0.25
TEST_WORKERS ?= auto
# VARIANT and REPLAY_RATIO given (on make's command line or in the environment)
# go with a resume too: a variant that is not the run's is refused, a replay
# ratio holds from then on
RESUME_ARGS := $(if $(filter command line environment,$(origin VARIANT)),--variant $(VARIANT)) \
	$(if $(filter command line environment,$(origin REPLAY_RATIO)),--set replay_ratio=$(REPLAY_RATIO))

.PHONY: run test test-containers demo venv clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install -q "$(TORCH_SPEC)"
	$(VENV)/bin/python -m pip install -q -e ".[dev]"
	touch $@

run: $(STAMP)
	if [ -f $(RUN_DIR)/checkpoints/latest ]; then \
		$(VENV)/bin/navctl train --resume --actors $(ACTORS) --out $(RUN_DIR) $(RESUME_ARGS); \
	else \
		$(VENV)/bin/navctl train --algo htaradrq --variant $(VARIANT) --set replay_ratio=$(REPLAY_RATIO) \
			--env A --preset cpu --actors $(ACTORS) --out $(RUN_DIR); \
	fi

demo: $(STAMP)
	$(VENV)/bin/navctl demo

test: $(STAMP)
	$(VENV)/bin/python -m pytest -n $(TEST_WORKERS) $(PYTEST_ARGS)

test-containers: $(STAMP)
	NAVCTL_PODMAN=1 NAVCTL_PODMAN_BUILD_ARGS="$(PODMAN_BUILD_ARGS)" $(VENV)/bin/python -m pytest -s tests/test_podman.py $(PYTEST_ARGS)

clean:
	rm -rf $(VENV) build *.egg-info
