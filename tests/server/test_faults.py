"""Faults inside a running service: diverging simulations, failing job code, a killed worker
process, a full disk and a read-only or failing store. Each ends as a clear error or a failed
run with its reason; the service stays healthy and stores no half-written record."""

from __future__ import annotations

import asyncio
import contextlib
import os
import re
import signal
import socket
import sqlite3
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient

from progvalve_server import db, series_stream
from progvalve_server.main import create_app
from progvalve_server.storage import SqliteRepository
from progvalve_server.worker import load_series
from tests.server.conftest import (
    DEFAULT_CSV,
    SHORT,
    make_settings,
    snapshot,
    wait_live,
    wait_run,
)
from tests.server.jobtargets import non_finite_metrics, raise_error, unstorable_metrics
from tests.server.serverproc import ServerProcess, free_port, running_server, server_env
from tests.waiting import eventually, wait_status


def _healthy(client: TestClient) -> None:
    r = client.get("/api/health")
    assert r.status_code == 200 and r.json()["status"] == "ok"


# ------------------------------------------------------------------ diverging simulations


@pytest.mark.parametrize(
    ("config", "reason"),
    [
        # constant flow into the head and out of the rod: on the ideal model (no line reliefs)
        # the chamber pressure runs away
        (
            {"profile": "ideal", "flow_offset_lpm": [100, -100]},
            r"chamber pressure diverged beyond 10× supply at t",
        ),
        (
            {
                "profile": "ideal",
                "flow_offset_lpm": [100, -100],
                "dt_control_s": 0.01,
                "plant_substeps": 1,
            },
            r"chamber pressure diverged",
        ),
    ],
    ids=["flow-offset", "flow-offset-coarse-steps"],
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
        "/api/runs", json={"profile": "ideal", "duration_s": 2.0, "flow_offset_lpm": [100, -100]}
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


def _slow_workers(monkeypatch: pytest.MonkeyPatch) -> None:
    """Workers run the kernels uncompiled, so a run lasts seconds of wall time and can be
    caught running (compiled, a 600 s run ends in about a second)."""
    monkeypatch.setenv("NUMBA_DISABLE_JIT", "1")


@pytest.mark.slow
def test_killed_worker_process_fails_its_run_and_the_pool_recovers(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    _slow_workers(monkeypatch)
    app = create_app(make_settings(tmp_path, scene=False, workers=1))
    with TestClient(app) as c:
        rid = c.post("/api/runs", json={"duration_s": 60}).json()["id"]
        runner = app.state.progvalve.runner
        wait_live(c, rid)  # the worker is simulating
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


@pytest.mark.slow
def test_killed_worker_fails_only_its_own_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Two runs on two workers: kill -9 one worker; its run fails, the other ends done."""
    _slow_workers(monkeypatch)
    app = create_app(make_settings(tmp_path, scene=False, workers=2, prestart_workers=True))
    with TestClient(app) as c:
        long = {"duration_s": 600, "adaptation": {"flow_errors": "per_valve"}}
        ids = [c.post("/api/runs", json={**long, "seed": s}).json()["id"] for s in (1, 2)]
        runner = app.state.progvalve.runner
        for rid in ids:  # both workers are simulating
            wait_live(c, rid, 60)
        pids = runner.worker_pids()
        assert len(pids) == 2
        os.kill(pids[0], signal.SIGKILL)
        runs = eventually(  # the killed worker's run fails; the other one keeps running
            lambda: [c.get(f"/api/runs/{rid}").json() for rid in ids],
            30,
            until=lambda rs: any(r["status"] == "failed" for r in rs),
            what="the killed worker's run to fail",
        )
        failed = [r for r in runs if r["status"] == "failed"]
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
    wait_status(client, f"/api/runs/{rid}", 30, statuses=("running",))
    fail(f"PRAGMA max_page_count = {_page_count(client)}")  # the series will not fit
    run = wait_run(client, rid)
    assert run["status"] == "failed"
    assert "could not store the result" in run["error"] and "full" in run["error"]
    fail("PRAGMA max_page_count = 1073741823")
    assert client.get(f"/api/runs/{rid}/series").status_code == 404  # no half series
    _healthy(client)


# ------------------------------------------------------------------------- series memory


@pytest.fixture(scope="module")
def finished_run(run_client: TestClient) -> str:
    rid: str = run_client.post("/api/runs", json=SHORT).json()["id"]
    assert wait_run(run_client, rid)["status"] == "done"
    return rid


def test_an_oversized_series_request_is_refused_before_any_data_is_read(
    run_client: TestClient, finished_run: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    def untouchable(self: SqliteRepository, run_id: str) -> Any:
        raise AssertionError("the series data was read")

    monkeypatch.setattr(series_stream, "MAX_SERIES_VALUES", 1000)
    monkeypatch.setattr(SqliteRepository, "open_series", untouchable)
    monkeypatch.setattr(SqliteRepository, "get_series", untouchable)
    for path in ("series", "series.csv"):
        r = run_client.get(f"/api/runs/{finished_run}/{path}")
        assert r.status_code == 422, r.text
        assert "values requested, more than 1000" in r.json()["detail"][0]["msg"]


def test_streamed_series_equal_the_stored_arrays(run_client: TestClient, finished_run: str) -> None:
    app = run_client.app
    repo = app.state.progvalve.repo  # type: ignore[attr-defined]
    blob = repo.get_series(finished_run)
    stored = load_series(blob.data)
    js = run_client.get(f"/api/runs/{finished_run}/series", params={"every": 3}).json()
    assert js["fields"] == list(stored) and js["length"] == len(stored["t_s"][::3])
    for name, values in stored.items():
        assert js["columns"][name] == values[::3].tolist(), name
    csv = run_client.get(f"/api/runs/{finished_run}/series.csv", params={"fields": "t_s,e_rad"})
    lines = csv.text.splitlines()
    assert lines[0] == "t_s,e_rad" and len(lines) == 1 + len(stored["t_s"])
    t, e = (float(v) for v in lines[-1].split(","))
    assert t == pytest.approx(stored["t_s"][-1], rel=1e-8)
    assert e == pytest.approx(stored["e_rad"][-1], rel=1e-8, abs=1e-15)


def test_large_series_responses_beyond_the_slots_get_503(
    run_client: TestClient, finished_run: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(series_stream, "LARGE_SERIES_VALUES", 10)  # every response is large
    app = run_client.app
    slots = series_stream.ResponseSlots(1)
    monkeypatch.setattr(app.state, "series_slots", slots, raising=False)  # type: ignore[attr-defined]
    free = slots.take()  # another large response is being sent
    r = run_client.get(f"/api/runs/{finished_run}/series")
    assert r.status_code == 503, r.text
    assert int(r.headers["retry-after"]) > 0 and "large series responses" in r.json()["detail"]
    small = run_client.get(
        f"/api/runs/{finished_run}/series", params={"fields": "t_s", "every": 1000}
    )
    assert small.status_code == 200  # a small response needs no slot
    free()
    assert run_client.get(f"/api/runs/{finished_run}/series.csv").status_code == 200
    assert slots.in_use == 0  # freed when the response ended


def test_a_stream_frees_its_slot_when_the_client_goes_away() -> None:
    freed: list[str] = []

    def chunks() -> Iterator[bytes]:
        try:
            yield b"a"
            yield b"b"
        finally:
            freed.append("producer closed")

    async def partly_read() -> None:
        agen = series_stream.stream(chunks(), [lambda: freed.append("slot freed")])  # type: ignore[arg-type]
        assert await agen.__anext__() == b"a"
        await agen.aclose()  # what the server does when the client disconnects

    asyncio.run(partly_read())
    assert freed == ["producer closed", "slot freed"]


# --------------------------------------------------------------- slow clients, JSON 500


@pytest.fixture(scope="module")
def impatient_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    """A real server that gives a request head 1 s and a body 1 s."""
    tmp = tmp_path_factory.mktemp("impatient")
    env = server_env(
        PROGVALVE_REQUEST_HEAD_TIMEOUT_S="1",
        PROGVALVE_REQUEST_BODY_TIMEOUT_S="1",
        PROGVALVE_PRESTART_WORKERS="false",
        PROGVALVE_LOAD_DEFAULT_FLOWMAPS="false",
    )
    with running_server(tmp / "store", tmp / "server.log", env=env) as server:
        yield server


def _closed_by_server(sock: socket.socket, trickle: bytes = b"", every_s: float = 0.2) -> bool:
    """Send ``trickle`` a byte at a time; True once the server has closed the connection."""
    sock.settimeout(every_s)  # a deliberately slow client: the receive's timeout paces it
    pending = list(trickle)

    def step() -> bool:
        try:
            if pending:
                sock.send(bytes([pending.pop(0)]))
            data = sock.recv(65536)
        except TimeoutError:
            return False
        except (ConnectionResetError, BrokenPipeError):
            return True
        return data == b""

    # far beyond the 1 s limits: only a hang fails
    return eventually(step, 30.0, what="the server to close the connection", interval_s=0.0)


@pytest.mark.slow
def test_a_slow_request_head_is_cut_off(impatient_server: ServerProcess) -> None:
    port = impatient_server.port
    with socket.create_connection(("127.0.0.1", port)) as idle:  # sends nothing at all
        assert _closed_by_server(idle)
    with socket.create_connection(("127.0.0.1", port)) as slow:  # a header line, never ended
        slow.sendall(b"GET /api/health HTTP/1.1\r\nHost: 127.0.0.1\r\n")
        assert _closed_by_server(slow)
    with socket.create_connection(("127.0.0.1", port)) as trickling:  # a byte every 0.2 s
        assert _closed_by_server(trickling, b"GET /api/health HTTP/1.1\r\nX-Slow: " + b"a" * 200)
    assert httpx.get(f"{impatient_server.url}/api/health").status_code == 200


@pytest.mark.slow
def test_a_slow_request_body_is_cut_off(impatient_server: ServerProcess) -> None:
    with socket.create_connection(("127.0.0.1", impatient_server.port)) as sock:
        sock.sendall(
            b"POST /api/runs HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
            b'Content-Length: 1000\r\n\r\n{"duration_s": '
        )
        assert _closed_by_server(sock)
    runs = httpx.get(f"{impatient_server.url}/api/runs").json()
    assert runs == []  # the cut-off request stored nothing


@pytest.mark.slow
def test_a_prompt_client_on_a_kept_alive_connection_is_served(
    impatient_server: ServerProcess,
) -> None:
    with httpx.Client(base_url=impatient_server.url) as http:
        for _ in range(3):
            assert http.get("/api/health").status_code == 200
            time.sleep(0.5)  # a deliberately idle client, within the keep-alive time


@contextlib.contextmanager
def uvicorn_in_thread(app: Any, *, head_timeout_s: float, body_timeout_s: float) -> Iterator[int]:
    """``app`` under uvicorn in a thread of this process, with the service's request
    deadlines; yields its free port once it has started."""
    import threading

    import uvicorn

    from progvalve_server.limits import http_protocol

    port = free_port()
    config = uvicorn.Config(
        app,
        host="127.0.0.1",
        port=port,
        log_level="warning",
        http=http_protocol(head_timeout_s, body_timeout_s),
    )
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()

    def started() -> bool:
        assert thread.is_alive(), "uvicorn's thread ended"
        return bool(server.started)

    eventually(started, 30, what=f"uvicorn to start on port {port}")
    try:
        yield port
    finally:
        server.should_exit = True
        thread.join(timeout=30)


@pytest.fixture
def live_app(tmp_path: Path) -> Iterator[tuple[int, Any]]:
    """The app under uvicorn in this process (so a test can plant a bug), on a free port."""
    app = create_app(make_settings(tmp_path, scene=False))
    with uvicorn_in_thread(app, head_timeout_s=10.0, body_timeout_s=60.0) as port:
        yield port, app


def test_an_escaping_exception_is_a_json_500_and_the_connection_stays_usable(
    live_app: tuple[int, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    import http.client
    import json

    from progvalve_server import services

    def buggy(*args: Any, **kwargs: Any) -> Any:
        raise RuntimeError("a bug")

    monkeypatch.setattr(services, "create_run", buggy)
    port, _ = live_app
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    conn.request("POST", "/api/runs", body=b"{}", headers={"Content-Type": "application/json"})
    r = conn.getresponse()
    body = r.read()
    assert r.status == 500 and r.getheader("content-type") == "application/json"
    assert "internal error (RuntimeError) on POST /api/runs" in json.loads(body)["detail"]
    sock = conn.sock
    assert sock is not None
    conn.request("GET", "/api/health")  # the same kept-alive connection
    r = conn.getresponse()
    assert r.status == 200 and json.loads(r.read())["status"] == "ok"
    assert conn.sock is sock
    conn.close()


@pytest.mark.slow
def test_a_websocket_outlives_the_request_deadlines() -> None:
    """An upgraded connection (the 3D scene's) is not cut at the head or body deadline."""
    from websockets.sync.client import connect

    async def echo(scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] == "lifespan":
            while (await receive())["type"] != "lifespan.shutdown":
                await send({"type": "lifespan.startup.complete"})
            await send({"type": "lifespan.shutdown.complete"})
            return
        assert scope["type"] == "websocket"
        while True:
            message = await receive()
            if message["type"] == "websocket.connect":
                await send({"type": "websocket.accept"})
            elif message["type"] == "websocket.receive":
                await send({"type": "websocket.send", "text": message.get("text", "")})
            else:
                return

    with (
        uvicorn_in_thread(echo, head_timeout_s=0.5, body_timeout_s=0.5) as port,
        connect(f"ws://127.0.0.1:{port}/", open_timeout=10) as ws,
    ):
        for _ in range(3):
            time.sleep(0.6)  # a deliberately idle client, past both deadlines
            ws.send("still here")
            assert ws.recv(timeout=10) == "still here"
