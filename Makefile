# Two entry points for a newcomer on a fresh machine:
#   make demo   sets everything up, then runs the main job
#   make test   sets everything up, then runs lint and the whole test suite
PYTHON ?= python
# A CPU wheel of torch 2.13.0 lies on the project's machines; installing it first
# keeps pip from pulling a multi-GB CUDA build for the bare `torch` requirement.
TORCH_SPEC ?= torch==2.13.0

.PHONY: setup demo test lint

setup:
	$(PYTHON) -m pip install --quiet "$(TORCH_SPEC)"
	$(PYTHON) -m pip install --quiet -e ".[test,experiments]"

demo: setup
	rm -rf runs/demo-maxconddiv runs/demo-random
	$(PYTHON) -m torchrl_maxconddiv.cli train --env mountaincar --frames 20000 --out runs/demo-maxconddiv --quiet
	$(PYTHON) -m torchrl_maxconddiv.cli train --env mountaincar --frames 20000 --method random --out runs/demo-random --quiet
	$(PYTHON) -m torchrl_maxconddiv.cli plot runs/demo-maxconddiv runs/demo-random --out runs/demo

lint:
	$(PYTHON) -m ruff check .
	$(PYTHON) -m ruff format --check .

test: setup lint
	$(PYTHON) -m pytest
