# The two commands a new user needs: `make demo` and `make test`; `make deploy-test` builds and
# runs the compose stack under podman (docs/deploy.md).
PYTHON ?= python3
VENV   ?= .venv
BIN     = $(VENV)/bin
STAMP   = $(VENV)/.installed-stamp

.PHONY: install demo test test-all lint bench models clean deploy-test

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/apc demo

lint: $(STAMP)
	$(BIN)/ruff check .

test: lint
	$(BIN)/python -m pytest -q

test-all: lint
	$(BIN)/python -m pytest -q -m ''

# As root, with podman, podman-compose, runc and mmdebstrap installed (.ci/run installs them).
deploy-test: $(STAMP)
	$(BIN)/python docker/deploy_test.py

bench: $(STAMP)
	$(BIN)/apc bench core

models: $(STAMP)
	$(BIN)/apc identify --regenerate-shipped

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache
