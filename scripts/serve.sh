#!/usr/bin/env bash
# Set up and start progvalve on its embedded defaults (see README). Extra arguments go to
# `progvalve serve` (e.g. --port 8080 --data-dir /srv/progvalve).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh server
exec .venv/bin/progvalve serve "$@"
