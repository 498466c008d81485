# One command to run the product, one to run every test.  Both build what they need first.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
CLIENT_STAMP := client/node_modules/.installed

.PHONY: setup client run test test-python test-client default-model clean

$(STAMP): server/requirements.lock server/pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -r server/requirements.lock
	$(BIN)/pip install --quiet --no-deps -e server
	touch $@

$(CLIENT_STAMP): client/package.json client/package-lock.json
	cd client && npm ci --no-audit --no-fund
	touch $@

setup: $(STAMP)

## client: build the browser client into client/dist (served by the Python server)
client: $(CLIENT_STAMP)
	cd client && npm run build

## run: set up and start the product on the default model
run: setup client
	@test -s data/api-token || (mkdir -p data && $(BIN)/python -c "import secrets; print(secrets.token_urlsafe(24))" > data/api-token)
	@echo "API token for model uploads: data/api-token"
	MOUTHPIECE_API_TOKEN="$$(cat data/api-token)" $(BIN)/mouthpiece serve

## test: set up and run all test suites
test: setup client capture-env test-python test-client

test-python: setup
	$(BIN)/python -m pytest tests

test-client: $(CLIENT_STAMP)
	cd client && npm test

## default-model: rebuild the corpus from ../shared/data, retrain models/default, rewrite its model card
SHARED_AV := ../shared/data/av
default-model: setup capture-env
	$(BIN)/mouthpiece corpus build $(SHARED_AV)/grid $(SHARED_AV)/grid_s1 $(SHARED_AV)/styletalk $(SHARED_AV)/voxceleb2 \
		$(SHARED_AV)/lrs2 -o data/corpus --neutral most-closed --sync auto --landmark-cache data/landmarks
	rm -rf models/default
	$(BIN)/mouthpiece train --corpus data/corpus --balance --preset cepstra12 --dims 16 --name default -o models/default
	$(BIN)/python models/make_card.py --corpus data/corpus

clean:
	rm -rf $(VENV) $(CAPTURE_VENV) client/node_modules client/dist

# The MediaPipe capture environment (its own venv: mediapipe pins numpy<2 and protobuf<5).
include mk/capture.mk
