# mneme: the two commands of a fresh machine are `make demo` (main job on the bundled data) and
# `make test` (every Rust and Python test). Python tools live in .venv, built from pinned files.

PYTHON ?= python3
VENV := .venv
VPY := $(VENV)/bin/python
CARGO ?= cargo

.PHONY: demo test rust-test py-test wheel chromium lint bench peers fixtures clean-venv

demo:
	$(CARGO) run --release --quiet -p mneme-cli -- demo

test: rust-test py-test

# The tests are built with --release: their dependencies (and our libraries and binaries) are then
# the same artifacts as the release binaries and the wheel below, compiled once instead of twice
# (crates/workspace-hack keeps their features equal). The test targets (each crate's unit tests
# and the integration tests, which --release builds in the `bench` profile) keep debug assertions
# and overflow checks; the libraries the integration tests link are the release ones.
rust-test:
	CARGO_PROFILE_BENCH_DEBUG_ASSERTIONS=true CARGO_PROFILE_BENCH_OVERFLOW_CHECKS=true $(CARGO) test --workspace --release

$(VENV)/.installed: requirements-test.txt
	$(PYTHON) -m venv $(VENV)
	$(VPY) -m pip install --quiet --disable-pip-version-check -r requirements-test.txt
	touch $@

# The report test renders HTML in Debian's Chromium; install it when missing (needs root, as in CI).
chromium:
	@command -v chromium >/dev/null || (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null)

# The Python wheel (crates/python), built by maturin and installed into the venv the tests use.
wheel: $(VENV)/.installed
	rm -rf target/wheels
	$(VPY) -m maturin build --release --quiet -m crates/python/Cargo.toml --out target/wheels
	$(VPY) -m pip install --quiet --disable-pip-version-check --force-reinstall --no-deps target/wheels/mneme-*.whl

py-test: $(VENV)/.installed chromium wheel
	$(CARGO) build --release --quiet -p mneme-cli -p mnemed
	MNEME_BIN=$(CURDIR)/target/release/mneme $(VPY) -m pytest -q tests/python

lint:
	$(CARGO) fmt --all --check
	$(CARGO) clippy --workspace --all-targets -- -D warnings
	$(PYTHON) scripts/check_feature_unification.py

bench:
	$(CARGO) bench --workspace

# Peer implementations (pybullet, pinocchio) for reference fixtures and peer benchmarks.
.venv-peers/.installed: requirements-peers.txt
	$(PYTHON) -m venv .venv-peers
	.venv-peers/bin/python -m pip install --quiet --disable-pip-version-check -r requirements-peers.txt
	touch $@

peers: .venv-peers/.installed

fixtures:
	$(PYTHON) scripts/extract_fixtures.py
