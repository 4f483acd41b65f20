#!/usr/bin/env bash
# The whole test suite, from a fresh clone: formatting, lints, one release build, the Rust tests
# (unit, property, lockstep SITL missions), then the pymavlink regression flights against the
# real-time SITL over UDP and a pseudo-terminal. Installs what it needs (Python venv + pymavlink).
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TERM_COLOR=never
echo "== cargo fmt --check"
cargo fmt --all -- --check
# Clippy runs beside the release build, in its own target dir (cargo locks one dir per
# process): the build's critical path is one big crate at a time (tract-core), which leaves
# the second core mostly idle. Its output is shown once both are done.
mkdir -p target
echo "== cargo clippy --all-targets -- -D warnings (beside the release build)"
CARGO_TARGET_DIR=target/clippy cargo clippy --all-targets --quiet -- -D warnings \
  > target/clippy.log 2>&1 &
clippy_pid=$!
trap 'kill "$clippy_pid" 2>/dev/null || true' EXIT
echo "== cargo build --release (bins, tests)"
cargo build --release --bins --tests --quiet
clippy_ok=0
wait "$clippy_pid" || clippy_ok=$?
trap - EXIT
cat target/clippy.log
if [ "$clippy_ok" != 0 ]; then
  echo "clippy failed (exit $clippy_ok)" >&2
  exit 1
fi
echo "== cargo test --release"
cargo test --release --quiet 2>&1 | tee target/cargo-test.log
echo "== python venv"
scripts/setup-venv.sh
echo "== pymavlink SITL regression (real time)"
# One worker per flight (pytest-xdist): each flight has its own PX4 instance's UDP ports.
RELAX_BIN="$PWD/target/release" .venv/bin/python -m pytest -q -n 4 sitl/
