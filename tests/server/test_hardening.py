"""The service's hardening, each item through a real ``progvalve serve``: the cost bound of a
run config and the store quota, streamed MAT-files, the Host check (DNS rebinding), one
server per data directory, formula cells of stored flow-map CSVs, slow readers, unknown
settings, measured logs of overlong lines or too many columns, and bad request bodies.
"""

from __future__ import annotations

import io
import json
import socket
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import scipy.io

from progvalve.sim import SERIES_NAMES
from progvalve_server.matfile import mat_name
from tests.server.conftest import DEFAULT_CSV
from tests.server.conftest import wait_run as server_wait_run
from tests.server.serverproc import (
    ServerProcess,
    free_port,
    running_server,
    serve_command,
    server_env,
)
from tests.waiting import eventually

LONG_RUN = {"controller": "arc", "payload_kg": 25, "duration_s": 20}
"""20 001 samples of every series: a large series response (over 250 000 values)."""


def wait_run(api: httpx.Client, run_id: str, timeout_s: float = 600.0) -> dict[str, Any]:
    """The finished run (a bound for a hang: a cold server compiles first)."""
    return server_wait_run(api, run_id, timeout_s)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    """One large series response at a time, and a response left unread for 2 s in all is
    cut off."""
    data_dir = tmp_path_factory.mktemp("hardening")
    env = server_env(
        PROGVALVE_WORKERS="1", PROGVALVE_MAX_LARGE_SERIES="1", PROGVALVE_SEND_TIMEOUT_S="2"
    )
    with running_server(data_dir, data_dir / "server.log", env=env) as proc:
        yield proc


@pytest.fixture(scope="module")
def api(server: ServerProcess) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.url, timeout=60.0) as c:
        yield c


@pytest.fixture(scope="module")
def long_run(api: httpx.Client) -> dict[str, Any]:
    r = api.post("/api/runs", json=LONG_RUN)
    assert r.status_code == 202, r.text
    run = wait_run(api, r.json()["id"])
    assert run["status"] == "done", run
    return run


# ------------------------------------------------------------------ cost bound, bodies


