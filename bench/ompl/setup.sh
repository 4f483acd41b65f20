#!/usr/bin/env bash
# Creates .venv-bench at the repository root with the PyPI `ompl` wheel and numpy, for
# bench/ompl/run.py (the OMPL side of the planner benchmark).
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
python3 -m venv "$root/.venv-bench"
"$root/.venv-bench/bin/pip" install --quiet --upgrade pip
"$root/.venv-bench/bin/pip" install --quiet ompl numpy
"$root/.venv-bench/bin/python" -c "import ompl, numpy; print('ompl', getattr(ompl, '__version__', '?'), 'numpy', numpy.__version__)"
