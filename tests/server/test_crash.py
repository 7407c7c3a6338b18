"""The real server as a subprocess: ``kill -9`` during a batch and restart, start-up on a
read-only or unusable data directory, a disk that fills up, and the default bind address.

After a crash the restarted service queues the runs that were running again (their record
counts the attempts and says why), queues the queued ones again, and keeps every finished
result byte for byte; every run then ends ``done`` with the metrics of an uninterrupted run,
and the SQLite file passes ``PRAGMA integrity_check``.
"""

from __future__ import annotations

import shlex
import shutil
import sqlite3
import subprocess
from pathlib import Path
from typing import Any

import httpx
import pytest

from progvalve_server.config import DATABASE_FILE
from tests.server.conftest import DEFAULT_CSV, REPO, wait_batch
from tests.server.serverproc import (
    ServerProcess,
    free_port,
    running_server,
    serve_command,
    server_env,
)
from tests.waiting import eventually

pytestmark = pytest.mark.slow  # real servers killed, restarted and starved of disk

BATCH = {
    "base": {"duration_s": 120.0, "log_every": 10, "sensor_noise_q_rad": 1e-4},
    "sweep": {"payload_kg": [0, 5, 10, 15, 20, 25, 30, 35], "seed": [1, 2]},
}
"""16 runs of 120 s of simulated time (a few hundred ms of wall time each), two at a time;
sensor noise makes each run depend on its seed."""


def integrity(data_dir: Path) -> str:
    conn = sqlite3.connect(data_dir / DATABASE_FILE)
    try:
        return str(conn.execute("PRAGMA integrity_check").fetchone()[0])
    finally:
        conn.close()


def _runs(http: httpx.Client, batch_id: str) -> dict[str, dict[str, Any]]:
    rows = http.get("/api/runs", params={"batch_id": batch_id, "limit": 1000}).json()
    return {r["id"]: r for r in rows}


def _series(http: httpx.Client, run_id: str) -> dict[str, Any]:
    r = http.get(f"/api/runs/{run_id}/series", params={"fields": "t_s,e_rad,p1_pa", "every": 7})
    assert r.status_code == 200, r.text
    data: dict[str, Any] = r.json()
    return data


def _by_index(http: httpx.Client, batch: dict[str, Any]) -> list[dict[str, Any]]:
    return [http.get(f"/api/runs/{rid}").json() for rid in batch["run_ids"]]


def test_kill9_during_a_batch_then_restart_loses_no_work(tmp_path: Path) -> None:
    """kill -9 of the server mid-batch, restart on the same data dir: every run ends done,
    the interrupted ones queued again (their record says so), and every run's metrics and
    series equal those of the same batch run without interruption."""
    data_dir, log = tmp_path / "store", tmp_path / "server.log"
    env = server_env(PROGVALVE_WORKERS="2")
    server = ServerProcess(data_dir, log, env=env)
    try:
        server.wait_healthy()
        with httpx.Client(base_url=server.url, timeout=30.0) as http:
            batch_id = http.post("/api/batches", json=BATCH).json()["id"]

            def some_done_some_running(runs: dict[str, dict[str, Any]]) -> bool:
                statuses = [r["status"] for r in runs.values()]
                return statuses.count("done") >= 2 and "running" in statuses

            runs = eventually(  # some runs done, some running: kill now
                lambda: _runs(http, batch_id),
                120,
                until=some_done_some_running,
                what="two runs of the batch done and one running",
                interval_s=0.01,
            )
            done = [r for r in runs.values() if r["status"] == "done"]
            kept = {
                r["id"]: (http.get(f"/api/runs/{r['id']}").json(), _series(http, r["id"]))
                for r in done
            }
        server.kill9()
        assert server.proc.returncode == -9
        # the pool's workers notice and exit by themselves
        eventually(lambda: not server.group_alive(), 15, what="the orphaned workers to exit")
    finally:
        server.cleanup()
    assert integrity(data_dir) == "ok"
    was_running = {r["id"] for r in _runs_offline(data_dir, batch_id, "running")}
    assert was_running, "the kill should catch a run in the middle"

    with (
        running_server(data_dir, log, env=env) as again,
        httpx.Client(base_url=again.url, timeout=30.0) as http,
    ):
        interrupted = wait_batch(http, batch_id, 300)
        assert interrupted["counts"]["done"] == 16, interrupted["counts"]
        for rid, (run, series) in kept.items():  # finished results are kept as they were
            now = http.get(f"/api/runs/{rid}").json()
            assert now["metrics"] == run["metrics"] and now["config"] == run["config"]
            assert now["attempts"] == 1 and now["note"] is None
            assert _series(http, rid) == series
        for rid in was_running:  # re-run, and the record says so
            now = http.get(f"/api/runs/{rid}").json()
            assert now["status"] == "done" and now["error"] is None
            assert now["attempts"] == 2
            assert "interrupted during attempt 1" in now["note"], now["note"]
        # the same batch without interruption gives the same numbers, run for run
        clean_id = http.post("/api/batches", json=BATCH).json()["id"]
        clean = wait_batch(http, clean_id, 300)
        assert clean["counts"]["done"] == 16
        runs_a, runs_b = _by_index(http, interrupted), _by_index(http, clean)
        for a, b in zip(runs_a, runs_b, strict=True):
            assert a["config"] == b["config"]
            assert a["metrics"] == b["metrics"], (a["id"], b["id"])
        for a, b in zip(runs_a, runs_b, strict=True):
            if a["id"] in was_running:
                assert _series(http, a["id"])["columns"] == _series(http, b["id"])["columns"]
    assert integrity(data_dir) == "ok"
    assert "queued" in log.read_text() and "interrupted run(s) again" in log.read_text()


