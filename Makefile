# Two entry points do all set-up on a fresh clone: `make test` and `make reproduce`.
# Each creates .venv, installs the Python dependencies from PyPI (pyproject.toml's, the dev extra and
# the build backend, listed by .ci/requirements.py; pip keeps its download cache),
# builds the extension in release mode with maturin, and runs.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
OUT ?= runs/pendulum
REPRODUCE_FLAGS ?=
export VIRTUAL_ENV := $(abspath $(VENV))

.PHONY: all venv build test test-rust test-python check lint reproduce bench bench-rust clean

all: test

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade pip
	$(PY) .ci/requirements.py > $(VENV)/requirements.txt
	$(PY) -m pip install -r $(VENV)/requirements.txt
	touch $@

venv: $(VENV)/.installed

build: venv
	$(VENV)/bin/maturin develop --release

test-rust:
	cargo test --release

test-python: build
	$(PY) -m pytest -q

test: test-rust test-python

# The fast lane for an edit-test loop: the Rust tests and the Python tests not marked slow or ray.
check: build
	cargo test --release
	$(PY) -m pytest -q -m "not slow and not ray"

# The lint gate: formatting, clippy with warnings as errors (the [lints] table in Cargo.toml), ruff,
# mypy on the package ([tool.mypy] in pyproject.toml), and the type stub of the native module
# checked against the built module.
lint: build
	cargo fmt --check
	PYO3_PYTHON=$(abspath $(PY)) cargo clippy --all-targets --release --features python -- -D warnings
	$(VENV)/bin/ruff check python tests benches examples
	$(VENV)/bin/ruff format --check python tests benches examples
	$(PY) -m mypy
	$(PY) -m mypy.stubtest koopfast._core

reproduce: build
	$(VENV)/bin/koopfast reproduce pendulum --out $(OUT) $(REPRODUCE_FLAGS)

bench-rust:
	cargo bench --bench simulate --bench rollout

bench: build
	$(PY) benches/bench_simulate.py
	$(PY) benches/bench_rollout.py
	$(PY) benches/bench_threads.py

clean:
	rm -rf $(VENV) target
