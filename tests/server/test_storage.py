"""Store: schema version and migrations, WAL mode, database URLs, restart semantics."""

from __future__ import annotations

import sqlite3
import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

import progvalve
from server import db
from server.config import Settings
from server.main import create_app
from server.storage import (
    RunOutcome,
    RunRecord,
    RunStatus,
    SqliteRepository,
    open_repository,
    utc_now,
)
from tests.server.conftest import SHORT, make_settings, wait_run


def test_fresh_store_is_current_and_wal(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'x' / 'store.sqlite3'}"
    conn = db.connect(url)
    try:
        assert db.schema_version(conn) == db.SCHEMA_VERSION
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    finally:
        conn.close()
    conn = db.connect(url)  # reopening migrates nothing
    try:
        assert db.schema_version(conn) == db.SCHEMA_VERSION
    finally:
        conn.close()


def test_older_store_is_migrated(tmp_path: Path) -> None:
    path = tmp_path / "old.sqlite3"
    conn = sqlite3.connect(path, isolation_level=None)
    db.migrate(conn, target=1)
    conn.execute("INSERT INTO meta (key, value) VALUES ('k', 'v')")
    conn.close()
    conn = db.connect(f"sqlite:///{path}")
    try:
        assert db.schema_version(conn) == db.SCHEMA_VERSION
        assert conn.execute("SELECT value FROM meta WHERE key = 'k'").fetchone()[0] == "v"
        names = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='index'")}
        assert "runs_status" in names
    finally:
        conn.close()


def test_newer_store_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "new.sqlite3"
    conn = db.connect(f"sqlite:///{path}")
    conn.execute("UPDATE schema_version SET version = ?", (db.SCHEMA_VERSION + 1,))
    conn.close()
    with pytest.raises(db.SchemaTooNewError, match="newer"):
        db.connect(f"sqlite:///{path}").close()


def test_database_urls(tmp_path: Path) -> None:
    with pytest.raises(db.UnsupportedDatabaseError, match="only sqlite"):
        open_repository("postgresql://user@localhost/progvalve")
    with pytest.raises(db.UnsupportedDatabaseError):
        db.sqlite_path("sqlite:///")
    s = Settings(data_dir=tmp_path)
    assert s.resolved_database_url == f"sqlite:///{(tmp_path / 'progvalve.sqlite3').resolve()}"
    assert Settings(database_url="sqlite:///a.db").resolved_database_url == "sqlite:///a.db"


def test_settings_from_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("PROGVALVE_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("PROGVALVE_WORKERS", "3")
    monkeypatch.setenv("PROGVALVE_MAX_UPLOAD_BYTES", "1000")
    s = Settings()
    assert (s.data_dir, s.workers, s.max_upload_bytes) == (tmp_path, 3, 1000)
    assert Settings().port == 8000 and Settings().host == "127.0.0.1"


def _stale_run(run_id: str, status: RunStatus) -> RunRecord:
    cfg = progvalve.RunConfig.from_dict(SHORT)
    return RunRecord(
        id=run_id,
        status=status,
        progress=0.3 if status == "running" else 0.0,
        config=cfg.to_dict(),
        created_at=utc_now(),
        flowmap_id=None,
        flowmap_sha256="0" * 64,
        progvalve_version=progvalve.__version__,
        seed=0,
        started_at=utc_now() if status == "running" else None,
    )


def test_restart_requeues_queued_and_fails_running(tmp_path: Path) -> None:
    settings = make_settings(tmp_path)
    repo = open_repository(settings.resolved_database_url)
    assert isinstance(repo, SqliteRepository)
    try:
        repo.add_runs(
            [_stale_run("run-was-running", "running"), _stale_run("run-was-queued", "queued")]
        )
    finally:
        repo.close()
    with TestClient(create_app(settings)) as c:
        run = c.get("/api/runs/run-was-running").json()
        assert run["status"] == "failed"
        assert run["error"] == "interrupted"
        assert run["finished_at"] is not None
        done = wait_run(c, "run-was-queued")
        assert done["status"] == "done"
        assert (
            c.get("/api/runs/run-was-queued/series", params={"fields": "t_s"}).json()["length"] > 0
        )


def test_results_survive_restart(tmp_path: Path) -> None:
    settings = make_settings(tmp_path)
    with TestClient(create_app(settings)) as c:
        rid = c.post("/api/runs", json=SHORT).json()["id"]
        first = wait_run(c, rid)
        series = c.get(f"/api/runs/{rid}/series", params={"every": 50}).json()
        # a long run still running at shutdown ends "interrupted", a queued one stays queued
        long = c.post("/api/runs", json={"duration_s": 300}).json()["id"]
        queued = c.post("/api/runs", json={"duration_s": 300}).json()["id"]
        deadline = time.monotonic() + 30
        while c.get(f"/api/runs/{long}").json()["status"] != "running":
            assert time.monotonic() < deadline
            time.sleep(0.02)
    repo = open_repository(settings.resolved_database_url)
    try:
        assert repo.get_run(long).status == "failed"
        assert repo.get_run(long).error == "interrupted"
        assert repo.get_run(queued).status == "queued"
        # keep the next start from running it
        repo.finish_run(queued, RunOutcome("cancelled", None, "test", None), only_if="queued")
    finally:
        repo.close()
    with TestClient(create_app(settings)) as c:
        again = c.get(f"/api/runs/{rid}").json()
        assert again["metrics"] == first["metrics"]
        assert again["config"] == first["config"]
        assert c.get(f"/api/runs/{rid}/series", params={"every": 50}).json() == series