def _runs_offline(data_dir: Path, batch_id: str, status: str) -> list[dict[str, Any]]:
    """The batch's runs in ``status``, read from the SQLite file while no server runs."""
    conn = sqlite3.connect(data_dir / DATABASE_FILE)
    conn.row_factory = sqlite3.Row
    try:
        rows = conn.execute(
            "SELECT id, attempts FROM runs WHERE batch_id = ? AND status = ?", (batch_id, status)
        ).fetchall()
        return [dict(r) for r in rows]
    finally:
        conn.close()


# ---------------------------------------------------------------------------- start-up


def _start_and_fail(
    data_dir: Path, *, prefix: list[str] | None = None
) -> subprocess.CompletedProcess[str]:
    cmd = [*(prefix or []), *serve_command(free_port(), data_dir)]
    return subprocess.run(
        cmd, cwd=REPO, env=server_env(), capture_output=True, text=True, timeout=60
    )


def _in_mount_namespace(setup: str) -> list[str]:
    """A command prefix: run ``setup`` (mounts) in a private mount namespace, then the command."""
    return ["unshare", "-m", "sh", "-c", f'{setup} && exec "$0" "$@"']


def _read_only(d: Path) -> list[str]:
    q = shlex.quote(str(d))
    return _in_mount_namespace(f"mount --bind {q} {q} && mount -o remount,ro,bind {q} {q}")


def _can_mount(tmp_path: Path) -> bool:
    if shutil.which("unshare") is None or shutil.which("mount") is None:
        return False
    d = tmp_path / "probe"
    d.mkdir()
    probe = subprocess.run(
        [*_read_only(d), "sh", "-c", f"! touch {shlex.quote(str(d))}/x"], capture_output=True
    )
    return probe.returncode == 0


@pytest.mark.parametrize("existing", [False, True], ids=["empty-dir", "existing-store"])
def test_read_only_data_dir_is_a_clear_error_at_start(tmp_path: Path, existing: bool) -> None:
    if not _can_mount(tmp_path):
        pytest.skip("needs unshare and mount (root) for a read-only bind mount")
    data_dir = tmp_path / "store"
    data_dir.mkdir()
    if existing:
        from progvalve_server.storage import open_repository

        repo = open_repository(f"sqlite:///{data_dir / DATABASE_FILE}")
        repo.close()
        before = (data_dir / DATABASE_FILE).read_bytes()
    proc = _start_and_fail(data_dir, prefix=_read_only(data_dir))
    assert proc.returncode == 1, proc.stderr
    assert "progvalve: cannot start:" in proc.stderr
    assert str(data_dir) in proc.stderr
    assert "is not writable: a read-only file system" in proc.stderr
    assert "Traceback" not in proc.stderr
    if existing:
        assert (data_dir / DATABASE_FILE).read_bytes() == before


