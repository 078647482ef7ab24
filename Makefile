# The two set-up commands of the README. Each creates (or reuses) the virtual
# environment in .venv, reinstalling it when pyproject.toml changes.
#   make run   - the main job on its embedded default
#   make test  - the test suite (what .ci/run calls)
PYTHON ?= python3
VENV ?= .venv
# The CPU build of torch that lies on the build machines; override for a GPU host.
TORCH_SPEC ?= torch==2.13.0
STAMP := $(VENV)/.installed

.PHONY: run test venv clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install -q "$(TORCH_SPEC)"
	$(VENV)/bin/python -m pip install -q -e ".[dev]"
	touch $@

run: $(STAMP)
	$(VENV)/bin/navctl demo

test: $(STAMP)
	$(VENV)/bin/python -m pytest $(PYTEST_ARGS)

clean:
	rm -rf $(VENV) build *.egg-info
