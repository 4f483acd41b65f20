#!/usr/bin/env bash
# The whole test suite, from a fresh clone: formatting, lints, one release build, the Rust tests
# (unit, property, lockstep SITL missions), then the pymavlink regression flights against the
# real-time SITL over UDP and a pseudo-terminal. Installs what it needs (Python venv + pymavlink).
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TERM_COLOR=never
echo "== cargo fmt --check"
cargo fmt --all -- --check
echo "== cargo clippy --all-targets -- -D warnings"
cargo clippy --all-targets --quiet -- -D warnings
echo "== cargo build --release (bins, tests)"
cargo build --release --bins --tests --quiet
echo "== cargo test --release"
cargo test --release --quiet 2>&1 | tee target/cargo-test.log
echo "== python venv"
scripts/setup-venv.sh
echo "== pymavlink SITL regression (real time)"
RELAX_BIN="$PWD/target/release" .venv/bin/python -m pytest -q sitl/
