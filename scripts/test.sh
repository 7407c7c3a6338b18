#!/usr/bin/env bash
# Set up and run the whole test suite: lint, type check and pytest (see README).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh server,dev
# the dashboard tests drive Debian's chromium (playwright cannot download a browser here)
command -v chromium >/dev/null || (apt-get update -qq && apt-get install -y -qq chromium)
# the compiled engine builds (once per kernel cache) on the other core while the lint, the type
# check and the docs run; the tests load it, or wait for the end of its build
mkdir -p build
.venv/bin/python -m progvalve.builder >build/engine-build.log 2>&1 &
.venv/bin/ruff check .
.venv/bin/mypy
# the documentation site (mkdocs.yml), warnings as errors, into build/docs
NO_MKDOCS_2_WARNING=1 .venv/bin/mkdocs build --strict --quiet
# two test processes (PROGVALVE_TEST_PROCESSES), each test file whole on one of them
.venv/bin/python -m pytest -n "${PROGVALVE_TEST_PROCESSES:-2}" --dist loadfile "$@"
