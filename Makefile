# The few commands a person types. CI (.ci/run) calls `make lint test`.
VENV    ?= .venv
PYTHON  ?= python3
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed-stamp
SOURCES := $(shell find crates python -name '*.rs' -o -name '*.py' -o -name Cargo.toml) \
           Cargo.toml pyproject.toml

.PHONY: setup run test test-rust test-python test-slow lint bench clean FORCE

# The Rust core is compiled for x86-64-v3 (AVX2, FMA, BMI1/2) where this machine has it: 5 - 8 %
# faster, the results bit for bit the same (docs/guide.md, "Install"). PORTABLE=1 builds for any
# x86-64 CPU. Every cargo command here gets the same flags, so that nothing is built twice.
CPU_TARGET  := $(if $(PORTABLE),,$(shell $(PYTHON) -I python/hybrid_dem/_build.py 2>/dev/null))
TARGET_FILE := python/hybrid_dem/_build_target
ifneq ($(CPU_TARGET),)
export RUSTFLAGS := -C target-cpu=$(CPU_TARGET) $(RUSTFLAGS)
endif

# What the core is compiled for, rewritten only when that changes (a change rebuilds it); the
# package reads it to check the CPU before it loads the core.
$(TARGET_FILE): FORCE
	@test -f $@ && test "$$(cat $@)" = "$(CPU_TARGET)" || echo "$(CPU_TARGET)" > $@

# Virtual environment with the package (Rust extension built in release mode) and test tools.
$(STAMP): $(SOURCES) $(TARGET_FILE)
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
	rm -rf $(VENV) target hybrid-dem-out $(TARGET_FILE)
