# bluevla: `make serve` runs the service on the embedded default; `make test` lints and runs the whole suite.
# Both create .venv when it is missing: the CPU build of torch 2.13.0 first, then the project with its extras.
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.bluevla-installed
HOST   ?= 127.0.0.1
PORT   ?= 8000
# serve + toolkit + sim + loadtest for the product; ray and test for the suite (ray: ~80 MB, a minute more)
EXTRAS := serve,toolkit,sim,loadtest,ray,test

.PHONY: venv serve test test-fast fuzz lint bench soak clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[$(EXTRAS)]'
	# openpi's own client (declares numpy<2 but works with numpy 2): for the protocol tests.
	$(BIN)/pip install -q --no-deps openpi-client==0.1.2
	touch $(STAMP)

venv: $(STAMP)

serve: $(STAMP)
	$(BIN)/bluevla serve --host $(HOST) --port $(PORT)

lint: $(STAMP)
	$(BIN)/ruff check .

# two workers (pytest-xdist), a test file each at a time: the end-to-end tests wait on their server processes much
# of the time. The fuzz file runs on its own: schemathesis gives its operations one node id, of which xdist runs one.
FUZZ_FILE := tests/service/test_fuzz.py
test: lint
	$(BIN)/python -m pytest -q --durations=15 -n 2 --dist loadfile --ignore $(FUZZ_FILE)
	$(BIN)/python -m pytest -q $(FUZZ_FILE)

# unit tests only (models, clients, deploy files): under a minute
test-fast: $(STAMP)
	$(BIN)/python -m pytest -q tests/unit

# schemathesis over the OpenAPI document against a real server on loopback: no 5xx, nothing undocumented
FUZZ_EXAMPLES ?= 100
fuzz: $(STAMP)
	BLUEVLA_FUZZ_EXAMPLES=$(FUZZ_EXAMPLES) BLUEVLA_FUZZ_RANDOM=1 $(BIN)/python -m pytest -q -s tests/service/test_fuzz.py

bench: $(STAMP)
	$(BIN)/bluevla bench-model --backbone tiny --frames 3 --json runs/bench_model_tiny.json

# the soak benchmark (not part of make test): 30 minutes of mixed traffic against its own drive server (docs/loadtest.md)
soak: $(STAMP)
	$(BIN)/bluevla soak --serve-backbone drive --minutes 30 --json runs/soak.json

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
