# TEMU — every entry point a user or CI runs. `make demo` and `make test` do
# all set-up on a fresh machine with the Rust toolchain and Python 3.11.

CARGO_TARGET_DIR ?= $(HOME)/.cache/temu/target
export CARGO_TARGET_DIR
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
TEMU := $(CARGO_TARGET_DIR)/release/temu
DEMO_EPISODES ?= 100
DEMO_ROBOTS ?= 2

.PHONY: demo test build venv bench bench-quick

build:
	cargo build --release --locked --workspace --bins

venv: $(VENV)/.installed

# The project venv: pinned test and training packages (torch, onnxruntime — whose
# wheel also carries the libonnxruntime the Rust inference service loads) and
# the training package itself, editable.
$(VENV)/.installed: tests/python/requirements.txt models/requirements.txt models/pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install --quiet --disable-pip-version-check -r tests/python/requirements.txt -r models/requirements.txt
	$(VENV)/bin/pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e models
	touch $@

# The main job: simulate into a new archive and summarise it.
demo: build
	@out=out/demo-$$(date +%Y%m%d-%H%M%S); \
	$(TEMU) sim --episodes $(DEMO_EPISODES) --robots $(DEMO_ROBOTS) --seed 0 --out $$out && \
	$(TEMU) archive info $$out

# Every test: Rust unit, property and integration tests, then the Python ones.
test: build venv
	cargo test --release --locked --workspace
	TEMU_BIN=$(TEMU) $(PY) -m pytest -q tests/python models/tests

bench: build
	$(TEMU) bench

bench-quick: build
	$(TEMU) bench --quick
