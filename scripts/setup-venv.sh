#!/usr/bin/env bash
# Creates .venv with the Python packages the SITL regression scripts need (pymavlink, pytest).
# Idempotent: reinstalls only when sitl/requirements.txt changed.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if ! command -v "$PY" >/dev/null; then
  echo "setup-venv: $PY not found; install Python 3.9+ (Debian: apt-get install python3 python3-venv)" >&2
  exit 1
fi
if [ ! -x .venv/bin/python ]; then
  if ! "$PY" -m venv .venv 2>/dev/null; then
    rm -rf .venv
    # Debian splits venv out of python3; install it when we may (root, apt available).
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
      echo "setup-venv: installing python3-venv" >&2
      apt-get update -qq && apt-get install -y -qq python3-venv >/dev/null
    fi
    if ! "$PY" -m venv .venv; then
      echo "setup-venv: '$PY -m venv' failed; on Debian install python3-venv (apt-get install -y python3-venv)" >&2
      exit 1
    fi
  fi
fi
stamp=.venv/.requirements.sha
want=$(sha256sum sitl/requirements.txt | cut -d' ' -f1)
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  .venv/bin/python -m pip install --quiet --disable-pip-version-check -r sitl/requirements.txt
  echo "$want" > "$stamp"
fi
echo "setup-venv: .venv ready ($(.venv/bin/python -c 'import pymavlink, pytest; print("pymavlink", pymavlink.__version__ if hasattr(pymavlink, "__version__") else "?", "pytest", pytest.__version__)'))"
