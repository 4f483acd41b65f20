#!/bin/sh
# RUSTC_WRAPPER for the fuzz build (scripts/fuzz-smoke.sh). Adds libFuzzer's coverage
# instrumentation (the flags `cargo fuzz build -s none` passes in RUSTFLAGS) to relax and the fuzz
# crate only, and leaves every crates.io dependency exactly as the plain release build compiles
# it. Cargo then reuses the dependencies that build already left in the shared target directory:
# the fuzz build compiles four crates, not tract again (34 CPU-minutes instrumented, 20 plain).
# relax itself gets its own artifact there through its `fuzzing` feature.
rustc=$1
shift
# Plain: dependencies, build scripts, and cargo's own questions to rustc (`-vV`, and `--print`
# with the crate name `___`).
case "$*" in
*/registry/src/* | *"--crate-name build_script_"* | *"--crate-name ___"*) exec "$rustc" "$@" ;;
*"--crate-name "*) ;;
*) exec "$rustc" "$@" ;;
esac
# The release profile's codegen units, not cargo fuzz's one: the build runs on both cores, and a
# smoke does not need the last inlining across units.
exec "$rustc" "$@" \
  -Cpasses=sancov-module \
  -Cllvm-args=-sanitizer-coverage-level=4 \
  -Cllvm-args=-sanitizer-coverage-inline-8bit-counters \
  -Cllvm-args=-sanitizer-coverage-pc-table \
  -Cllvm-args=-sanitizer-coverage-trace-compares \
  -Cllvm-args=-sanitizer-coverage-stack-depth \
  -Cllvm-args=-simplifycfg-branch-fold-threshold=0 \
  --cfg fuzzing -Cdebug-assertions -Coverflow-checks
