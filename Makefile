# Two entry points for a newcomer on a fresh machine:
#   make demo   sets everything up, then runs the main job
#   make test   sets everything up, then runs lint, the whole test suite and the
#               docs build (what CI runs)
#   make docs   the docs site, docs/_build/html/ (tutorials executed, small budgets)
PYTHON ?= python
# A CPU wheel of torch 2.13.0 lies on the project's machines; installing it first
# keeps pip from pulling a multi-GB CUDA build for the bare `torch` requirement.
TORCH_SPEC ?= torch==2.13.0

.PHONY: setup setup-docs demo test lint docs docs-build notebooks

setup:
	$(PYTHON) -m pip install --quiet "$(TORCH_SPEC)"
	$(PYTHON) -m pip install --quiet -e ".[test,experiments,distributed,offline]"

setup-docs: setup
	$(PYTHON) -m pip install --quiet -e ".[docs]"

demo: setup
	rm -rf runs/demo-maxconddiv runs/demo-random
	$(PYTHON) -m torchrl_maxconddiv.cli train --env mountaincar --frames 20000 --out runs/demo-maxconddiv --quiet
	$(PYTHON) -m torchrl_maxconddiv.cli train --env mountaincar --frames 20000 --method random --out runs/demo-random --quiet
	$(PYTHON) -m torchrl_maxconddiv.cli plot runs/demo-maxconddiv runs/demo-random --out runs/demo

lint:
	$(PYTHON) -m ruff check .
	$(PYTHON) -m ruff format --check .

# CI runs this: lint, the test suite, then the docs build (which executes
# every tutorial notebook once, with its small budget).
test: setup-docs lint
	$(PYTHON) -m pytest
	$(MAKE) docs-build

# The docs site (docs/_build/html/), warnings as errors; it executes the
# tutorials with their small budgets (TUTORIAL_SMALL=0: full budgets).
TUTORIAL_SMALL ?= 1

docs: setup-docs docs-build

docs-build:
	TUTORIAL_SMALL=$(TUTORIAL_SMALL) $(PYTHON) -m sphinx -W --keep-going -b html docs docs/_build/html

# tutorials/NN_*.ipynb from their percent-format sources, for Jupyter
notebooks:
	$(PYTHON) -m jupytext --to ipynb tutorials/[0-9][0-9]_*.py
