# The two commands a newcomer types: `make demo` and `make test`. Both create .venv first.
VENV ?= .venv
BIN := $(VENV)/bin
export PYTHONUNBUFFERED := 1

.PHONY: demo seeds long test test-fast lint format bench bench-docs clean venv

venv: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml scripts/bootstrap.sh
	VENV=$(VENV) bash scripts/bootstrap.sh
	touch $@

demo: venv  ## render a synthetic world, ingest it, train on it; everything lands in demo-out/
	PATH=$(abspath $(BIN)):$$PATH bash scripts/demo.sh

seeds: venv  ## the demo under SEEDS="0 1 2" (one rendered world), one row per seed; exit 1 if any fails
	PATH=$(abspath $(BIN)):$$PATH bash scripts/seeds.sh

long: venv  ## the long CPU recipe (configs/cpu-long.toml, <= 2 h on 2 cores) into long-out/
	PATH=$(abspath $(BIN)):$$PATH bash scripts/long.sh

test: venv  ## the whole suite, slow end-to-end tests included (what CI runs)
	$(BIN)/python -m pytest -q --durations=25

test-fast: venv  ## skip the tests marked slow
	$(BIN)/python -m pytest -q -m "not slow"

lint: venv
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: venv
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

bench: venv  ## benchmarks (by hand; they print ratios against a baseline run alongside)
	$(BIN)/python bench/store.py
	$(BIN)/python bench/ingest_speed.py
	$(BIN)/python bench/infer.py
	$(BIN)/python bench/train.py
	$(BIN)/python bench/metrics.py
	$(BIN)/python bench/synth.py
	$(BIN)/python bench/augment.py

bench-docs: venv  ## README's and docs/benchmarks.md's figures from the benches' saved summary lines
	$(BIN)/python scripts/bench_docs.py

clean:
	rm -rf demo-out seeds-out long-out bench-out .pytest_cache .ruff_cache
