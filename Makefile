# Talking-head corpus pipeline. `make help` lists the targets.
# Every target does its own set-up: a virtual environment in .venv with the project installed.

SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
MUTMUT := mutmut==3.10.0    # make mutate only
STAMP := $(VENV)/.installed
# Blender as a Python module, for tests/test_blender.py and pipeline/dcc/blender_import.py: its own
# environment, since bpy 5.0.1 pins numpy<2 (the project needs numpy 2) and only has CPython 3.11 wheels
BLENDER_VENV := .venv-blender
BLENDER_STAMP := $(BLENDER_VENV)/.installed
BPY := bpy==5.0.1

CORPUS ?= manifests/corpus.yaml
CHARACTER ?=
SENTENCES ?=
STAGE ?=
ITEMS ?=
FORCE ?=
OUT ?=
SCHEDULER ?= local
PYTEST_ARGS ?=

SELECT = --corpus $(CORPUS) \
	$(if $(CHARACTER),--character $(CHARACTER)) \
	$(if $(SENTENCES),--sentences $(SENTENCES)) \
	$(if $(STAGE),--stage $(STAGE)) \
	$(if $(ITEMS),--items $(ITEMS)) \
	$(if $(filter 1 yes true,$(FORCE)),--force) \
	$(if $(OUT),--out $(OUT))

.PHONY: help setup blender system-packages corpus plan validate nightly test test-fast bench mutate lint serve clean-cache

help: ## List the targets
	@grep -E '^[a-zA-Z_-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  make %-16s %s\n", $$1, $$2}'
	@echo "  selectors: CHARACTER=serpent SENTENCES=S0001-S0005 STAGE=clean ITEMS=clean/T003 FORCE=1 OUT=dir SCHEDULER=sync|local|tcp://host:8786"

setup: $(STAMP) ## Create .venv and install the project with its test tools

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	@touch $@

blender: $(BLENDER_STAMP) ## Install Blender's bpy module into .venv-blender (the Blender tests skip, saying why, without it)

$(BLENDER_STAMP):
	@test -x $(BLENDER_VENV)/bin/python || $(PYTHON) -m venv $(BLENDER_VENV)
	@if $(BLENDER_VENV)/bin/python -m pip install --quiet '$(BPY)'; then touch $@; \
	else echo "warning: could not install $(BPY) into $(BLENDER_VENV) (it needs CPython 3.11): the Blender tests will be skipped"; fi

system-packages: ## Install the Debian packages the renderer and browser tests need (when missing)
	@bash .ci/system-packages.sh

corpus: setup system-packages ## Run the corpus (CHARACTER=serpent for one character) and print the summary
	$(PY) -m pipeline run $(SELECT) --scheduler $(SCHEDULER)

plan: setup ## Dry run: every item as cached or to-run, with the reason
	$(PY) -m pipeline plan $(SELECT)

validate: setup ## Validate every manifest against its JSON Schema (and the files they name)
	$(PY) -m pipeline validate --corpus $(CORPUS)

nightly: setup system-packages ## All characters, recomputing only what changed (exit 0 ok, 2 some failed, 3 some takes held for a manual offset, 1 could not run)
	$(PY) -m pipeline nightly $(SELECT) --scheduler $(SCHEDULER)

test: setup system-packages blender ## Run every test (slow ones included)
	$(PY) -m pytest $(PYTEST_ARGS)

test-fast: setup ## Run the tests not marked slow
	$(PY) -m pytest -m "not slow" $(PYTEST_ARGS)

bench: setup ## Run the benchmarks (each prints a table)
	@for b in benchmarks/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

mutate: setup ## Mutation testing (mutmut) of the core modules with the tests that cover them; prints each module's score and the survivors (not in CI; about an hour)
	$(PY) -m pip install --quiet $(MUTMUT)
	mkdir -p build && ln -sfn $(abspath ..)/shared build/shared   # the tests find ../shared beside build/mutants
	$(VENV)/bin/mutmut run $(MUTATE_ARGS) || true
	$(VENV)/bin/mutmut results --all true > build/mutants/results.txt
	@awk -F'[ :]+' 'NF >= 3 { name = $$2; sub(/\.x.*/, "", name); total[name]++; if ($$3 == "killed" || $$3 == "timeout") killed[name]++ } \
	  END { for (m in total) printf "%-40s %5d / %5d detected (killed or timed out)  %5.1f %%\n", m, killed[m], total[m], 100 * killed[m] / total[m] }' \
	  build/mutants/results.txt | sort
	@echo "survivors: $$(grep -c ': survived' build/mutants/results.txt) (build/mutants/results.txt; mutmut show NAME shows one)"

lint: setup ## ruff and mypy over the whole project (pipeline, stages, tests, benchmarks; CI runs it)
	$(PY) -m ruff check pipeline stages tests benchmarks
	$(PY) -m mypy

serve: setup ## Serve the output folder (QA dashboard at http://127.0.0.1:8000/qa/)
	$(PY) -m http.server --directory $(or $(OUT),out) --bind 127.0.0.1 8000

clean-cache: ## Remove build/ (cache, run records, generated sample); out/ is kept
	rm -rf build
