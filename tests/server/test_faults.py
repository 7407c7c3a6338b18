"""Faults inside a running service: diverging simulations, failing job code, a killed worker
process, a full disk and a read-only or failing store. Each ends as a clear error or a failed
run with its reason; the service stays healthy and stores no half-written record."""

from __future__ import annotations

import os
import re
import signal
import sqlite3
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from server import db
from server.main import create_app
from server.storage import SqliteRepository
from tests.server.conftest import DEFAULT_CSV, SHORT, make_settings, snapshot, wait_run
from tests.server.jobtargets import non_finite_metrics, raise_error, unstorable_metrics


def _healthy(client: TestClient) -> None:
    r = client.get("/api/health")
    assert r.status_code == 200 and r.json()["status"] == "ok"


# ------------------------------------------------------------------ diverging simulations


@pytest.mark.parametrize(
    ("config", "reason"),
    [
        # constant flow into the head and out of the rod: the chamber pressure runs away
        ({"flow_offset_lpm": [100, -100]}, r"chamber pressure diverged beyond 10× supply at t"),
        (
            {"flow_offset_lpm": [100, -100], "dt_control_s": 0.01, "plant_substeps": 1},
            r"chamber pressure diverged",
        ),
        # values that pass validation but overflow or divide by zero inside the model
        ({"gains": {"z3_scale_n": 1e-300}}, r"simulation error: ZeroDivisionError"),
        (
            {"trajectory": {"v_max_rad_s": 1e300, "a_max_rad_s2": 1e300, "jerk_max_rad_s3": 1e300}},
            r"simulation error: OverflowError",
        ),
        (
            {"uncertainty": {"disturbance_bound_nm": 1e300, "flow_error_bound_lpm": 1e300}},
            r"simulation error: OverflowError",
        ),
    ],
    ids=["flow-offset", "flow-offset-coarse-steps", "z3-scale", "trajectory", "bounds"],
)
def test_diverging_configs_end_failed_with_a_reason(
    run_client: TestClient, config: dict[str, Any], reason: str
) -> None:
    rid = run_client.post("/api/runs", json={"duration_s": 2.0, **config}).json()["id"]
    run = wait_run(run_client, rid)
    assert run["status"] == "failed"
    assert run["error"] and re.search(reason, run["error"]), run["error"]
    _healthy(run_client)


def test_diverged_run_keeps_its_series_up_to_the_failure(run_client: TestClient) -> None:
    rid = run_client.post(
        "/api/runs", json={"duration_s": 2.0, "flow_offset_lpm": [100, -100]}
    ).json()["id"]
    run = wait_run(run_client, rid)
    assert run["status"] == "failed"
    s = run_client.get(f"/api/runs/{rid}/series", params={"fields": "t_s,p1_pa"}).json()
    assert 0 < s["length"] < 2001
    assert all(v is None or v >= 0 for v in s["columns"]["p1_pa"])


@pytest.mark.parametrize(
    ("target", "status", "reason"),
    [
        (raise_error, "failed", r"worker error: RuntimeError\('boom in run-"),
        (unstorable_metrics, "failed", r"could not store the result: .*not JSON serializable"),
        (non_finite_metrics, "done", None),
    ],
    ids=["job-raises", "unstorable-metrics", "non-finite-metrics"],
)
def test_failing_job_code_ends_the_run_and_the_service_goes_on(
    tmp_path: Path, target: Any, status: str, reason: str | None
) -> None:
    with TestClient(create_app(make_settings(tmp_path, scene=False), job_target=target)) as c:
        rid = c.post("/api/runs", json=SHORT).json()["id"]
        run = wait_run(c, rid)
        assert run["status"] == status, run["error"]
        if reason is not None:
            assert re.search(reason, run["error"]), run["error"]
        else:  # NaN and infinity leave as null (strict JSON), the run is listed
            assert run["metrics"]["e_max_rad"] is None and run["metrics"]["energy_j"] is None
            assert c.get("/api/runs").status_code == 200
        _healthy(c)
        again = c.post("/api/runs", json=SHORT).json()["id"]
        assert wait_run(c, again)["status"] == status


