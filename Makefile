# One command to run the product, one to run every test.  Both build what they need first.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: setup run test test-python clean

$(STAMP): server/requirements.lock server/pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -r server/requirements.lock
	$(BIN)/pip install --quiet --no-deps -e server
	touch $@

setup: $(STAMP)

## run: set up and start the product on the default model
run: setup
	$(BIN)/mouthpiece demo

## test: set up and run all test suites
test: setup test-python

test-python: setup
	$(BIN)/python -m pytest tests

clean:
	rm -rf $(VENV) client/node_modules client/dist
