# The few commands a person types. CI (.ci/run) calls `make lint test`.
VENV    ?= .venv
PYTHON  ?= python3
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed-stamp
SOURCES := $(shell find crates python -name '*.rs' -o -name '*.py' -o -name Cargo.toml) \
           Cargo.toml pyproject.toml

.PHONY: setup run test test-rust test-python test-slow lint bench clean

# Virtual environment with the package (Rust extension built in release mode) and test tools.
$(STAMP): $(SOURCES)
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

setup: $(STAMP)

# The main job: the paper's bounding-box case (N = 4000, phi = 0.4, e = 1, 0.1 s).
run: setup
	$(BIN)/hybrid-dem run

test: test-rust test-python

test-rust:
	cargo test --release -p hybrid-dem-core

test-python: setup
	$(BIN)/pytest -q

# Long validation runs (opt-in).
test-slow: setup
	cargo test --release -p hybrid-dem-core -- --ignored
	$(BIN)/pytest -q -m slow

lint: setup
	cargo fmt --all -- --check
	cargo clippy --release --workspace --all-targets -- -D warnings
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

bench: setup
	$(BIN)/hybrid-dem bench --n 4000 --scheme soft,hybrid --threads 1

clean:
	rm -rf $(VENV) target hybrid-dem-out
