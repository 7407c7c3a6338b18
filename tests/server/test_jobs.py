"""Job runner: a crashing worker fails its run and the pool comes back."""

from __future__ import annotations

import os
from pathlib import Path

from fastapi.testclient import TestClient

from server.main import create_app
from tests.server.conftest import SHORT, make_settings, wait_run
from tests.server.jobtargets import CRASH_SEED, crash_on_seed


def test_worker_crash_fails_the_run_and_the_pool_recovers(tmp_path: Path) -> None:
    app = create_app(make_settings(tmp_path), job_target=crash_on_seed)
    with TestClient(app) as c:
        bad = c.post("/api/runs", json={**SHORT, "seed": CRASH_SEED}).json()["id"]
        run = wait_run(c, bad)
        assert run["status"] == "failed"
        assert "crashed" in run["error"]
        good = c.post("/api/runs", json=SHORT).json()["id"]
        assert wait_run(c, good)["status"] == "done"


def test_simulation_errors_end_as_failed_runs(tmp_path: Path) -> None:
    from server.worker import JobSpec, run_job

    spec = JobSpec(
        run_id="r",
        config={"duration_s": "x"},
        flowmap_csv=None,
        flowmap_name="default",
        max_current_ma=None,
        progress_interval_s=0.1,
    )
    result = run_job(spec)
    assert result.status == "failed"
    assert result.error is not None and "duration_s" in result.error


def test_workers_run_at_the_niceness_setting(tmp_path: Path) -> None:
    app = create_app(make_settings(tmp_path, worker_niceness=7))
    with TestClient(app) as c:
        rid = c.post("/api/runs", json=SHORT).json()["id"]
        assert wait_run(c, rid)["status"] == "done"  # the worker has started up
        pids = app.state.progvalve.runner.worker_pids()
        assert pids
        own = os.getpriority(os.PRIO_PROCESS, 0)
        for pid in pids:
            assert os.getpriority(os.PRIO_PROCESS, pid) == min(own + 7, 19)
