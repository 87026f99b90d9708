#!/usr/bin/env bash
# Create (or reuse) .venv in the project root and install the project with its dev and bench extras.
# torch is installed first, pinned to its CPU build: PyPI's plain torch==2.13.0 is the multi-GB CUDA
# build. The CPU build comes from the wheels this kind of machine carries on disk where it finds them,
# else from PyTorch's CPU index.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q "torch==2.13.0+cpu" 2>/dev/null \
  || .venv/bin/python -m pip install -q "torch==2.13.0" --index-url https://download.pytorch.org/whl/cpu
.venv/bin/python -m pip install -q -e ".[dev,bench]"