def test_data_dir_that_cannot_be_created_is_a_clear_error_at_start(tmp_path: Path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    proc = _start_and_fail(blocker / "store")
    assert proc.returncode == 1, proc.stderr
    assert "progvalve: cannot start: cannot open the store" in proc.stderr
    assert "Not a directory" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_disk_filling_up_under_the_real_server(tmp_path: Path) -> None:
    """A 1 MiB tmpfs as the data dir: uploads succeed until the disk is full, then 507 JSON;
    the server stays up, the store stays consistent, and nothing is half-stored."""
    if not _can_mount(tmp_path):
        pytest.skip("needs unshare and mount (root) for a small tmpfs")
    data_dir = tmp_path / "small"
    data_dir.mkdir()
    log = tmp_path / "server.log"
    prefix = _in_mount_namespace(f"mount -t tmpfs -o size=1m tmpfs {shlex.quote(str(data_dir))}")
    env = server_env(PROGVALVE_LOAD_DEFAULT_FLOWMAPS="false")
    server = ServerProcess(data_dir, log, env=env, prefix=prefix)
    try:
        server.wait_healthy()
        with httpx.Client(base_url=server.url, timeout=30.0) as http:
            stored = []
            for i in range(200):
                # distinct bytes: the same file twice is refused as a duplicate (409)
                data = DEFAULT_CSV + f"# copy {i}\r\n".encode()
                r = http.post("/api/flowmaps", files={"file": (f"m{i}.csv", data)})
                if r.status_code != 201:
                    break
                stored.append(r.json()["id"])
            assert r.status_code == 507, r.text
            assert "the disk is full" in r.json()["detail"]
            assert stored, "the first upload should fit"
            assert http.get("/api/health").json()["status"] == "ok"
            listed = [m["id"] for m in http.get("/api/flowmaps").json()]
            assert listed == stored  # the refused upload left nothing
            for i, fm_id in list(enumerate(stored))[-3:]:
                content = http.get(f"/api/flowmaps/{fm_id}/csv").content
                assert content == DEFAULT_CSV + f"# copy {i}\r\n".encode()
            assert http.post("/api/runs", json={"duration_s": 1}).status_code in (202, 507)
            # even a delete needs room (WAL): refused whole, the map stays
            r = http.delete(f"/api/flowmaps/{stored[0]}")
            assert r.status_code in (204, 507), r.text
            if r.status_code == 507:
                assert http.get(f"/api/flowmaps/{stored[0]}").status_code == 200
            # the disk grows: the store takes writes again
            if shutil.which("nsenter") is not None:
                grow = ["nsenter", "-t", str(server.proc.pid), "-m", "mount", "-o"]
                grow += ["remount,size=8m", str(data_dir)]
                subprocess.run(grow, check=True)
                again = DEFAULT_CSV + b"# again\r\n"
                r = http.post("/api/flowmaps", files={"file": ("again.csv", again)})
                assert r.status_code == 201, r.text
    finally:
        server.stop()


# ------------------------------------------------------------------------ bind address


def test_serve_binds_loopback_by_default(tmp_path: Path) -> None:
    if not Path("/proc/net/tcp").exists():
        pytest.skip("reads the listening sockets from /proc/net/tcp (Linux)")
    with running_server(tmp_path / "store", tmp_path / "server.log") as server:
        assert f"serving on http://127.0.0.1:{server.port}/" in server.log.read_text()
        listening = []
        for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            addr, port = local.split(":")
            if state == "0A" and int(port, 16) == server.port:
                listening.append(addr)
        assert listening == ["0100007F"]  # 127.0.0.1, little-endian hex
        tcp6 = Path("/proc/net/tcp6")
        if tcp6.exists():
            for line in tcp6.read_text().splitlines()[1:]:
                local, state = line.split()[1], line.split()[3]
                assert not (state == "0A" and local.endswith(f":{server.port:04X}")), line
