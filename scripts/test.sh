#!/usr/bin/env bash
# Set up and run the whole test suite: lint, type check and pytest (see README).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh server,dev
.venv/bin/ruff check .
.venv/bin/mypy
.venv/bin/python -m pytest "$@"
