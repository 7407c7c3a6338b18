"""A rig-profile run through the HTTP API (docs/model/rig.md): the run config's new fields
pass through ``POST /api/runs``, a bad one is a 422 naming it."""

from __future__ import annotations

from fastapi.testclient import TestClient

from tests.server.conftest import SHORT, wait_run

RIG_SERIES = (
    "q_meas_rad",
    "p1_meas_pa",
    "p2_meas_pa",
    "qdot_est_rad_s",
    "ps_pa",
    "u1_eff_pct",
    "u5_eff_pct",
)


def test_rig_run_completes_with_its_series(run_client: TestClient) -> None:
    body = {
        **SHORT,
        "profile": "rig",
        "payload_kg": 25,
        "sensors": {"delay_samples": 2},
        "plant": {"coulomb_friction_n": 200.0, "true_boom": {"j_c": 1.2}},
    }
    r = run_client.post("/api/runs", json=body)
    assert r.status_code == 202, r.text
    run = wait_run(run_client, r.json()["id"])
    assert run["status"] == "done", run["error"]
    assert run["config"]["profile"] == "rig"
    assert run["config"]["plant"]["true_boom"]["j_c"] == 1.2
    s = run_client.get(f"/api/runs/{run['id']}/series").json()
    for name in RIG_SERIES:
        assert name in s["fields"], name
        assert len(s["columns"][name]) == s["length"]
    assert min(s["columns"]["pump_flow_m3_s"]) >= 0.0  # the check valve


def test_bad_rig_field_is_422_naming_it(run_client: TestClient) -> None:
    r = run_client.post(
        "/api/runs", json={**SHORT, "profile": "rig", "plant": {"air_fraction": 2.0}}
    )
    assert r.status_code == 422
    assert "plant.air_fraction" in r.text
