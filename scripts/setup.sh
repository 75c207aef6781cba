#!/usr/bin/env bash
# Set up a virtual environment in .venv with sb3-dasp and its test tools.
# torch 2.13.0 is installed first (unless .venv has a torch), as the CPU build where one is offered (TORCH_INDEX_URL,
# e.g. https://download.pytorch.org/whl/cpu, picks another index), so that no multi-GB CUDA build is pulled in.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
TORCH_VERSION=2.13.0
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
if ! .venv/bin/python -c "import torch" 2>/dev/null; then
  if [ -n "${TORCH_INDEX_URL:-}" ]; then
    .venv/bin/python -m pip install -q "torch==$TORCH_VERSION" --index-url "$TORCH_INDEX_URL"
  else
    .venv/bin/python -m pip install -q "torch==$TORCH_VERSION"
  fi
fi
.venv/bin/python -m pip install -q -e ".[tests]"
.venv/bin/python -c "import sb3_dasp, torch; print('sb3-dasp', sb3_dasp.__version__, 'torch', torch.__version__)"
