#!/usr/bin/env bash
# The main job on a fresh machine: build relax and relaxd (release), then fly a SITL mission with
# relaxd as a child process over a pseudo-terminal (lidar) and UDP (MAVLink). Extra arguments go to
# `relax sim` (default: --scenario farm --seed 1). Output: progress, the outcome line, a PNG in out/.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --bins --quiet
if [ $# -eq 0 ]; then set -- --scenario farm --seed 1; fi
exec target/release/relax sim "$@"
