# TEMU — every entry point a user or CI runs. `make demo` and `make test` do
# all set-up on a fresh machine with the Rust toolchain and Python 3.11.

CARGO_TARGET_DIR ?= $(HOME)/.cache/temu/target
export CARGO_TARGET_DIR
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
TEMU := $(CARGO_TARGET_DIR)/release/temu

DEMO_DURATION ?= 60
DEMO_ROBOTS ?= 8
DEMO_FLAGS ?=

.PHONY: demo test build venv ort bench bench-quick reliability fuzz

build:
	cargo build --release --locked --workspace --bins

# ONNX Runtime for the inference service: the pinned onnxruntime wheel (from
# models/requirements.txt) in the project venv; its libonnxruntime.so.1.31.1
# is copied beside the binaries, where `temu infer` looks first.
ort: $(VENV)/.ort
	@mkdir -p $(CARGO_TARGET_DIR)/release
	@cp -f $$(ls $(VENV)/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.1.31.* | head -1) $(CARGO_TARGET_DIR)/release/

$(VENV)/.ort: models/requirements.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install --quiet --disable-pip-version-check $$(grep -E '^(onnxruntime|numpy)==' models/requirements.txt)
	touch $@

venv: $(VENV)/.installed

# The project venv: pinned test and training packages (torch, onnxruntime — whose
# wheel also carries the libonnxruntime the Rust inference service loads) and
# the training package itself, editable.
$(VENV)/.installed: tests/python/requirements.txt models/requirements.txt models/pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install --quiet --disable-pip-version-check -r tests/python/requirements.txt -r models/requirements.txt
	$(VENV)/bin/pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e models
	touch $@

# The main job: the whole pipeline on simulated robots as separate processes
# over Zenoh (router, ingest, window, infer, metrics, record), alerts live,
# then the metrics table; about a minute.
demo: build ort
	$(TEMU) demo --robots $(DEMO_ROBOTS) --duration $(DEMO_DURATION) $(DEMO_FLAGS)

# Every test: Rust unit, property and integration tests, then the Python ones.
test: build venv ort
	cargo test --release --locked --workspace
	TEMU_BIN=$(TEMU) $(PY) -m pytest -q tests/python models/tests

bench: build ort
	$(TEMU) bench --out out/bench --update-doc BENCHMARKS.md

bench-quick: build ort
	$(TEMU) bench --quick

# Minutes of machine time, not in `make test`: the recorder SIGKILLed
# TEMU_KILLS (default 100) times at random moments under load. Figures go
# into RELIABILITY.md.
reliability: build ort
	cargo test --release --locked --workspace --test reliability -- --ignored --nocapture

# Every fuzz target for FUZZ_SECONDS each, from (and adding to) its committed
# corpus fuzz/corpus/<target>; a crash fails and leaves its input under
# fuzz/artifacts/. cargo-fuzz is installed (pinned) on first use; libFuzzer
# needs RUSTC_BOOTSTRAP=1 on the stable toolchain.
FUZZ_SECONDS ?= 60
FUZZ_TARGETS := wire_decode key_parse window_decode spec_json config_toml poseit_csv ros2_cdr
CARGO_FUZZ_VERSION := 0.13.1
fuzz:
	command -v cargo-fuzz >/dev/null || cargo install cargo-fuzz --locked --version $(CARGO_FUZZ_VERSION)
	cd fuzz && for t in $(FUZZ_TARGETS); do \
	  mkdir -p corpus/$$t && \
	  RUSTC_BOOTSTRAP=1 cargo fuzz run --sanitizer none --debug-assertions --release $$t corpus/$$t -- \
	    -max_total_time=$(FUZZ_SECONDS) -print_final_stats=1 || exit 1; \
	done
