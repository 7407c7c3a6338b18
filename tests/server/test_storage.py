"""Store: schema version and migrations, WAL mode, database URLs, restart semantics."""

from __future__ import annotations

import dataclasses
import json
import sqlite3
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

import progvalve
from progvalve.config import RunConfig
from progvalve_server import db
from progvalve_server.config import Settings
from progvalve_server.main import create_app
from progvalve_server.storage import (
    RunOutcome,
    RunRecord,
    RunStatus,
    SqliteRepository,
    open_repository,
    utc_now,
)
from tests.server.conftest import SHORT, make_settings, wait_run
from tests.waiting import wait_status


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


def test_a_store_of_before_chart_maps_keeps_its_maps(tmp_path: Path) -> None:
    """Version 7 had no provenance column: its maps read back with none, and a map digitised
    from a chart keeps its provenance."""
    path = tmp_path / "v7.sqlite3"
    conn = sqlite3.connect(path, isolation_level=None)
    db.migrate(conn, target=7)
    conn.execute(
        "INSERT INTO flowmaps (id, name, sha256, source, csv, grid_json, warnings_json, "
        "comments_json, max_current_ma, created_at, kind) VALUES "
        "('fm-old', 'old', 'ab', 'upload', x'00', '{}', '[]', '[]', NULL, ?, 'catalogue')",
        (utc_now(),),
    )
    conn.close()
    repo = SqliteRepository(f"sqlite:///{path}")
    try:
        assert repo.get_flowmap("fm-old").provenance is None
        rec = dataclasses.replace(
            repo.get_flowmap("fm-old"), id="fm-chart", source="chart", provenance={"page": 2}
        )
        repo.add_flowmap(rec, b"csv")
        assert repo.get_flowmap("fm-chart").provenance == {"page": 2}
        assert [r.provenance for r in repo.list_flowmaps()] == [None, None]  # lists leave it out
    finally:
        repo.close()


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


def test_restart_requeues_interrupted_runs_up_to_the_attempt_limit(tmp_path: Path) -> None:
    settings = make_settings(tmp_path, max_attempts=2)
    repo = open_repository(settings.resolved_database_url)
    assert isinstance(repo, SqliteRepository)
    try:
        repo.add_runs(
            [
                dataclasses.replace(_stale_run("run-was-running", "running"), attempts=1),
                dataclasses.replace(_stale_run("run-gave-up", "running"), attempts=2),
                _stale_run("run-was-queued", "queued"),
            ]
        )
    finally:
        repo.close()
    with TestClient(create_app(settings)) as c:
        gave_up = c.get("/api/runs/run-gave-up").json()
        assert gave_up["status"] == "failed" and gave_up["error"] == "interrupted"
        assert gave_up["finished_at"] is not None
        assert gave_up["attempts"] == 2 and "limit is 2" in gave_up["note"]
        again = wait_run(c, "run-was-running")
        assert again["status"] == "done" and again["error"] is None
        assert again["attempts"] == 2
        assert "interrupted during attempt 1" in again["note"] and "queued again" in again["note"]
        done = wait_run(c, "run-was-queued")
        assert done["status"] == "done" and done["attempts"] == 1 and done["note"] is None
        assert (
            c.get("/api/runs/run-was-queued/series", params={"fields": "t_s"}).json()["length"] > 0
        )


def test_results_survive_restart(tmp_path: Path) -> None:
    settings = make_settings(tmp_path)
    with TestClient(create_app(settings)) as c:
        rid = c.post("/api/runs", json=SHORT).json()["id"]
        first = wait_run(c, rid)
        series = c.get(f"/api/runs/{rid}/series", params={"every": 50}).json()
        # a long run still running at shutdown goes back to the queue, as does a queued one
        long = c.post("/api/runs", json={"duration_s": 300}).json()["id"]
        queued = c.post("/api/runs", json={"duration_s": 300}).json()["id"]
        wait_status(c, f"/api/runs/{long}", 30, statuses=("running",))
    repo = open_repository(settings.resolved_database_url)
    try:
        stopped = repo.get_run(long)
        assert stopped.status == "queued" and stopped.error is None
        assert stopped.note is not None and "the service stopped" in stopped.note
        assert repo.get_run(queued).status == "queued"
        # keep the next start from running them
        for rid_ in (long, queued):
            repo.finish_run(rid_, RunOutcome("cancelled", None, "test", None), only_if="queued")
    finally:
        repo.close()
    with TestClient(create_app(settings)) as c:
        again = c.get(f"/api/runs/{rid}").json()
        assert again["metrics"] == first["metrics"]
        assert again["config"] == first["config"]
        assert c.get(f"/api/runs/{rid}/series", params={"every": 50}).json() == series


OLD_ANALYSIS_TABLES = (
    """CREATE TABLE IF NOT EXISTS calibrations (
        id TEXT PRIMARY KEY, status TEXT NOT NULL, request_json TEXT NOT NULL,
        result_json TEXT, error TEXT, created_at TEXT NOT NULL, finished_at TEXT)""",
    """CREATE TABLE IF NOT EXISTS tunings (
        id TEXT PRIMARY KEY, status TEXT NOT NULL, request_json TEXT NOT NULL,
        progress_json TEXT NOT NULL, result_json TEXT, error TEXT,
        created_at TEXT NOT NULL, finished_at TEXT)""",
)
"""The two tables as the previous release created them, outside the migrations."""


