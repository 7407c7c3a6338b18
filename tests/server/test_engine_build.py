"""A fresh install: the service builds the compiled engine once, behind the first runs, and
says so in its health, the runs' status and live events, and its log (a real
``progvalve serve`` on an empty kernel cache)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import httpx
import pytest

import progvalve
from progvalve import warmup
from progvalve.jit import active_cache_dir
from tests.server.serverproc import running_server, server_env
from tests.waiting import eventually, wait_status

pytestmark = pytest.mark.slow  # the service compiles its engine from scratch

NICENESS = 7
RUN = {"duration_s": 2.0, "payload_kg": 25.0, "seed": 3}


def alive(pid: int) -> bool:
    """The process exists and is not a zombie (ended, waiting to be reaped)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False
    return "State:\tZ" not in status


def test_a_fresh_install_builds_its_engine_once_and_runs_meanwhile_say_so(
    tmp_path: Path,
) -> None:
    cache = tmp_path / "empty-cache"
    env = server_env(
        PROGVALVE_CACHE_DIR=str(cache),
        PROGVALVE_WORKERS="2",
        PROGVALVE_WORKER_NICENESS=str(NICENESS),
    )
    log = tmp_path / "server.log"
    with running_server(tmp_path / "store", log, env=env) as server:
        http = httpx.Client(base_url=server.url, timeout=10.0)
        health = eventually(
            lambda: http.get("/api/health").json(),
            60.0,
            until=lambda h: h["engine"]["state"] == "compiling" and h["engine"]["kernels_total"],
            what="the health to say the engine compiles",
        )
        engine = health["engine"]
        assert not engine["ready_for_runs"]
        assert 0 <= engine["kernels_done"] < engine["kernels_total"]
        assert "compiling the simulation engine" in engine["message"]
        # the build runs in one process of the service, at the workers' niceness
        state = json.loads((cache / active_cache_dir().name / warmup.STATE_FILE).read_text())
        builder = int(state["pid"])
        own = os.getpriority(os.PRIO_PROCESS, 0)
        assert os.getpriority(os.PRIO_PROCESS, builder) == min(own + NICENESS, 19)
        assert [p.name for p in cache.iterdir() if p.is_dir()] == [active_cache_dir().name]

        rid = http.post("/api/runs", json=RUN).raise_for_status().json()["id"]
        running = eventually(
            lambda: http.get(f"/api/runs/{rid}").json(),
            120.0,
            until=lambda r: r["status"] != "queued",
            what=f"run {rid} to start",
        )
        assert running["status"] in ("running", "done"), running
        if running["status"] == "running":
            assert running["engine"]["state"] == "compiling", running
            listed = http.get("/api/runs").json()
            row = next(r for r in listed if r["id"] == rid)
            assert row["engine"] is None or row["engine"]["kernels_total"] > 0
        done = wait_status(http, f"/api/runs/{rid}", 300.0)
        assert done["status"] == "done", done
        assert done["engine"] is None  # a finished run waits for nothing
        assert done["waited_s"] >= done["wall_s"] > 0
        # uncompiled (the engine is still building), and the same as the compiled library
        assert not http.get("/api/health").json()["engine"]["ready_for_runs"]
        here = progvalve.simulate(RUN)
        assert done["metrics"]["e_rms_rad"] == here.metrics["e_rms_rad"]
        assert done["metrics"]["energy_j"] == here.metrics["energy_j"]
        series = http.get(f"/api/runs/{rid}/series", params={"fields": "p1_pa"}).json()
        assert series["columns"]["p1_pa"] == here.series["p1_pa"].tolist()
        http.close()
    # the service ends the build it started when it stops
    eventually(lambda: not alive(builder), 30.0, what=f"the build process {builder} to end")
    text = log.read_text()
    assert "compiling the simulation engine" in text
    assert "kernels" in text
