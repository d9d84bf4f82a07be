# Two entry points (see README): `make run` and `make test` (lint, then the tests). Both create .venv on first use.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

# Main job on the embedded default: the planner acts as the Zenoh router, workers connect to it. Every other
# setting comes from ENV's preset (presets/*.toml, docs/presets.md); WORKERS=, EPOCHS= and WARMUP= (the
# planner's warm-up in qualified episodes) override it only when given.
ENV      ?= FetchPush-v4
WORKERS  ?=
EPOCHS   ?=
WARMUP   ?=
RUN_ARGS ?=
# Tests run in this many processes (pytest-xdist). Each test has its own ports and tmp dirs; many spend
# their time waiting on child processes and fault timeouts, which two runners can overlap.
TEST_JOBS ?= 2

.PHONY: setup run lint test test-all bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	# torch first and pinned, so nothing else can drag in a CUDA build.
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/hp-run --env $(ENV) $(if $(WORKERS),--workers $(WORKERS)) $(if $(EPOCHS),--epochs $(EPOCHS)) $(if $(WARMUP),--warmup-episodes $(WARMUP)) $(RUN_ARGS)

# ruff's settings are in pyproject.toml ([tool.ruff]).
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

test: lint
	$(BIN)/python -m pytest -n $(TEST_JOBS)

test-all: lint
	$(BIN)/python -m pytest -n $(TEST_JOBS) -m ''

clean:
	rm -rf $(VENV) runs .pytest_cache