# ------------------------------------------------------------------- a killed worker process


def test_killed_worker_process_fails_its_run_and_the_pool_recovers(tmp_path: Path) -> None:
    app = create_app(make_settings(tmp_path, scene=False, workers=1))
    with TestClient(app) as c:
        rid = c.post("/api/runs", json={"duration_s": 60}).json()["id"]
        runner = app.state.progvalve.runner
        deadline = time.monotonic() + 30
        while c.get(f"/api/runs/{rid}").json()["live"] is None:  # the worker is simulating
            assert time.monotonic() < deadline
            time.sleep(0.02)
        pids = runner.worker_pids()
        assert pids
        for pid in pids:
            os.kill(pid, signal.SIGKILL)
        run = wait_run(c, rid, timeout_s=30)
        assert run["status"] == "failed"
        assert "worker process crashed" in run["error"]
        _healthy(c)
        good = c.post("/api/runs", json=SHORT).json()["id"]
        assert wait_run(c, good)["status"] == "done"
        assert set(runner.worker_pids()).isdisjoint(pids)


def test_killed_worker_fails_only_its_own_run(tmp_path: Path) -> None:
    """Two runs on two workers: kill -9 one worker; its run fails, the other ends done."""
    app = create_app(make_settings(tmp_path, scene=False, workers=2, prestart_workers=True))
    with TestClient(app) as c:
        long = {"duration_s": 600, "adaptation": {"flow_errors": "per_valve"}}
        ids = [c.post("/api/runs", json={**long, "seed": s}).json()["id"] for s in (1, 2)]
        runner = app.state.progvalve.runner
        deadline = time.monotonic() + 60
        while any(c.get(f"/api/runs/{rid}").json()["live"] is None for rid in ids):
            assert time.monotonic() < deadline  # both workers are simulating
            time.sleep(0.02)
        pids = runner.worker_pids()
        assert len(pids) == 2
        os.kill(pids[0], signal.SIGKILL)
        deadline = time.monotonic() + 30
        while True:  # the killed worker's run fails; the other one keeps running
            runs = [c.get(f"/api/runs/{rid}").json() for rid in ids]
            failed = [r for r in runs if r["status"] == "failed"]
            if failed:
                break
            assert time.monotonic() < deadline, runs
            time.sleep(0.02)
        assert len(failed) == 1 and "worker process crashed" in failed[0]["error"]
        other = next(r for r in runs if r["id"] != failed[0]["id"])
        assert other["status"] == "running", other
        c.post(f"/api/runs/{other['id']}/cancel")
        assert wait_run(c, other["id"])["status"] == "cancelled"
        assert pids[1] in runner.worker_pids() and pids[0] not in runner.worker_pids()
        _healthy(c)


# ------------------------------------------------------------ full disk, read-only, I/O error


def _connections(app: Any) -> list[sqlite3.Connection]:
    repo = app.state.progvalve.repo
    assert isinstance(repo, SqliteRepository)
    return list(repo._connections)


