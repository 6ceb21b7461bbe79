# Two entry points for a fresh machine: `make demo` (main job) and `make test`.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: setup demo test lint bench clean

$(BIN)/uncad: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e ".[dev,tensorboard]"
# Optional camera/nuScenes extras (README "nuScenes with cameras"): the devkit pins numpy<2, so it goes in
# with --no-deps beside the few packages it imports. A failure here leaves the core setup intact.
	$(BIN)/pip install --quiet -e ".[camera,nuscenes]" && $(BIN)/pip install --quiet --no-deps "nuscenes-devkit==1.2.0" \
		|| echo "note: optional camera/nuScenes extras not installed; their tests will be skipped"
	touch $(BIN)/uncad

setup: $(BIN)/uncad

demo: setup
	$(BIN)/uncad demo

test: setup lint
	$(BIN)/python -m pytest tests; rc=$$?; if [ $$rc -eq 5 ]; then echo "pytest collected no tests (exit 5)"; exit 0; fi; exit $$rc

# The formatter and a small lint rule set ([tool.ruff] in pyproject.toml); `ruff format .` fixes the first.
lint: setup
	$(BIN)/ruff format --check --quiet src tests benchmarks scripts
	$(BIN)/ruff check --quiet src tests benchmarks scripts

bench: setup
	for b in benchmarks/bench_*.py; do $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) runs .pytest_cache