def test_a_store_of_the_previous_release_migrates_with_its_records(tmp_path: Path) -> None:
    settings = make_settings(tmp_path)
    url = settings.resolved_database_url
    conn = db.open_connection(url)
    try:
        assert db.migrate(conn, target=2) == 2
        for stmt in OLD_ANALYSIS_TABLES:
            conn.execute(stmt)
        conn.execute(
            "INSERT INTO calibrations VALUES ('cal-old', 'done', ?, ?, NULL, ?, ?)",
            (
                json.dumps({"run_ids": ["run-x"], "flowmap_id": None, "flowmap_sha256": "ab"}),
                json.dumps({"valves": [], "flowmap_ids": [None] * 5, "n_samples": 7}),
                utc_now(),
                utc_now(),
            ),
        )
        conn.execute(
            "INSERT INTO tunings VALUES ('tune-old', 'failed', ?, ?, NULL, 'interrupted', ?, ?)",
            (
                json.dumps({"max_evals": 3, "weights": {"tracking": 1.0}}),
                json.dumps({"evaluation": 1, "n": 3, "best_cost": 2.0, "history": [2.0]}),
                utc_now(),
                utc_now(),
            ),
        )
        conn.execute(
            "INSERT INTO runs (id, status, progress, config_json, created_at, flowmap_sha256, "
            "progvalve_version, seed) VALUES ('run-old', 'done', 1, '{}', ?, 'ab', '0', 0)",
            (utc_now(),),
        )
    finally:
        conn.close()
    repo = open_repository(url)
    try:
        assert repo.get_calibration("cal-old").result == {
            "valves": [],
            "flowmap_ids": [None] * 5,
            "n_samples": 7,
        }
        assert repo.get_tuning("tune-old").progress["history"] == [2.0]
        old = repo.get_run("run-old")
        assert old.attempts == 0 and old.note is None and old.final is None
    finally:
        repo.close()
    with TestClient(create_app(settings)) as c:
        cal = c.get("/api/calibrations/cal-old").json()
        assert cal["status"] == "done" and cal["n_samples"] == 7 and cal["run_ids"] == ["run-x"]
        tune = c.get("/api/tunings/tune-old").json()
        assert tune["status"] == "failed" and tune["history"] == [2.0]
        assert tune["progress"] == {"evaluation": 1, "n": 3, "best_cost": 2.0}
        assert c.get("/api/runs/run-old").json()["attempts"] == 0


def test_measurements_of_schema_6_keep_their_file_and_series(tmp_path: Path) -> None:
    from progvalve_server.worker import compress_series, load_series

    url = f"sqlite:///{tmp_path / 'store.sqlite3'}"
    conn = db.open_connection(url)
    series = {"t_s": [0.0, 0.002, 0.004], "q_rad": [0.1, 0.2, 0.3]}
    npz = compress_series({k: np.asarray(v) for k, v in series.items()})
    original = b"t_s,q_rad\n0,0.1\n"
    try:
        assert db.migrate(conn, target=6) == 6
        conn.execute(
            "INSERT INTO measurements (id, name, sha256, size_bytes, created_at, flowmap_id, "
            "max_current_ma, meta_json) VALUES ('ms-old', 'rig', 'ab', ?, ?, NULL, NULL, '{}')",
            (len(original), utc_now()),
        )
        conn.execute(  # the columns of schema 6, the original file in the middle
            "INSERT INTO measurement_data VALUES ('ms-old', ?, 'npz', 3, ?, ?)",
            (original, json.dumps(list(series)), npz),
        )
    finally:
        conn.close()
    repo = open_repository(url)
    try:
        assert repo.get_measurement("ms-old").name == "rig"
        assert repo.measurement_series_info("ms-old") == (3, ("t_s", "q_rad"))
        with repo.open_measurement_series("ms-old") as f:
            assert f is not None
            got = load_series(f.read())
        assert {k: v.tolist() for k, v in got.items()} == series
        assert repo.measurement_by_sha256("ab") is not None
        ro = sqlite3.connect(f"file:{tmp_path / 'store.sqlite3'}?mode=ro", uri=True)
        try:
            (kept,) = ro.execute("SELECT original FROM measurement_data").fetchone()
        finally:
            ro.close()
        assert bytes(kept) == original
        repo.delete_measurement("ms-old")  # the cascade still reaches the data
    finally:
        repo.close()
    conn = sqlite3.connect(tmp_path / "store.sqlite3")
    try:
        cols = [r[1] for r in conn.execute("PRAGMA table_info(measurement_data)")]
        assert cols[-2:] == ["series", "original"]
        assert conn.execute("SELECT count(*) FROM measurement_data").fetchone()[0] == 0
    finally:
        conn.close()


def test_runs_of_schema_7_get_their_valve_maps_as_a_field_of_their_own(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'store.sqlite3'}"
    conn = db.open_connection(url)
    ids = [None, "fm-cal-2", None, None, "fm-cal-5"]
    config = {**RunConfig(payload_kg=10.0).to_dict(), "valve_flowmap_ids": ids}
    try:
        assert db.migrate(conn, target=7) == 7
        for run_id, cfg in (("run-cal", config), ("run-plain", RunConfig().to_dict())):
            conn.execute(
                "INSERT INTO runs (id, status, progress, config_json, created_at, "
                "flowmap_sha256, progvalve_version, seed) VALUES (?, 'done', 1, ?, ?, 'ab', "
                "'0', 0)",
                (run_id, json.dumps(cfg), utc_now()),
            )
    finally:
        conn.close()
    repo = open_repository(url)
    try:
        cal, plain = repo.get_run("run-cal"), repo.get_run("run-plain")
        assert cal.valve_flowmap_ids == tuple(ids)
        assert "valve_flowmap_ids" not in cal.config  # the library's config, as stored now
        assert cal.run_config == RunConfig(payload_kg=10.0)
        assert plain.valve_flowmap_ids is None and plain.run_config == RunConfig()
    finally:
        repo.close()
