# bluevla: `make serve` runs the service on the embedded default; `make test` runs the test suite.
# Both create .venv when it is missing: the CPU build of torch 2.13.0 first, then the project.
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.bluevla-installed
HOST   ?= 127.0.0.1
PORT   ?= 8000

.PHONY: venv serve test bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0
	# ray: Ray Serve for deploy/ray_serve.py and its test (~80 MB, about a minute more)
	$(BIN)/pip install -q -e '.[sim,test,ray]'
	# openpi's own client (declares numpy<2 but works with numpy 2): for the protocol tests.
	$(BIN)/pip install -q --no-deps openpi-client==0.1.2
	touch $(STAMP)

venv: $(STAMP)

serve: $(STAMP)
	$(BIN)/bluevla serve --host $(HOST) --port $(PORT)

test: $(STAMP)
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/bluevla bench-model --backbone tiny --frames 3 --json runs/bench_model_tiny.json

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
