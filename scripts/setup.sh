#!/usr/bin/env bash
# Installs aicbf-torch; takes torch 2.13.0 (CPU build) when no torch is present.
#   bash scripts/setup.sh          the package and its runtime dependencies
#   bash scripts/setup.sh --dev    also the test tools, the optional backends the tests use, the JAX peer and the docs builder
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if ! "$PY" -c "import torch" >/dev/null 2>&1; then
    "$PY" -m pip install --quiet "torch==2.13.0"
fi
if [ "${1:-}" = "--dev" ]; then
    "$PY" -m pip install --quiet -e ".[dev,ray,bench,peers,docs,gym,export]"
else
    "$PY" -m pip install --quiet -e .
fi
