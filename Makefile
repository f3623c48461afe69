SHELL := /bin/bash
VENV ?= .venv
PYTHON := $(VENV)/bin/python
LINT_PATHS := sb3_safety_layer envs tests benchmarks zoo_configs

.PHONY: setup main test pytest pytest-all lint format check-codestyle type commit-checks benchmarks bare-install

# A virtual env with the package and every extra; CPU torch (constraints.txt)
$(VENV)/.installed: setup.cfg pyproject.toml constraints.txt
	python3 -m venv $(VENV)
	$(PYTHON) -m pip install -q --upgrade pip
	$(PYTHON) -m pip install -q -c constraints.txt torch==2.13.0
	$(PYTHON) -m pip install -q -c constraints.txt -e '.[tests,zoo,plots,mujoco,ray]'
	touch $@

setup: $(VENV)/.installed

# The main job: pre-train the safety layer, train DDPG + safety layer on Ball-1D, print return and violations
main: setup
	$(PYTHON) -m sb3_safety_layer train --env Ball1D-v0 --algo ddpg --out runs/main

# The tests (default run: the slow learning tests are left out)
test: setup
	$(PYTHON) -m pytest -m "not slow" -n 2 -q

pytest: setup
	$(PYTHON) -m pytest -m "not slow" -n 2 -q

pytest-all: setup
	$(PYTHON) -m pytest -n 2 -q

lint: setup
	$(VENV)/bin/ruff check $(LINT_PATHS)

format: setup
	$(VENV)/bin/ruff check --select I --fix $(LINT_PATHS)
	$(VENV)/bin/ruff format --line-length 127 $(LINT_PATHS)

check-codestyle: setup
	$(VENV)/bin/ruff format --check $(LINT_PATHS)

type: setup
	$(VENV)/bin/mypy

commit-checks: format type lint

benchmarks: setup
	for script in benchmarks/*.py; do $(PYTHON) $$script || exit 1; done

# A bare install (no extras) in its own virtual env: import the package and run its commands outside the
# repository, so that a dependency that only an extra brings fails here
BARE := $(abspath .venv-bare)
bare-install:
	rm -rf $(BARE) && python3 -m venv $(BARE)
	$(BARE)/bin/python -m pip install -q -c constraints.txt torch==2.13.0
	$(BARE)/bin/python -m pip install -q -c constraints.txt .
	cd $$(mktemp -d) && $(BARE)/bin/python -c "import sb3_safety_layer" \
		&& $(BARE)/bin/python -m sb3_safety_layer --help > /dev/null \
		&& $(BARE)/bin/python -m sb3_safety_layer pretrain --env Ball1D-v0 --output m.pt --steps 2000 --epochs 2 \
		&& $(BARE)/bin/python -m sb3_safety_layer train --env Ball1D-v0 --safety-model m.pt --timesteps 300 --out run \
		&& $(BARE)/bin/python -m sb3_safety_layer evaluate --env Ball1D-v0 --algo ddpg --model run/model.zip \
			--safety-model m.pt -n 1
