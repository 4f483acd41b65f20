#!/usr/bin/env bash
# Unpacks the real PX4 v1.16 SITL (sitl/px4/*.tar.xz, checked against sitl/px4/SHA256SUMS) into
# .px4/, where `relax sim --autopilot px4` looks for it. Idempotent: does nothing when the
# unpacked bundle matches the archive. Prints the bundle's folder.
set -euo pipefail
cd "$(dirname "$0")/.."
src=sitl/px4
name=px4-v1.16.0-sitl-sih
(cd "$src" && sha256sum --quiet -c SHA256SUMS) || {
  echo "setup-px4: $src/$name.tar.xz does not match $src/SHA256SUMS" >&2
  exit 1
}
want=$(cut -d' ' -f1 "$src/SHA256SUMS")
dest=.px4
if [ "$(cat "$dest/.archive.sha" 2>/dev/null)" != "$want" ] || [ ! -x "$dest/$name/bin/px4" ]; then
  rm -rf "$dest"
  mkdir -p "$dest"
  tar xJf "$src/$name.tar.xz" -C "$dest"
  echo "$want" > "$dest/.archive.sha"
fi
# PX4's rcS scales its loss timeouts with bc when PX4_SIM_SPEED_FACTOR is set.
command -v bc >/dev/null || echo "setup-px4: note: 'bc' is not installed (needed only for PX4_SIM_SPEED_FACTOR)" >&2
echo "$PWD/$dest/$name"
