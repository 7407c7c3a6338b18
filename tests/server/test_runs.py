"""Runs: lifecycle, metrics, series (JSON and CSV), cancel, delete and the SSE stream."""

from __future__ import annotations

import csv
import io
import json
from typing import Any

import pytest
from fastapi.testclient import TestClient
from numpy.testing import assert_allclose

import progvalve
from progvalve import SERIES_NAMES
from progvalve_server.services import library_default_sha256
from tests.server.conftest import LONG, SHORT, wait_live, wait_run
from tests.waiting import eventually


@pytest.fixture(scope="module")
def done_run(run_client: TestClient) -> dict[str, Any]:
    r = run_client.post(
        "/api/runs", json={**SHORT, "controller": "arc", "payload_kg": 25, "seed": 7}
    )
    assert r.status_code == 202
    assert r.json()["status"] == "queued"
    run = wait_run(run_client, r.json()["id"])
    assert run["status"] == "done", run["error"]
    return run


def test_run_to_done(done_run: dict[str, Any]) -> None:
    run = done_run
    assert run["progress"] == 1.0
    assert run["error"] is None
    assert run["controller"] == "arc" and run["payload_kg"] == 25.0
    for name in ("e_max_rad", "e_final_rad", "e_rms_rad", "energy_j", "pump_volume_m3"):
        assert run["metrics"][name] >= 0.0
    assert run["metrics"]["theta_true"]["theta1"] < 1.0
    assert run["created_at"] <= run["started_at"] <= run["finished_at"]
    assert run["wall_s"] > 0
    # the stored config is complete and re-runs to the same metrics in-process
    assert run["config"] == progvalve.RunConfig.from_dict(run["config"]).to_dict()
    assert run["provenance"] == {
        "flowmap_id": None,
        "flowmap_sha256": library_default_sha256(),
        "progvalve_version": progvalve.__version__,
        "seed": 7,
    }
    again = progvalve.simulate(run["config"])
    assert_allclose(again.metrics["e_max_rad"], run["metrics"]["e_max_rad"], rtol=1e-12)


def test_list_runs(run_client: TestClient, done_run: dict[str, Any]) -> None:
    listed = run_client.get("/api/runs").json()
    assert done_run["id"] in [r["id"] for r in listed]
    done = run_client.get("/api/runs", params={"status": "done"}).json()
    assert all(r["status"] == "done" for r in done)


def test_series_json(run_client: TestClient, done_run: dict[str, Any]) -> None:
    rid = done_run["id"]
    full = run_client.get(f"/api/runs/{rid}/series").json()
    assert full["fields"] == list(SERIES_NAMES)
    n = full["length"]
    assert n == round(SHORT["duration_s"] / 1e-3) + 1
    assert all(len(col) == n for col in full["columns"].values())
    thin = run_client.get(
        f"/api/runs/{rid}/series", params={"fields": "t_s, e_rad,theta1_hat", "every": 100}
    ).json()
    assert thin["fields"] == ["t_s", "e_rad", "theta1_hat"]
    assert thin["every"] == 100
    assert thin["columns"]["t_s"] == full["columns"]["t_s"][::100]
    assert thin["columns"]["e_rad"] == full["columns"]["e_rad"][::100]
    assert max(abs(e) for e in full["columns"]["e_rad"]) == pytest.approx(
        done_run["metrics"]["e_max_rad"]
    )


def test_series_bad_query(run_client: TestClient, done_run: dict[str, Any]) -> None:
    rid = done_run["id"]
    r = run_client.get(f"/api/runs/{rid}/series", params={"fields": "t_s,bogus_unit"})
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["query", "fields"]
    assert "bogus_unit" in r.json()["detail"][0]["msg"]
    assert run_client.get(f"/api/runs/{rid}/series", params={"every": 0}).status_code == 422
    assert run_client.get(f"/api/runs/{rid}/series.csv", params={"fields": "x"}).status_code == 422


def test_series_csv(run_client: TestClient, done_run: dict[str, Any]) -> None:
    rid = done_run["id"]
    r = run_client.get(f"/api/runs/{rid}/series.csv", params={"every": 10})
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/csv")
    rows = list(csv.reader(io.StringIO(r.text)))
    assert rows[0] == list(SERIES_NAMES)
    assert {"t_s", "q_rad", "p1_pa", "u1_pct", "q1_m3_s", "pump_flow_m3_s"} <= set(rows[0])
    js = run_client.get(f"/api/runs/{rid}/series", params={"every": 10}).json()
    assert len(rows) - 1 == js["length"]
    t = [float(row[0]) for row in rows[1:]]
    assert_allclose(t, js["columns"]["t_s"], rtol=1e-8)


def parse_sse(text: str) -> list[tuple[str, dict[str, Any]]]:
    events = []
    for block in text.strip().split("\n\n"):
        kind, data = "message", None
        for line in block.splitlines():
            if line.startswith("event:"):
                kind = line[6:].strip()
            elif line.startswith("data:"):
                data = json.loads(line[5:].strip())
        if data is not None:
            events.append((kind, data))
    return events