@pytest.fixture
def faulty_store(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> Iterator[tuple[TestClient, Any]]:
    """A running app, and ``fail(pragma)`` applying a PRAGMA to every store connection."""
    app = create_app(make_settings(tmp_path, scene=False))
    pragmas: list[str] = []
    opened = db.open_connection

    def open_with_pragmas(url: str) -> sqlite3.Connection:
        conn = opened(url)
        for p in pragmas:
            conn.execute(p)
        return conn

    monkeypatch.setattr(db, "open_connection", open_with_pragmas)

    def fail(*statements: str) -> None:
        pragmas[:] = statements
        for conn in _connections(app):
            for p in statements:
                conn.execute(p)

    with TestClient(app) as c:
        yield c, fail


def _page_count(client: TestClient) -> int:
    conn = _connections(client.app)[0]
    return int(conn.execute("PRAGMA page_count").fetchone()[0])


def _writes(client: TestClient) -> dict[str, Any]:
    """A map upload, a run and a batch of 40 runs (more than the free space of a page)."""
    return {
        "upload": client.post("/api/flowmaps", files={"file": ("m.csv", DEFAULT_CSV)}),
        "run": client.post("/api/runs", json={**SHORT, "payload_kg": 1.5}),
        "batch": client.post(
            "/api/batches", json={"base": SHORT, "sweep": {"payload_kg": list(range(40))}}
        ),
    }


@pytest.mark.parametrize(
    ("kind", "status", "words"),
    [
        ("full", 507, "the disk is full"),
        ("read-only", 503, "read-only"),
    ],
)
def test_full_or_read_only_store_answers_5xx_json_and_stores_nothing(
    faulty_store: tuple[TestClient, Any], kind: str, status: int, words: str
) -> None:
    client, fail = faulty_store
    before = snapshot(client)
    if kind == "full":  # SQLite's own size cap: any write that needs a new page fails
        fail(f"PRAGMA max_page_count = {_page_count(client)}")
    else:
        fail("PRAGMA query_only = ON")
    for what, r in _writes(client).items():
        if kind == "full" and what == "run" and r.status_code == 202:
            continue  # one run's row may still fit in a page's free space, as on a real disk
        assert r.status_code == status, (what, r.text)
        assert words in r.json()["detail"], r.json()
    _healthy(client)
    fail("PRAGMA max_page_count = 1073741823", "PRAGMA query_only = OFF")
    after = snapshot(client)
    after["runs"] = [r for r in after["runs"] if r["payload_kg"] != 1.5]
    assert after == before  # nothing half-written
    conn = _connections(client.app)[0]
    assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    # room again: the same requests succeed
    assert {k: r.status_code for k, r in _writes(client).items()} == {
        "upload": 201,
        "run": 202,
        "batch": 202,
    }


def test_io_error_is_503_and_rolls_back(
    faulty_store: tuple[TestClient, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    client, _ = faulty_store
    before = snapshot(client)
    real_add = SqliteRepository.add_runs

    def add_then_fail(self: SqliteRepository, runs: Any, batch: Any = None) -> None:
        with self._tx() as c:  # the rows go in, then the disk fails before the commit
            c.execute("INSERT INTO meta (key, value) VALUES ('half', 'written')")
            raise sqlite3.OperationalError("disk I/O error")

    monkeypatch.setattr(SqliteRepository, "add_runs", add_then_fail)
    r = client.post("/api/batches", json={"sweep": {"payload_kg": [0, 5]}})
    assert r.status_code == 503 and "disk I/O error" in r.json()["detail"]
    assert r.headers["retry-after"]
    monkeypatch.setattr(SqliteRepository, "add_runs", real_add)
    assert snapshot(client) == before
    assert (
        _connections(client.app)[0]
        .execute("SELECT count(*) FROM meta WHERE key = 'half'")
        .fetchone()[0]
        == 0
    )


def test_full_disk_while_a_run_finishes_fails_the_run_with_the_reason(
    faulty_store: tuple[TestClient, Any],
) -> None:
    client, fail = faulty_store
    rid = client.post("/api/runs", json={"duration_s": 3.0}).json()["id"]
    deadline = time.monotonic() + 30
    while client.get(f"/api/runs/{rid}").json()["status"] != "running":
        assert time.monotonic() < deadline
        time.sleep(0.02)
    fail(f"PRAGMA max_page_count = {_page_count(client)}")  # the series will not fit
    run = wait_run(client, rid)
    assert run["status"] == "failed"
    assert "could not store the result" in run["error"] and "full" in run["error"]
    fail("PRAGMA max_page_count = 1073741823")
    assert client.get(f"/api/runs/{rid}/series").status_code == 404  # no half series
    _healthy(client)
