# Two commands do all set-up on a fresh machine:
#   make run    - create .venv, install optocool, run the main job (best four-mode recipe vs baselines)
#   make test   - create .venv, install optocool + test and sweep (Ray) extras, ruff (lint + format check), the test suite
# Both install the exact versions of requirements.lock (hashes checked; regenerate: pip-compile pyproject.toml,
# options in pyproject's [tool.pip-tools]), then the project itself without dependencies.
# Without a local CPU torch wheel: PIP_EXTRA_INDEX_URL=https://download.pytorch.org/whl/cpu make run
PY ?= python3
VENV := .venv
STAMP := $(VENV)/.installed

.PHONY: run test bench clean-venv

$(STAMP): pyproject.toml requirements.lock
	test -x $(VENV)/bin/python || $(PY) -m venv $(VENV)
	$(VENV)/bin/pip install --quiet --require-hashes -r requirements.lock
	$(VENV)/bin/pip install --quiet --no-deps --no-build-isolation -e .
	touch $(STAMP)

run: $(STAMP)
	$(VENV)/bin/optocool run

LINTED := agent fmu_src tests benchmarks examples build docs scripts

test: $(STAMP)
	bash .ci/install_system_deps.sh
	$(VENV)/bin/ruff check $(LINTED)
	$(VENV)/bin/ruff format --check $(LINTED)
	$(VENV)/bin/python -m pytest -n 2 -q

bench: $(STAMP)
	$(VENV)/bin/python benchmarks/throughput.py

clean-venv:
	rm -rf $(VENV)