def test_events_stream(run_client: TestClient) -> None:
    rid = run_client.post("/api/runs", json={"duration_s": 4.0}).json()["id"]
    chunks = []
    with run_client.stream("GET", f"/api/runs/{rid}/events") as r:
        assert r.status_code == 200
        assert r.headers["content-type"].startswith("text/event-stream")
        for chunk in r.iter_text():
            chunks.append(chunk)
    events = parse_sse("".join(chunks))
    kinds = [k for k, _ in events]
    assert kinds[0] == "status"
    assert kinds[-1] == "end"
    assert kinds.count("end") == 1
    end = events[-1][1]
    assert end["status"] == "done" and end["metrics"]["e_max_rad"] >= 0
    progress = [d for k, d in events if k == "progress"]
    assert progress, "at least the final progress event"
    p = progress[len(progress) // 2]
    assert len(p["theta_hat"]) == 4 and "z1" in p and "mode_name" in p
    fractions = [d["progress"] for d in progress]
    assert fractions == sorted(fractions)
    # the last progress event holds the final estimates: the last logged sample
    last = progress[-1]
    assert last["progress"] == 1.0 and last["t_s"] == pytest.approx(4.0)
    series = run_client.get(f"/api/runs/{rid}/series", params={"fields": "theta1_hat,z1"}).json()
    assert last["theta_hat"][0] == series["columns"]["theta1_hat"][-1]
    assert last["z1"] == series["columns"]["z1"][-1]
    # a finished run: status, its final values and the end at once
    again = parse_sse(run_client.get(f"/api/runs/{rid}/events").text)
    assert [k for k, _ in again] == ["status", "progress", "end"]
    assert again[1][1] == last


def test_cancel_running_and_queued(run_client: TestClient) -> None:
    long = run_client.post("/api/runs", json=LONG).json()["id"]
    queued = run_client.post("/api/runs", json=LONG).json()["id"]
    live = wait_live(run_client, long)  # simulating
    assert run_client.get(f"/api/runs/{queued}").json()["status"] == "queued"
    r = run_client.post(f"/api/runs/{queued}/cancel")
    assert r.status_code == 202 and r.json()["status"] == "cancelled"
    assert run_client.post(f"/api/runs/{queued}/cancel").status_code == 409
    assert run_client.post(f"/api/runs/{long}/cancel").status_code == 202
    run = wait_run(run_client, long)
    assert run["status"] == "cancelled"
    assert "cancelled" in run["error"]
    assert live["status"] == "running"
    # a cancelled run keeps the series it logged
    s = run_client.get(f"/api/runs/{long}/series", params={"fields": "t_s"}).json()
    assert 0 < s["length"] < 6_001
    assert run_client.get(f"/api/runs/{queued}/series").status_code == 404


def test_live_progress_and_delete(run_client: TestClient) -> None:
    rid = run_client.post("/api/runs", json=LONG).json()["id"]
    run = eventually(
        lambda: run_client.get(f"/api/runs/{rid}").json(),
        30,
        until=lambda r: r["status"] == "running" and r["live"] is not None and r["progress"] > 0,
        what=f"{rid} to be running with progress",
    )
    assert run["live"]["t_s"] > 0
    assert run_client.get(f"/api/runs/{rid}/series").status_code == 409
    assert run_client.delete(f"/api/runs/{rid}").status_code == 204
    assert run_client.get(f"/api/runs/{rid}").status_code == 404
    # the worker is free again
    nxt = run_client.post("/api/runs", json=SHORT).json()["id"]
    assert wait_run(run_client, nxt)["status"] == "done"
    assert run_client.get(f"/api/runs/{rid}").status_code == 404


def test_run_with_uploaded_flowmap(run_client: TestClient) -> None:
    from tests.server.conftest import psi_gpm_csv

    fm = run_client.post("/api/flowmaps", files={"file": ("psi.csv", psi_gpm_csv())}).json()
    rid = run_client.post("/api/runs", json={**SHORT, "flowmap_id": fm["id"]}).json()["id"]
    run = wait_run(run_client, rid)
    assert run["status"] == "done"
    assert run["provenance"]["flowmap_sha256"] == fm["sha256"]
    assert run["flowmap_id"] == fm["id"]
    # once finished, the map may go; the run keeps its provenance
    assert run_client.delete(f"/api/flowmaps/{fm['id']}").status_code == 204
    assert run_client.get(f"/api/runs/{rid}").json()["provenance"]["flowmap_sha256"] == fm["sha256"]


def test_series_size_cap(
    run_client: TestClient, done_run: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    from progvalve_server import series_stream

    monkeypatch.setattr(series_stream, "MAX_SERIES_VALUES", 1000)
    rid = done_run["id"]
    r = run_client.get(f"/api/runs/{rid}/series", params={"fields": "t_s"})
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["query", "every"]
    ok = run_client.get(f"/api/runs/{rid}/series", params={"fields": "t_s", "every": 2})
    assert ok.status_code == 200


def test_live_stream_of_a_run_of_milliseconds(run_client: TestClient) -> None:
    """A run that is over before (or just as) the stream starts still shows its final
    values, with the dashboard's row, before the end."""
    for _ in range(3):
        rid = run_client.post("/api/runs", json={"duration_s": 0.5}).json()["id"]
        events = parse_sse(run_client.get(f"/api/runs/{rid}/live").text)
        kinds = [k for k, _ in events]
        assert kinds[0] == "status" and kinds[-1] == "end" and kinds.count("end") == 1
        assert "progress" in kinds
        last = [d for k, d in events if k == "progress"][-1]
        assert last["progress"] == 1.0 and last["t_s"] == pytest.approx(0.5)
        assert last["row"] is not None and last["row"]["t_s"] == pytest.approx(0.5)
        assert last["row"]["theta1_hat"] == last["theta_hat"][0]
        assert events[-1][1]["status"] == "done"
