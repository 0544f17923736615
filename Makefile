# The two commands of a fresh machine: `make demo` (the whole pipeline on the built-in simulator)
# and `make test` (the test suite). Both create .venv and install what is missing first.
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: setup demo test test-floors lint bench clean

setup:
	@VENV=$(VENV) ./scripts/setup.sh dev,dask,ray,auth,s3

demo: setup
	$(BIN)/neucov demo

test: setup
	$(BIN)/python -m pytest -q $(PYTEST_ARGS)

# The suite at the dependency floors: every direct dependency at the oldest release pyproject.toml
# allows (uv's lowest-direct resolution), in its own environment .venv-floors.
test-floors:
	@VENV=.venv-floors NEUCOV_RESOLUTION=lowest-direct ./scripts/setup.sh dev,dask,ray,auth,s3
	.venv-floors/bin/python -m pytest -q $(PYTEST_ARGS)

lint: setup
	$(BIN)/ruff check neucov flows tests benchmarks
	$(BIN)/ruff format --check neucov flows tests benchmarks

clean:
	rm -rf data mlruns mlflow.db .pytest_cache