def test_a_config_that_would_log_too_much_is_refused_before_202(api: httpx.Client) -> None:
    before = api.get("/api/runs").json()
    r = api.post("/api/runs", json={"duration_s": 600, "dt_control_s": 1e-4, "log_every": 1})
    assert r.status_code == 422
    item = r.json()["detail"][0]
    assert item["loc"] == ["body", "dt_control_s"] and item["field"] == "dt_control_s"
    assert (
        f"{6_000_001 * len(SERIES_NAMES):,} values" in item["msg"] and "30,000,000" in item["msg"]
    )
    least = next(k for k in range(1, 100) if (6_000_000 // k + 1) * len(SERIES_NAMES) <= 30_000_000)
    assert f"log_every to at least {least}" in item["msg"]
    # thinned, it logs few enough values, but on four RK4 steps a sample still takes too many
    # plant steps
    body = {"duration_s": 600, "dt_control_s": 1e-4, "log_every": 10, "plant_integrator": "rk4"}
    r = api.post("/api/runs", json=body)
    assert r.status_code == 422
    assert "24,000,000 plant steps" in r.json()["detail"][0]["msg"]
    r = api.post("/api/runs", json={"duration_s": 12, "plant_substeps": 1000})
    assert r.json()["detail"][0]["field"] == "plant_substeps"
    # a batch: every expanded run is checked, the one over the bound is named
    r = api.post(
        "/api/batches",
        json={"base": {"dt_control_s": 1e-4, "duration_s": 100}, "sweep": {"log_every": [1, 8]}},
    )
    assert r.status_code == 422, r.text
    item = r.json()["detail"][0]
    assert item["loc"] == ["body", "base", "dt_control_s"]
    assert "run 0 of the batch: log_every = 1" in item["msg"]
    assert api.get("/api/runs").json() == before  # nothing was stored


def test_zero_duration_gets_the_greater_than_zero_message(api: httpx.Client) -> None:
    for value in (0, -1):
        r = api.post("/api/runs", json={"duration_s": value})
        assert r.status_code == 422
        msg = r.json()["detail"][0]["msg"]
        assert "must be > 0 s" in msg and "at most 600 s" in msg and "3600" not in msg


def test_a_utf16_json_body_is_refused(api: httpx.Client) -> None:
    body = json.dumps({"duration_s": 1.0, "name": "utf16"})
    for encoding in ("utf-16", "utf-16-le", "utf-32"):
        r = api.post(
            "/api/runs",
            content=body.encode(encoding),
            headers={"Content-Type": "application/json"},
        )
        assert r.status_code == 422, (encoding, r.text)
        assert "UTF-8" in r.json()["detail"][0]["msg"]
    assert all(run.get("name") != "utf16" for run in api.get("/api/runs").json())
    ok = api.post("/api/runs", content=body.encode(), headers={"Content-Type": "application/json"})
    assert ok.status_code == 202


# ---------------------------------------------------------------------- the .mat export


def test_series_mat_reads_back_equal_to_the_stored_series(
    api: httpx.Client, long_run: dict[str, Any]
) -> None:
    rid = long_run["id"]
    r = api.get(f"/api/runs/{rid}/series.mat")
    assert r.status_code == 200 and r.headers["content-type"] == "application/x-matlab-data"
    mat = scipy.io.loadmat(io.BytesIO(r.content))
    js = api.get(f"/api/runs/{rid}/series").json()
    assert js["length"] == 20_001 and js["fields"] == list(SERIES_NAMES)
    for name in js["fields"]:
        column = np.array(js["columns"][name], dtype=float)
        assert mat[mat_name(name)].shape == (20_001, 1), name
        np.testing.assert_array_equal(mat[mat_name(name)][:, 0], column)
    assert json.loads(str(mat["config_json"][0]))["duration_s"] == 20
    assert str(mat["run_id"][0]) == rid
    # thinned and a few fields, as the JSON route does
    r = api.get(f"/api/runs/{rid}/series.mat", params={"fields": "t_s,p1_pa,mode", "every": 7})
    mat = scipy.io.loadmat(io.BytesIO(r.content))
    js = api.get(f"/api/runs/{rid}/series", params={"fields": "t_s,p1_pa,mode", "every": 7})
    for name in ("t_s", "p1_pa", "mode"):
        np.testing.assert_array_equal(mat[name][:, 0], js.json()["columns"][name])
    assert "q_rad" not in mat
    bad = api.get(f"/api/runs/{rid}/series.mat", params={"fields": "nope"})
    assert bad.status_code == 422


def test_measurement_mat_reads_back_equal_to_its_series(api: httpx.Client) -> None:
    from progvalve import simulate
    from progvalve.measured_log import write_measured_log

    res = simulate({"controller": "arc", "duration_s": 2.0, "payload_kg": 10})
    buf = io.StringIO()
    write_measured_log(res, buf, rate_hz=500.0)
    r = api.post("/api/measurements", files={"file": ("rig.csv", buf.getvalue().encode())})
    assert r.status_code == 201, r.text
    mid = r.json()["id"]
    mat = scipy.io.loadmat(io.BytesIO(api.get(f"/api/measurements/{mid}/series.mat").content))
    js = api.get(f"/api/measurements/{mid}/series").json()
    for name in js["fields"]:
        np.testing.assert_array_equal(mat[name][:, 0], js["columns"][name])
    assert str(mat["measurement_id"][0]) == mid


# ------------------------------------------------------------------------ Host (rebinding)


def _raw(port: int, request: bytes) -> bytes:
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(request)
        out = b""
        while b"\r\n\r\n" not in out:
            chunk = s.recv(65536)
            if not chunk:
                break
            out += chunk
        return out


def test_a_rebound_host_name_is_refused_on_every_route(
    api: httpx.Client, server: ServerProcess, long_run: dict[str, Any]
) -> None:
    evil = f"evil.example:{server.port}"
    before = api.get("/api/runs").json()
    for method, path in (("GET", "/api/runs"), ("GET", "/"), ("GET", "/docs")):
        r = api.request(method, path, headers={"Host": evil})
        assert r.status_code == 421, (path, r.text)
        assert "evil.example" in r.json()["detail"]
        assert r.headers["x-content-type-options"] == "nosniff"
    # what a page on the rebound name would send: its own origin, which matches the Host
    r = api.post(
        "/api/runs",
        json={"duration_s": 1},
        headers={"Host": evil, "Origin": f"http://{evil}", "Sec-Fetch-Site": "same-origin"},
    )
    assert r.status_code == 421
    assert api.delete(f"/api/runs/{before[0]['id']}", headers={"Host": evil}).status_code == 421
    assert api.get("/api/runs").json() == before
    # the 3D scene's websocket is refused before the handshake
    head = _raw(
        server.port,
        f"GET /viser HTTP/1.1\r\nHost: {evil}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
        f"Origin: http://{evil}\r\n\r\n".encode(),
    )
    assert head.split(b"\r\n", 1)[0].split()[1] in (b"421", b"403"), head
    # the loopback names are this server's own
    for host in (f"localhost:{server.port}", f"127.0.0.1:{server.port}", "127.0.0.5", "[::1]"):
        assert api.get("/api/health", headers={"Host": host}).status_code == 200, host
    assert _raw(server.port, b"GET /api/health HTTP/1.0\r\n\r\n").split()[1] == b"421"


# ----------------------------------------------------------------- stored CSV formulas


def test_stored_flowmap_csv_comes_back_with_its_formulas_neutralised(api: httpx.Client) -> None:
    rows = [
        line.replace(",", ";").replace(".", ",")
        for line in DEFAULT_CSV.decode().splitlines()
        if line and not line.startswith("#")
    ]
    text = "\n".join(
        [
            "# catalogue; =cmd|' /C calc'!A0",
            rows[0] + ";@SUM(1+1)",
            *(
                row + (';=HYPERLINK("http://evil.example")' if i == 0 else ";-1,5")
                for i, row in enumerate(rows[1:])
            ),
        ]
    )
    r = api.post("/api/flowmaps", files={"file": ("semi.csv", text.encode())})
    assert r.status_code == 201, r.text
    fm = r.json()
    out = api.get(f"/api/flowmaps/{fm['id']}/csv").text
    lines = out.splitlines()
    assert lines[0] == "# catalogue; '=cmd|' /C calc'!A0"
    assert lines[1].endswith(";'@SUM(1+1)")
    assert lines[2].endswith(';\'=HYPERLINK("http://evil.example")')
    assert lines[3].endswith(";-1,5")  # a number stays a number
    assert out.replace("'=", "=").replace("'@", "@") == text + "\n" * text.endswith("\n")
    # the neutralised file reads as the same map
    again = api.post("/api/flowmaps", files={"file": ("again.csv", out.encode())}).json()
    assert again["grid"] == fm["grid"]
    # a map without such cells comes back byte for byte
    plain = next(m for m in api.get("/api/flowmaps").json() if m["source"] == "default")
    body = api.get(f"/api/flowmaps/{plain['id']}/csv").content
    assert body == DEFAULT_CSV or b"'" not in body


# ------------------------------------------------------------------------ measured logs


def test_a_log_of_one_long_line_or_many_columns_is_refused_before_parsing(
    api: httpx.Client,
) -> None:
    one_line = b"t_s,q_rad,p1_bar,p2_bar" + b",0.5" * 12_000_000  # 48 MB on one line
    r = api.post("/api/measurements", files={"file": ("long.csv", one_line)})
    assert r.status_code == 422, r.text[:300]
    item = r.json()["detail"][0]
    assert item["line"] == 1 and "PROGVALVE_MAX_LOG_LINE_BYTES" in item["msg"]
    wide = b"# rig A\nt_s" + b",x" * 2000 + b"\n0" + b",1" * 2000 + b"\n"
    r = api.post("/api/measurements", files={"file": ("wide.csv", wide)})
    assert r.status_code == 422
    item = r.json()["detail"][0]
    assert item["line"] == 2 and "2,001 columns" in item["msg"]
    later = b"t_s,q_rad\n0,1\n" + b"1" * 70_000 + b"\n"
    r = api.post("/api/measurements", files={"file": ("later.csv", later)})
    assert r.json()["detail"][0]["line"] == 3
    assert all(
        m["name"] not in ("long", "wide", "later") for m in api.get("/api/measurements").json()
    )


# ----------------------------------------------------------------------- slow readers


def test_a_client_that_reads_nothing_loses_its_large_response_slot(
    api: httpx.Client, server: ServerProcess, long_run: dict[str, Any]
) -> None:
    path = f"/api/runs/{long_run['id']}/series"
    with socket.socket() as slow:
        slow.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        slow.connect(("127.0.0.1", server.port))
        slow.sendall(f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n".encode())
        slow.settimeout(60)
        assert slow.recv(12) == b"HTTP/1.1 200"  # its response began: it holds the one slot
        assert api.get(path).status_code == 503
        r = eventually(  # until its send deadline frees the slot
            lambda: api.get(path),
            60.0,
            what="the large-response slot to be freed",
            until=lambda r: r.status_code != 503,
        )
        assert r.status_code == 200 and r.json()["length"] == 20_001
        slow.settimeout(30)
        got, closed = 0, False
        try:
            while chunk := slow.recv(1 << 20):
                got += len(chunk)
            closed = True
        except (ConnectionResetError, TimeoutError):
            closed = True
        assert closed and got < len(r.content), "the slow client got the whole response"


# ----------------------------------------------------------------- quota, data dir, env


def test_the_store_quota_refuses_writes_that_do_not_fit(tmp_path: Path) -> None:
    env = server_env(
        PROGVALVE_WORKERS="1",
        PROGVALVE_MAX_STORE_BYTES=str(3 * 1024 * 1024),
        PROGVALVE_ALLOWED_HOSTS="progvalve.example",
    )
    with (
        running_server(tmp_path, tmp_path / "server.log", env=env) as srv,
        httpx.Client(base_url=srv.url, timeout=60.0) as api,
    ):
        assert api.get("/api/health", headers={"Host": "progvalve.example"}).status_code == 200
        padded = b"".join(b"# %07d padding of a catalogue's notes\n" % i for i in range(25_000))
        big = api.post("/api/flowmaps", files={"file": ("big.csv", padded + DEFAULT_CSV)})
        assert big.status_code == 201, big.text
        listed = api.get("/api/flowmaps").json()
        # a run's series take at most 8 bytes × samples × series: 4.6 MB for 12 s
        r = api.post("/api/runs", json={"duration_s": 12})
        assert r.status_code == 413
        assert "whole store quota" in r.json()["detail"]
        r = api.post("/api/runs", json={"duration_s": 6})  # 2.3 MB: fits alone, not beside
        assert r.status_code == 507, r.text
        assert "PROGVALVE_MAX_STORE_BYTES" in r.json()["detail"]
        r = api.post("/api/batches", json={"base": {"duration_s": 3}, "sweep": {"seed": [1, 2]}})
        assert r.status_code == 507 and "batch's 2 runs" in r.json()["detail"]
        more = api.post(
            "/api/flowmaps", files={"file": ("more.csv", b"#x\n" + padded + DEFAULT_CSV)}
        )
        assert more.status_code == 507
        assert api.get("/api/runs").json() == [] and api.get("/api/flowmaps").json() == listed
        # deleting frees the room at once
        assert api.delete(f"/api/flowmaps/{big.json()['id']}").status_code == 204
        r = api.post("/api/runs", json={"duration_s": 6})
        assert r.status_code == 202, r.text
        assert wait_run(api, r.json()["id"])["status"] == "done"


def test_a_second_server_on_the_same_data_dir_exits_naming_the_first(tmp_path: Path) -> None:
    first = ServerProcess(tmp_path, tmp_path / "first.log")
    try:
        first.wait_healthy()
        lock = json.loads((tmp_path / "progvalve.lock").read_text())
        assert lock["pid"] == first.proc.pid and lock["port"] == first.port
        second = subprocess.run(
            serve_command(free_port(), tmp_path),
            env=server_env(),
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert second.returncode != 0
        assert f"PID {first.proc.pid}" in second.stderr
        assert f":{first.port}" in second.stderr
        assert httpx.get(f"{first.url}/api/health").status_code == 200  # undisturbed
        first.kill9()  # a stale lock file is left behind
    finally:
        first.stop()
    assert (tmp_path / "progvalve.lock").exists()
    with running_server(tmp_path, tmp_path / "third.log") as third:
        assert httpx.get(f"{third.url}/api/health").status_code == 200
        assert json.loads((tmp_path / "progvalve.lock").read_text())["pid"] == third.proc.pid


def test_unknown_settings_warn_and_a_secret_like_one_stops_the_start(tmp_path: Path) -> None:
    env = server_env(PROGVALVE_WORKER="3", PROGVALVE_PRESTART_WORKERS="false")
    with running_server(tmp_path / "a", tmp_path / "a.log", env=env):
        pass
    text = (tmp_path / "a.log").read_text()
    assert "PROGVALVE_WORKER is not a progvalve setting" in text
    assert "did you mean PROGVALVE_WORKERS?" in text
    proc = subprocess.run(
        serve_command(free_port(), tmp_path / "b"),
        env=server_env(PROGVALVE_TOKEN="s3cret"),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode != 0
    assert "PROGVALVE_TOKEN" in proc.stderr and "PROGVALVE_API_TOKEN" in proc.stderr
    assert "s3cret" not in proc.stderr
    assert not (tmp_path / "b" / "progvalve.sqlite3").exists()
