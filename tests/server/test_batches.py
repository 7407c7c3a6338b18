"""Batches: cartesian sweep, status counts, metrics table (JSON, CSV), fair scheduling."""

from __future__ import annotations

import csv
import io
from typing import Any

from fastapi.testclient import TestClient

from progvalve_server.jobs import SINGLE_LANE, FairQueue
from tests.server.conftest import wait_batch, wait_run

SWEEP = {"payload_kg": [0, 25], "controller": ["arc", "drc"], "valves[2].gain_error": [0.0, 0.1]}


def test_batch_sweep_and_table(run_client: TestClient) -> None:
    r = run_client.post("/api/batches", json={"base": {"duration_s": 1.0}, "sweep": SWEEP})
    assert r.status_code == 202, r.text
    batch = r.json()
    assert batch["n_runs"] == 8
    assert sum(batch["counts"].values()) == 8
    assert batch["sweep"] == SWEEP
    done = wait_batch(run_client, batch["id"])
    assert done["counts"]["done"] == 8, done["counts"]
    table = done["table"]
    combos = [(row["payload_kg"], row["controller"], row["valves[2].gain_error"]) for row in table]
    assert combos == [(m, c, g) for m in (0, 25) for c in ("arc", "drc") for g in (0.0, 0.1)]
    for row, rid in zip(table, done["run_ids"], strict=True):
        assert row["run_id"] == rid
        assert row["status"] == "done"
        assert row["e_max_rad"] > 0 and row["energy_j"] > 0
        run = run_client.get(f"/api/runs/{rid}").json()
        assert run["batch_id"] == batch["id"]
        assert run["config"]["valves"][2]["gain_error"] == row["valves[2].gain_error"]
        assert run["config"]["payload_kg"] == row["payload_kg"]
        assert run["config"]["duration_s"] == 1.0
    r = run_client.get(f"/api/batches/{batch['id']}/table.csv")
    assert r.status_code == 200
    rows = list(csv.DictReader(io.StringIO(r.text)))
    assert list(rows[0]) == [
        "run_id",
        "status",
        *SWEEP,
        "e_max_rad",
        "e_final_rad",
        "e_rms_rad",
        "energy_j",
        "pump_volume_m3",
        "duration_s",
        "error",
    ]
    assert [float(x["e_max_rad"]) for x in rows] == [row["e_max_rad"] for row in table]
    listed = run_client.get("/api/batches").json()
    assert any(b["id"] == batch["id"] and b["status"] == "done" for b in listed)
    runs = run_client.get("/api/runs", params={"batch_id": batch["id"]}).json()
    assert len(runs) == 8


def test_single_run_is_not_starved_by_a_batch(run_client: TestClient) -> None:
    batch = run_client.post(
        "/api/batches", json={"base": {"duration_s": 0.5}, "sweep": {"seed": list(range(6))}}
    ).json()
    single = run_client.post("/api/runs", json={"duration_s": 0.5}).json()["id"]
    done = wait_batch(run_client, batch["id"])
    run = wait_run(run_client, single)
    starts = sorted(
        run_client.get(f"/api/runs/{rid}").json()["started_at"] for rid in done["run_ids"]
    )
    # one worker: with round robin the single run starts before most of the batch
    assert run["started_at"] < starts[3], (run["started_at"], starts)


def test_cancel_batch(run_client: TestClient) -> None:
    batch = run_client.post(
        "/api/batches", json={"base": {"duration_s": 600}, "sweep": {"seed": [1, 2, 3]}}
    ).json()
    r = run_client.post(f"/api/batches/{batch['id']}/cancel")
    assert r.status_code == 202
    done = wait_batch(run_client, batch["id"])
    assert done["counts"]["cancelled"] == 3


def test_fair_queue_round_robin() -> None:
    q = FairQueue()
    for i in range(4):
        q.push("batch-a", f"a{i}")
    for i in range(2):
        q.push("batch-b", f"b{i}")
    q.push(SINGLE_LANE, "s0")
    q.push(SINGLE_LANE, "s1")
    assert q.remove("a3")
    assert not q.remove("zz")
    order: list[Any] = []
    while (rid := q.pop()) is not None:
        order.append(rid)
        if rid == "a0":
            q.push(SINGLE_LANE, "s2")  # arrives while the batches run
    assert order == ["a0", "b0", "s0", "a1", "b1", "s1", "a2", "s2"]
    assert len(q) == 0 and not q
