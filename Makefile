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

.PHONY: all venv build test test-rust test-python test-kernels check lint docs reproduce bench bench-rust clean

all: test

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade pip
	$(PY) .ci/requirements.py > $(VENV)/requirements.txt
	$(PY) -m pip install -r $(VENV)/requirements.txt
	touch $@

venv: $(VENV)/.installed

# The extension builds in its own target directory: the crate with the `python` feature and the
# crate without it (`cargo test`) would otherwise overwrite each other's artefacts in target/, so
# each `make check` on an unchanged tree compiled the crate twice (1m12 + 1m58 on a 2-core CPU).
build: venv
	$(VENV)/bin/maturin develop --release --target-dir target/python

test-rust:
	cargo test --release

test-python: build
	$(PY) -m pytest -q

test: test-rust test-python

# The tests whose outcome rests on float32 training (the docs' examples, training, the rollout fit,
# the search, the own-plant and gym examples, the quick reproduction, the default model, training in
# any units) again under each of torch's other CPU kernels (ATEN_CPU_CAPABILITY: avx2, default; the one this CPU takes anyway is skipped),
# so a result that holds only on one CPU's arithmetic fails here, not on a user's machine.
KERNEL_TESTS := tests/test_docs.py tests/test_training.py tests/test_rollout_fit.py tests/test_search.py \
	tests/test_own_system.py tests/test_gym.py tests/test_cli.py tests/test_default.py tests/test_standardise.py
test-kernels: build
	@native=$$($(PY) -c 'import torch; print(torch.backends.cpu.get_cpu_capability().lower())'); \
	$(PY) -c 'import torch; print("torch", torch.__version__, "- this CPU takes its", torch.backends.cpu.get_cpu_capability(), "kernels")'; \
	for kernels in avx2 default; do \
		if [ "$$kernels" = "$$native" ]; then echo "ATEN_CPU_CAPABILITY=$$kernels: the native run covers it"; continue; fi; \
		echo "ATEN_CPU_CAPABILITY=$$kernels"; \
		ATEN_CPU_CAPABILITY=$$kernels $(PY) -m pytest -q -m "not ray" -p no:cacheprovider $(KERNEL_TESTS) || exit 1; \
	done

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

# The API reference from the docstrings (Sphinx autodoc + napoleon; docs/api/conf.py), every
# warning an error: build/docs/index.html.
docs: build
	$(VENV)/bin/sphinx-build -W --keep-going -q -E -b html docs/api build/docs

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
