"""End to end: the real ``progvalve serve`` in a subprocess, used over loopback HTTP.

Upload a psi/gpm map, run ARC and DRC to completion, follow a run's SSE stream, run a 2×2
batch, stop the server with SIGTERM, start it again on the same data dir and find everything.
"""

from __future__ import annotations

import json
import signal
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest

from progvalve.client import ApiError, Client
from tests.server.conftest import psi_gpm_csv
from tests.server.serverproc import ServerProcess, server_env

FIG3_VALVES = [
    {"gain_error": 0.12, "deadband_shift_pct": 3},
    {"gain_error": -0.15, "deadband_shift_pct": 4},
    {"gain_error": 0.10, "deadband_shift_pct": -2},
    {"gain_error": -0.10, "deadband_shift_pct": 3},
    {"gain_error": 0.15, "deadband_shift_pct": -3},
]


@contextmanager
def serve(data_dir: Path, log: Path) -> Iterator[str]:
    """A real ``progvalve serve`` (with its 3D scene) until SIGTERM, which must stop it."""
    server = ServerProcess(data_dir, log, env=server_env(PROGVALVE_SCENE="true"))
    try:
        server.wait_healthy()
        yield server.url
    finally:
        code = server.stop()
    # uvicorn shuts down gracefully, then re-raises the signal: -SIGTERM is a clean stop
    assert code in (0, -signal.SIGTERM), log.read_text()


def follow(url: str, run_id: str) -> list[tuple[str, dict[str, Any]]]:
    """Read a run's SSE stream to its end: its events."""
    events: list[tuple[str, dict[str, Any]]] = []
    kind = "message"
    with httpx.stream("GET", f"{url}/api/runs/{run_id}/events", timeout=60.0) as r:
        assert r.status_code == 200
        assert r.headers["content-type"].startswith("text/event-stream")
        for line in r.iter_lines():
            if line.startswith("event:"):
                kind = line[6:].strip()
            elif line.startswith("data:"):
                events.append((kind, json.loads(line[5:])))
    return events


@pytest.mark.slow
def test_serve_end_to_end(tmp_path: Path) -> None:
    data_dir = tmp_path / "store"
    log = tmp_path / "server.log"
    with serve(data_dir, log) as url, Client(url) as api:
        assert "serving on http://127.0.0.1:" in log.read_text()
        assert api.health()["status"] == "ok"
        defaults = api.flowmaps()
        assert [m["source"] for m in defaults] == ["default"]
        fm = api.upload_flowmap(psi_gpm_csv(), name="catalogue in psi-gpm")
        assert fm["n_dp"] == 7 and fm["name"] == "catalogue in psi-gpm"
        with pytest.raises(ApiError) as bad:
            api.upload_flowmap(b"command_pct,dp_psi,q_gpm\n0,50,x\n")
        assert bad.value.status_code == 422 and bad.value.detail[0]["line"] == 2

        base = {"duration_s": 3.0, "payload_kg": 25, "flowmap_id": fm["id"], "valves": FIG3_VALVES}
        arc = api.create_run(base, controller="arc")
        drc = api.create_run(base, controller="drc")
        events = follow(url, arc["id"])
        kinds = [k for k, _ in events]
        assert kinds[0] == "status" and kinds[-1] == "end"
        assert events[-1][1]["status"] == "done"
        progress = [d for k, d in events if k == "progress"]
        assert progress, "at least the final progress event"
        assert all(len(d["theta_hat"]) == 4 for d in progress)
        assert progress[-1]["progress"] == 1.0 and progress[-1]["t_s"] == pytest.approx(3.0)

        runs = {c: api.wait(r["id"], timeout_s=60) for c, r in (("arc", arc), ("drc", drc))}
        for c, run in runs.items():
            assert run["status"] == "done", run["error"]
            assert run["config"]["controller"] == c
            assert run["provenance"]["flowmap_sha256"] == fm["sha256"]
        series = {
            c: api.series(r["id"], fields=["t_s", "e_rad", "theta3_hat"]) for c, r in runs.items()
        }
        assert series["arc"]["t_s"][-1] == pytest.approx(3.0)
        assert abs(series["arc"]["e_rad"]).max() == pytest.approx(
            runs["arc"]["metrics"]["e_max_rad"]
        )
        assert (series["drc"]["theta3_hat"] == 0.0).all()  # DRC does not adapt

        batch = api.create_batch(
            {"duration_s": 1.0}, {"payload_kg": [0, 25], "controller": ["arc", "drc"]}
        )
        assert batch["n_runs"] == 4
        batch = api.wait_batch(batch["id"], timeout_s=60, poll_s=0.1)
        assert batch["counts"]["done"] == 4
        csv_text = httpx.get(f"{url}/api/batches/{batch['id']}/table.csv").text
        listed_runs = httpx.get(f"{url}/api/runs", params={"limit": 1000}).json()

    text = log.read_text()
    assert "Application shutdown complete" in text

    with serve(data_dir, log) as url, Client(url) as api:
        maps = {m["id"]: m for m in api.flowmaps()}
        assert set(maps) == {defaults[0]["id"], fm["id"]}  # the defaults were not loaded twice
        assert maps[fm["id"]]["sha256"] == fm["sha256"]
        for c, run in runs.items():
            again = api.get_run(run["id"])
            assert again["status"] == "done"
            assert again["metrics"] == run["metrics"]
            assert again["config"] == run["config"]
            s = api.series(run["id"], fields=["t_s", "e_rad", "theta3_hat"])
            for name, values in series[c].items():
                assert (s[name] == values).all()
        again_batch = api.get_batch(batch["id"])
        assert again_batch["table"] == batch["table"]
        assert httpx.get(f"{url}/api/batches/{batch['id']}/table.csv").text == csv_text
        assert httpx.get(f"{url}/api/runs", params={"limit": 1000}).json() == listed_runs
        events = follow(url, arc["id"])
        assert [k for k, _ in events] == ["status", "progress", "end"]
        assert events[1][1] == progress[-1]  # the final values survive the restart
