"""Shared fixtures: the fig3 experiment is run once per session through the real CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from hypothesis import settings

from progvalve.jit import cache_dir

REPO = Path(__file__).resolve().parents[1]

# One kernel cache for every test process, served app and worker: the service's default, a
# cache in its data dir, would compile the kernels again for each test's fresh store.
os.environ.setdefault("PROGVALVE_CACHE_DIR", str(cache_dir().parent))
# The test process compiles the engine at its first run (or waits for the process that does)
# instead of running uncompiled meanwhile: the tests that time or name the engine see the
# compiled one. Served apps in subprocesses keep the default (serverproc.server_env).
os.environ.setdefault("PROGVALVE_COLD_START", "wait")

# Property tests draw the same examples on every run and keep no example database: a
# failure in CI fails the same way on a developer's machine (each test's own settings add
# to this profile).
settings.register_profile("progvalve", derandomize=True, database=None, print_blob=True)
settings.load_profile("progvalve")


@pytest.fixture(scope="session")
def fig3_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Output directory of one ``progvalve experiment fig3 --profile ideal`` run (the real CLI):
    the floors of the paper's experiment hold on the ideal model of docs/model/boom.md."""
    out = tmp_path_factory.mktemp("fig3")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "progvalve.cli",
            "experiment",
            "fig3",
            "--out",
            str(out),
            "--profile",
            "ideal",
            "--workers",
            "2",
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr
    (out / "stderr.txt").write_text(proc.stderr)
    return out


@pytest.fixture(scope="session")
def fig3_metrics(fig3_dir: Path) -> dict[tuple[str, float, str], dict[str, Any]]:
    """metrics.json of the fig3 run, keyed by (controller, payload_kg, modes)."""
    rows = json.loads((fig3_dir / "metrics.json").read_text())
    return {(r["controller"], r["payload_kg"], r["modes"]): r for r in rows}
