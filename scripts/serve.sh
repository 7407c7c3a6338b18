#!/usr/bin/env bash
# Set up and start progvalve on its embedded defaults (see README).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh server
if .venv/bin/python -c "import server" 2>/dev/null; then
  exec .venv/bin/progvalve serve "$@"
else
  # the domain library alone: reproduce the paper's experiment
  exec .venv/bin/progvalve experiment fig3 --out out/fig3
fi
