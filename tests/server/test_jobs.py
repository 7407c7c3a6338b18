"""Job runner: a crashing worker fails its run and the pool comes back."""

from __future__ import annotations

import os
import threading
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from progvalve_server.exceptions import QueueFullError
from progvalve_server.jobs import check_job_room, job_result
from progvalve_server.main import create_app
from progvalve_server.storage import SqliteRepository, TuningRecord, utc_now
from tests.server.conftest import SHORT, make_settings, wait_run
from tests.server.jobtargets import CRASH_SEED, crash_on_seed, quick_job
from tests.waiting import eventually


@pytest.mark.slow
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
    from progvalve_server.worker import JobInputs, run_job

    inputs = JobInputs(
        run_id="r",
        config={"duration_s": "x"},
        flowmap_csv=None,
        flowmap_name="default",
        max_current_ma=None,
        progress_interval_s=0.1,
    )
    result = run_job(inputs)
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


def test_a_job_without_a_result_is_stored_as_failed_with_the_reason(tmp_path: Path) -> None:
    repo = SqliteRepository(f"sqlite:///{tmp_path / 'store.sqlite3'}")
    for i in range(4):
        repo.add_tuning(
            TuningRecord(f"t{i}", "running", {}, {"evaluation": 0}, created_at=utc_now())
        )
    raised: Future[Any] = Future()
    raised.set_exception(ValueError("bad gains"))
    empty: Future[Any] = Future()
    empty.set_result(None)
    done: Future[Any] = Future()
    done.set_result(("done", {"cost": 1.0}))
    assert job_result(repo, "tunings", "t0", raised, None) is None
    assert job_result(repo, "tunings", "t1", None, RuntimeError("could not start")) is None
    assert job_result(repo, "tunings", "t2", empty, None) is None
    assert job_result(repo, "tunings", "t3", done, None) == ("done", {"cost": 1.0})
    stored = {t.id: (t.status, t.error) for t in repo.list_tunings()}
    assert stored == {
        "t0": ("failed", "ValueError: bad gains"),
        "t1": ("failed", "RuntimeError: could not start"),
        "t2": ("failed", "no result"),
        "t3": ("running", None),  # the caller stores a result
    }
    with pytest.raises(QueueFullError, match="1 tunings are queued or running, the limit is 1"):
        check_job_room(repo, "tunings", 1)
    check_job_room(repo, "tunings", 2)
    check_job_room(repo, "calibrations", 1)
    repo.close()


def hold_done_results(repo: Any) -> tuple[threading.Event, threading.Event]:
    """Make the store hold each complete result until released: returns (``storing``, set once
    a result waits there, ``release``, which lets it be written)."""
    storing, release = threading.Event(), threading.Event()
    finish_run = repo.finish_run

    def slow_finish_run(run_id: str, outcome: Any, *, only_if: Any) -> bool:
        if outcome.status == "done":
            storing.set()
            assert release.wait(60.0)
        return bool(finish_run(run_id, outcome, only_if=only_if))

    repo.finish_run = slow_finish_run
    return storing, release


def test_a_slow_store_does_not_hold_up_the_next_run(tmp_path: Path) -> None:
    """The worker takes the next run while the result of the last one is still being stored
    (a slow write, as when SQLite checkpoints its log)."""
    app = create_app(make_settings(tmp_path), job_target=quick_job)
    with TestClient(app) as c:
        storing, release = hold_done_results(app.state.progvalve.repo)
        try:
            first = c.post("/api/runs", json=SHORT).json()["id"]
            assert storing.wait(60.0)  # the first run is done, its result held in the store
            second = c.post("/api/runs", json=SHORT).json()["id"]
            eventually(
                lambda: c.get(f"/api/runs/{second}").json()["status"] != "queued",
                60.0,
                what="the second run to leave the queue",
            )
            assert c.get(f"/api/runs/{first}").json()["status"] == "running"  # not stored yet
        finally:
            release.set()
        assert wait_run(c, first)["status"] == "done"
        assert wait_run(c, second)["status"] == "done"


def test_a_result_back_when_the_service_stops_is_stored_not_run_again(tmp_path: Path) -> None:
    """A run whose result waits for the store thread when the service stops ends done; it is
    not queued again to be computed a second time."""
    settings = make_settings(tmp_path)
    app = create_app(settings, job_target=quick_job)
    c = TestClient(app)
    c.__enter__()
    runner, repo = app.state.progvalve.runner, app.state.progvalve.repo
    storing, release = hold_done_results(repo)
    stopping = threading.Thread(target=c.__exit__, args=(None, None, None))
    try:
        first = c.post("/api/runs", json=SHORT).json()["id"]
        assert storing.wait(60.0)  # the first result is being stored, slowly
        second = c.post("/api/runs", json=SHORT).json()["id"]
        eventually(  # the second has come back and waits behind it
            lambda: len(runner._results) == 1, 60.0, what="the second run's result"
        )
        stopping.start()
        eventually(lambda: runner._stopping, 30.0, what="the service to stop")
    finally:
        release.set()
        if stopping.ident is None:  # failed before the stop began: stop all the same
            stopping.start()
        stopping.join(60.0)
    store = SqliteRepository(settings.resolved_database_url)
    try:
        assert store.get_run(first).status == "done"
        assert store.get_run(second).status == "done"  # stored at stop, not queued again
    finally:
        store.close()
