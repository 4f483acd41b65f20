#!/usr/bin/env bash
# The whole test suite, from a fresh clone: formatting, lints, one release build, the Rust tests
# (unit, property, lockstep SITL missions), a libFuzzer smoke of every parser target, then the
# pymavlink regression flights against the real-time SITL over UDP and a pseudo-terminal.
# Installs what it needs (Python venv + pymavlink).
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TERM_COLOR=never
# Each phase prints the seconds since the start, so a slow CI run shows where its time went.
phase() { echo "== [$SECONDS s] $*"; }
phase "benchmark data checksums (data/SHA256SUMS)"
(cd data && sha256sum --check --quiet SHA256SUMS)
phase "cargo fmt --check"
cargo fmt --all -- --check
phase "cargo build --release (bins, tests)"
cargo build --release --bins --tests --quiet
# Clippy after the build, on the release profile in the same target dir: it reuses the build's
# proc macros and build-script outputs and only type-checks the dependencies (about 2 min here).
# Measured on this 2-core machine: clippy beside the build in its own dir (dev profile, whose
# `package."*"` opt-level 3 also optimises every proc macro) cost about 8 min of wall time.
phase "cargo clippy --release --all-targets -- -D warnings"
cargo clippy --release --all-targets --quiet -- -D warnings
phase "cargo test --release"
cargo test --release --quiet 2>&1 | tee target/cargo-test.log
# Coverage-guided fuzzing of every parser that faces the outside, 20 s per target, two at a
# time. Its build reuses the release build's dependencies; fuzz/README.md has longer runs.
phase "fuzz smoke (libFuzzer, every target in fuzz/)"
FUZZ_SECONDS=${FUZZ_SECONDS:-20} scripts/fuzz-smoke.sh
phase "python venv"
scripts/setup-venv.sh
phase "PX4 v1.16 SITL bundle"
RELAX_PX4_DIR="$(scripts/setup-px4.sh)"
export RELAX_PX4_DIR
export RELAX_BIN="$PWD/target/release"
phase "pymavlink SITL regression, PX4 stand-in (real time)"
# One worker per flight (pytest-xdist): each flight has its own instance's UDP ports.
.venv/bin/python -m pytest -q -n 4 -m "not px4" sitl/
phase "pymavlink SITL regression, real PX4 v1.16 (real time)"
# Two at a time on two cores: a starved SITL's PX4 steers late, which no flight controller does.
# Flights that share a PX4 instance (an xdist_group) fly in turn on one worker.
.venv/bin/python -m pytest -q -n 2 --dist loadgroup -m px4 sitl/
phase "done"
