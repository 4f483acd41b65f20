#!/usr/bin/env bash
# Coverage-guided fuzzing smoke: builds every libFuzzer target in fuzz/ once, then runs each for a
# short while from its committed seed corpus. Fails on any crash, panic, hang (an input slower than
# FUZZ_TIMEOUT seconds) or out-of-memory, leaving the input under fuzz/artifacts/<target>/.
# Prints the seconds it took. Runs on the stable toolchain and needs no cargo-fuzz.
#
#   scripts/fuzz-smoke.sh                 # every target, FUZZ_SECONDS (20) each
#   FUZZ_SECONDS=300 scripts/fuzz-smoke.sh map_pgm config_toml
set -euo pipefail
cd "$(dirname "$0")/.."
root=$PWD
start=$SECONDS
seconds=${FUZZ_SECONDS:-20}
timeout=${FUZZ_TIMEOUT:-10}
export CARGO_TERM_COLOR=never

# The plain release build's target directory and profile, so that every dependency it compiled is
# reused: fuzz/rustc-wrapper.sh instruments relax and the fuzz crate only (libFuzzer's coverage,
# debug assertions and overflow checks, no sanitizer), and leaves the dependencies untouched. The
# targets land beside relax's own binaries (`target/release/lidar_codec`, ...).
target_dir=${CARGO_TARGET_DIR:-$root/target}
# That reuse needs fuzz/Cargo.lock to pin the versions Cargo.lock pins; otherwise the build silently
# recompiles tract and the rest (about 20 CPU-minutes).
lock_pairs() { awk '/^name = /{n=$3} /^version = /{print n, $3}' "$1" | sort -u; }
# Packages whose (name, version) only the fuzz lock has, among the names Cargo.lock also has.
drift=$(comm -13 <(lock_pairs Cargo.lock) <(lock_pairs fuzz/Cargo.lock) | awk '{print $1}' |
  sort -u | comm -12 - <(lock_pairs Cargo.lock | awk '{print $1}' | sort -u) | tr -d '"' | tr '\n' ' ')
if [ -n "$drift" ]; then
  echo "fuzz-smoke: fuzz/Cargo.lock pins other versions than Cargo.lock for:" $drift >&2
  echo "  fix: cp Cargo.lock fuzz/Cargo.lock && cargo metadata --manifest-path fuzz/Cargo.toml >/dev/null" >&2
  exit 1
fi
echo "== [$((SECONDS - start)) s] cargo build --release (fuzz/, instrumented)"
RUSTC_WRAPPER="$root/fuzz/rustc-wrapper.sh" cargo build --release --quiet \
  --manifest-path fuzz/Cargo.toml --target-dir "$target_dir" --bins
bin=$target_dir/release

targets=("$@")
if [ ${#targets[@]} -eq 0 ]; then
  mapfile -t targets < <(cd fuzz/fuzz_targets && ls -- *.rs | sed 's/\.rs$//')
fi

work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
# Targets run FUZZ_JOBS at a time (default: one per core), each on one core.
jobs=${FUZZ_JOBS:-$(nproc)}

# Runs target $1 and writes its report to $work/$1.report, and $work/$1.ok if it passed (no
# crash, panic, hang or out-of-memory: exit 0 and no artifact).
fuzz_one() {
  local t=$1 dir=$work/$1
  mkdir -p "$dir/corpus" "$dir/artifacts"
  # New inputs go to a scratch corpus; the committed seeds are only read. One job, one
  # worker: the output lands in fuzz-0.log in the job's directory.
  local rc=0
  (cd "$dir" && "$bin/$t" -jobs=1 -workers=1 -max_total_time="$seconds" \
    -timeout="$timeout" -rss_limit_mb=2048 -print_final_stats=1 \
    -artifact_prefix="$dir/artifacts/" corpus "$root/fuzz/corpus/$t" >/dev/null 2>&1) || rc=$?
  {
    echo "== $t: ${seconds} s, exit $rc"
    grep -E '^(#[0-9]+[[:space:]]+DONE|stat::number_of_executed_units|stat::peak_rss_mb)' \
      "$dir/fuzz-0.log" | tr '\n' ' ' || true
    echo
    if [ -n "$(ls -A "$dir/artifacts")" ]; then
      mkdir -p "$root/fuzz/artifacts/$t"
      cp "$dir/artifacts/"* "$root/fuzz/artifacts/$t/"
      grep -E -A12 'panicked|ERROR: libFuzzer|SUMMARY' "$dir/fuzz-0.log" | head -n 40 || true
      echo "   input kept in fuzz/artifacts/$t/:" $(ls "$dir/artifacts")
    fi
  } >"$work/$t.report"
  if [ "$rc" -eq 0 ] && [ -z "$(ls -A "$dir/artifacts")" ]; then
    touch "$work/$t.ok"
  fi
}

echo "== [$((SECONDS - start)) s] ${#targets[@]} targets, ${seconds} s each, $jobs at a time"
for t in "${targets[@]}"; do
  while [ "$(jobs -rp | wc -l)" -ge "$jobs" ]; do
    wait -n || true
  done
  fuzz_one "$t" &
done
wait
failed=()
for t in "${targets[@]}"; do
  cat "$work/$t.report"
  [ -f "$work/$t.ok" ] || failed+=("$t")
done

echo "== [$((SECONDS - start)) s] done: ${#targets[@]} targets, $((SECONDS - start)) s"
if [ ${#failed[@]} -gt 0 ]; then
  echo "fuzz smoke FAILED: $(printf '%s\n' "${failed[@]}" | sort -u | tr '\n' ' ')"
  exit 1
fi
