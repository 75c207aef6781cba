#!/usr/bin/env bash
# Set up .venv (scripts/setup.sh), then lint, type-check (mypy, configured in pyproject.toml) and run the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/ruff check sb3_dasp tests benchmarks scripts
.venv/bin/ruff format --check sb3_dasp tests benchmarks scripts
.venv/bin/mypy sb3_dasp
.venv/bin/python -m pytest -q -p no:cacheprovider "$@"
