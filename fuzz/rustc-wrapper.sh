#!/bin/sh
# RUSTC_WRAPPER for the fuzz build (scripts/fuzz-smoke.sh): keeps libFuzzer's coverage
# instrumentation for relax and the fuzz crate, and compiles every crates.io dependency without
# it. Instrumented, tract-core alone took more than 10 CPU-minutes to build here; the fuzzer
# steers by the coverage of relax's own code, and a dependency that panics still fails the run.
rustc=$1
shift
case "$*" in
*/registry/src/*) ;;
*) exec "$rustc" "$@" ;;
esac
for a in "$@"; do
  shift
  case $a in
  -Cpasses=sancov-module | -Cllvm-args=-sanitizer-coverage-* | -Cllvm-args=-simplifycfg-branch-fold-threshold=0) ;;
  # cargo fuzz asks for one codegen unit because the coverage passes stop cross-unit inlining;
  # an uninstrumented crate builds in parallel units, as in any release build.
  -Ccodegen-units=1) set -- "$@" -Ccodegen-units=16 ;;
  *) set -- "$@" "$a" ;;
  esac
done
exec "$rustc" "$@"
