#!/usr/bin/env bash
# Coverage-guided fuzzing smoke: builds every cargo-fuzz target in fuzz/ once (libFuzzer, on the
# stable toolchain: `-s none`, no sanitizer, needs no nightly), then runs each for a short while
# from its committed seed corpus. Fails on any crash, panic, hang (an input slower than
# FUZZ_TIMEOUT seconds) or out-of-memory, leaving the input under fuzz/artifacts/<target>/.
# Installs cargo-fuzz (pinned) if it is missing. Prints the seconds it took.
#
#   scripts/fuzz-smoke.sh                 # every target, FUZZ_SECONDS (20) each
#   FUZZ_SECONDS=300 scripts/fuzz-smoke.sh map_pgm config_toml
set -euo pipefail
cd "$(dirname "$0")/.."
root=$PWD
start=$SECONDS
CARGO_FUZZ_VERSION=0.13.2
seconds=${FUZZ_SECONDS:-20}
timeout=${FUZZ_TIMEOUT:-10}
export CARGO_TERM_COLOR=never

if ! cargo fuzz --version 2>/dev/null | grep -qx "cargo-fuzz $CARGO_FUZZ_VERSION"; then
  echo "== [$((SECONDS - start)) s] cargo install cargo-fuzz $CARGO_FUZZ_VERSION"
  cargo install cargo-fuzz --version "$CARGO_FUZZ_VERSION" --locked --quiet
fi

# One build for every target: release with debug assertions and overflow checks (cargo fuzz's
# default), no sanitizer (the parsers fuzzed here are safe Rust; AddressSanitizer would need
# nightly and cost build and run time), and coverage instrumentation for relax and the fuzz
# crate only (fuzz/rustc-wrapper.sh builds the crates.io dependencies plain).
echo "== [$((SECONDS - start)) s] cargo fuzz build"
RUSTC_WRAPPER="$root/fuzz/rustc-wrapper.sh" cargo fuzz build --fuzz-dir fuzz -s none
bin=${CARGO_TARGET_DIR:-$root/fuzz/target}/x86_64-unknown-linux-gnu/release

targets=("$@")
if [ ${#targets[@]} -eq 0 ]; then
  mapfile -t targets < <(cargo fuzz list --fuzz-dir fuzz)
fi

work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
failed=()
for t in "${targets[@]}"; do
  echo "== [$((SECONDS - start)) s] $t: ${seconds} s"
  dir=$work/$t
  mkdir -p "$dir/corpus" "$dir/artifacts"
  # New inputs go to a scratch corpus; the committed seeds are only read. One job, one
  # worker: the output lands in fuzz-0.log in the job's directory.
  if ! (cd "$dir" && "$bin/$t" -jobs=1 -workers=1 -max_total_time="$seconds" \
      -timeout="$timeout" -rss_limit_mb=2048 -print_final_stats=1 \
      -artifact_prefix="$dir/artifacts/" corpus "$root/fuzz/corpus/$t" >/dev/null 2>&1); then
    failed+=("$t")
  fi
  grep -E '^(#[0-9]+[[:space:]]+DONE|stat::number_of_executed_units|stat::peak_rss_mb)' "$dir/fuzz-0.log" |
    tr '\n' ' ' || true
  echo
  if [ -n "$(ls -A "$dir/artifacts")" ]; then
    failed+=("$t")
    mkdir -p "$root/fuzz/artifacts/$t"
    cp "$dir/artifacts/"* "$root/fuzz/artifacts/$t/"
    grep -E -A12 'panicked|ERROR: libFuzzer|SUMMARY' "$dir/fuzz-0.log" | head -n 40 || true
    echo "   input kept in fuzz/artifacts/$t/:" $(ls "$dir/artifacts")
  fi
done

echo "== [$((SECONDS - start)) s] done: ${#targets[@]} targets, $((SECONDS - start)) s"
if [ ${#failed[@]} -gt 0 ]; then
  echo "fuzz smoke FAILED: $(printf '%s\n' "${failed[@]}" | sort -u | tr '\n' ' ')"
  exit 1
fi
