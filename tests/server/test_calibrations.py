"""Calibrations and tunings through the API: estimates, calibrated maps, refusals, tuning."""

from __future__ import annotations

from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient

from progvalve.experiments import FIG3_GAIN_ERRORS, FIG3_SHIFTS_PCT, fig3_config
from tests.server.conftest import LONG, wait_run
from tests.waiting import eventually, wait_status

FIG3_VALVES = [
    {"gain_error": g, "deadband_shift_pct": s} for g, s in zip(FIG3_GAIN_ERRORS, FIG3_SHIFTS_PCT)
]


def excitation_config(v_max: float, modes: str) -> dict[str, Any]:
    return {
        "controller": "drc",
        "profile": "ideal",  # the ideal model: exact sensors, the valves' errors only
        "payload_kg": 25.0,
        "modes": modes,
        "valves": FIG3_VALVES,
        "trajectory": {"v_max_rad_s": v_max, "q_start_rad": -0.4, "q_end_rad": 0.65},
    }


def start_run(client: TestClient, config: dict[str, Any]) -> str:
    r = client.post("/api/runs", json=config)
    assert r.status_code == 202, r.text
    run_id: str = r.json()["id"]
    return run_id


def wait_job(
    client: TestClient | httpx.Client, url: str, timeout_s: float = 60.0
) -> dict[str, Any]:
    """A calibration or tuning once it has finished."""
    return wait_status(client, url, timeout_s)


@pytest.fixture(scope="module")
def excitation_runs(run_client: TestClient) -> list[str]:
    ids = [
        start_run(run_client, excitation_config(v, modes))
        for modes in ("auto", "standard")
        for v in (0.4, 1.0)
    ]
    for rid in ids:
        assert wait_run(run_client, rid)["status"] == "done"
    return ids


@pytest.fixture(scope="module")
def calibration(run_client: TestClient, excitation_runs: list[str]) -> dict[str, Any]:
    r = run_client.post("/api/calibrations", json={"run_ids": excitation_runs})
    assert r.status_code == 202, r.text
    assert r.json()["status"] == "queued"
    cal = wait_job(run_client, f"/api/calibrations/{r.json()['id']}")
    assert cal["status"] == "done", cal
    return cal


@pytest.mark.slow
def test_calibration_matches_true_valves(
    run_client: TestClient, calibration: dict[str, Any]
) -> None:
    assert calibration["true_valves"] == FIG3_VALVES
    for est, g, s in zip(calibration["valves"], FIG3_GAIN_ERRORS, FIG3_SHIFTS_PCT):
        assert est["identified"], est
        assert abs(est["gain_error"] - g) <= 0.03, est
        assert abs(est["deadband_shift_pct"] - s) <= 1.0, est
        assert est["n_open_samples"] > 0
    ids = calibration["flowmap_ids"]
    assert len(ids) == 5 and all(ids) and len(set(ids)) == 5
    for valve, fm_id in enumerate(ids, start=1):
        csv = run_client.get(f"/api/flowmaps/{fm_id}/csv")
        assert csv.status_code == 200
        text = csv.text
        assert "command_pct,dp_bar,q_lpm" in text
        assert calibration["id"] in text and all(r in text for r in calibration["run_ids"])
        assert f"valve {valve}" in text
    amps = calibration["amplifier_settings"]
    assert [a["valve"] for a in amps] == [1, 2, 3, 4, 5]
    csv = run_client.get(f"/api/calibrations/{calibration['id']}/amplifier.csv")
    assert csv.status_code == 200 and csv.text.startswith("valve,threshold_pct")
    listed = run_client.get("/api/calibrations").json()
    assert calibration["id"] in [c["id"] for c in listed]


@pytest.mark.slow
def test_calibrated_maps_shrink_drc_error(
    run_client: TestClient, calibration: dict[str, Any]
) -> None:
    cfg = fig3_config("drc", 0.0, profile="ideal").to_dict()  # where the maps were fitted
    base = start_run(run_client, cfg)
    cal = start_run(run_client, {**cfg, "valve_flowmap_ids": calibration["flowmap_ids"]})
    base_run, cal_run = wait_run(run_client, base), wait_run(run_client, cal)
    assert base_run["status"] == cal_run["status"] == "done"
    assert cal_run["valve_flowmap_ids"] == calibration["flowmap_ids"]
    assert "valve_flowmap_ids" not in cal_run["config"] and base_run["valve_flowmap_ids"] is None
    e_base = base_run["metrics"]["e_final_rad"]
    e_cal = cal_run["metrics"]["e_final_rad"]
    assert abs(e_cal) < 0.5 * abs(e_base), (e_cal, e_base)


@pytest.mark.slow
def test_bad_calibration_requests_store_nothing(
    run_client: TestClient, excitation_runs: list[str]
) -> None:
    before_cal = len(run_client.get("/api/calibrations").json())
    before_fm = len(run_client.get("/api/flowmaps").json())
    r = run_client.post("/api/calibrations", json={"run_ids": [excitation_runs[0], "run-nope"]})
    assert r.status_code == 404 and "run-nope" in r.text
    r = run_client.post("/api/calibrations", json={"run_ids": []})
    assert r.status_code == 422
    sparse = start_run(run_client, {"duration_s": 1.0, "log_every": 5})
    assert wait_run(run_client, sparse)["status"] == "done"
    r = run_client.post("/api/calibrations", json={"run_ids": [sparse]})
    assert r.status_code == 422 and "log_every" in r.text
    r = run_client.post(
        "/api/calibrations", json={"run_ids": excitation_runs, "flowmap_id": "fm-nope"}
    )
    assert r.status_code == 422 and "fm-nope" in r.text
    r = run_client.post("/api/runs", json={"duration_s": 1.0, "valve_flowmap_ids": ["fm-x"]})
    assert r.status_code == 422
    r = run_client.post(
        "/api/runs", json={"duration_s": 1.0, "valve_flowmap_ids": [None, None, "fm-x", None, None]}
    )
    assert r.status_code == 422 and "fm-x" in r.text
    assert len(run_client.get("/api/calibrations").json()) == before_cal
    assert len(run_client.get("/api/flowmaps").json()) == before_fm


def test_calibration_refuses_unfinished_runs(run_client: TestClient) -> None:
    rid = start_run(run_client, LONG)  # still running when the calibration asks
    r = run_client.post("/api/calibrations", json={"run_ids": [rid]})
    run_client.post(f"/api/runs/{rid}/cancel")
    assert wait_run(run_client, rid)["status"] == "cancelled"
    assert r.status_code == 409, r.text
    assert rid in r.text


def test_tuning_lowers_cost_and_reports_progress(run_client: TestClient) -> None:
    body = {
        "scenario": {"profile": "ideal", "duration_s": 3.0, "payload_kg": 25.0},
        "weights": {"tracking": 1.0, "energy": 0.2, "chatter": 0.2},
        "max_evals": 12,
        "validate_on": {"profile": "ideal", "duration_s": 3.0, "payload_kg": 0.0},
    }
    r = run_client.post("/api/tunings", json=body)
    assert r.status_code == 202, r.text
    url = f"/api/tunings/{r.json()['id']}"
    tuning = wait_job(run_client, url, timeout_s=120.0)
    assert tuning["status"] == "done", tuning
    assert tuning["cost"] < tuning["default_cost"]
    assert tuning["improvement"] > 0
    assert 1 <= tuning["progress"]["evaluation"] <= 12
    assert tuning["progress"]["n"] == 12
    assert len(tuning["history"]) == tuning["progress"]["evaluation"]
    assert set(tuning["gains"]) >= {"k1", "k2", "k3", "kp"}
    val = tuning["validation"]
    assert val is not None and val["cost_tuned"] > 0 and val["cost_default"] > 0
    assert val["cost_tuned"] < val["cost_default"]  # the gains also help at 0 kg
    assert run_client.post(f"{url}/cancel").status_code == 409


def test_bad_tuning_requests(run_client: TestClient) -> None:
    before = len(run_client.get("/api/tunings").json())
    assert run_client.post("/api/tunings", json={"max_evals": 0}).status_code == 422
    assert run_client.post("/api/tunings", json={"max_evals": 201}).status_code == 422
    r = run_client.post("/api/tunings", json={"scenario": {"payload_kg": -3}})
    assert r.status_code == 422
    r = run_client.post("/api/tunings", json={"weights": {"speed": 1.0}})
    assert r.status_code == 422 and "speed" in r.text
    assert run_client.get("/api/tunings/tune-nope").status_code == 404
    assert len(run_client.get("/api/tunings").json()) == before


def test_tuning_can_be_cancelled(run_client: TestClient) -> None:
    r = run_client.post("/api/tunings", json={"scenario": {"duration_s": 12.0}, "max_evals": 200})
    assert r.status_code == 202, r.text
    url = f"/api/tunings/{r.json()['id']}"
    c = run_client.post(f"{url}/cancel")
    assert c.status_code == 202, c.text
    tuning = wait_job(run_client, url, timeout_s=60.0)
    assert tuning["status"] == "cancelled", tuning
    assert tuning["progress"]["evaluation"] < 200


def test_too_many_tunings_get_429(run_client: TestClient) -> None:
    body = {"scenario": {"duration_s": 12.0}, "max_evals": 200}
    ids = []
    for _ in range(4):
        r = run_client.post("/api/tunings", json=body)
        assert r.status_code == 202, r.text
        ids.append(r.json()["id"])
    try:
        r = run_client.post("/api/tunings", json=body)
        assert r.status_code == 429 and "limit" in r.text
    finally:
        for tid in ids:
            run_client.post(f"/api/tunings/{tid}/cancel")
    for tid in ids:
        assert wait_job(run_client, f"/api/tunings/{tid}")["status"] == "cancelled"
    r = run_client.post("/api/tunings", json={"max_evals": 1})
    assert r.status_code == 202
    assert wait_job(run_client, f"/api/tunings/{r.json()['id']}")["status"] == "done"


def test_openapi_documents_calibrations_tunings_and_valve_maps(run_client: TestClient) -> None:
    doc = run_client.get("/openapi.json").json()
    schemas = doc["components"]["schemas"]
    for name in ("CalibrationOut", "TuningOut", "ValveEstimateOut", "AmplifierSettingsOut"):
        assert name in schemas, name
    assert set(schemas["CalibrationOut"]["properties"]) >= {"valves", "flowmap_ids", "status"}

    def ref(path: str, method: str = "get") -> str:
        content = doc["paths"][path][method]["responses"]["200"]["content"]
        return str(content["application/json"]["schema"])

    assert "CalibrationOut" in ref("/api/calibrations/{calibration_id}")
    assert "CalibrationOut" in ref("/api/calibrations")
    assert "TuningOut" in ref("/api/tunings/{tuning_id}")
    body = doc["paths"]["/api/runs"]["post"]["requestBody"]["content"]["application/json"]
    assert "valve_flowmap_ids" in body["schema"]["properties"]


def test_a_running_tuning_stops_when_cancelled(run_client: TestClient) -> None:
    body = {"scenario": {"duration_s": 20.0}, "max_evals": 200}
    url = f"/api/tunings/{run_client.post('/api/tunings', json=body).json()['id']}"

    def searching() -> dict[str, Any]:  # the worker reports its evaluations while it searches
        tuning: dict[str, Any] = run_client.get(url).json()
        assert tuning["status"] in ("queued", "running"), tuning
        return tuning

    tuning = eventually(
        searching,
        120,
        until=lambda t: t["progress"]["evaluation"] >= 2,
        what="the tuning's second evaluation",
    )
    assert tuning["status"] == "running" and len(tuning["history"]) >= 2
    r = run_client.post(f"{url}/cancel")
    assert r.status_code == 202 and r.json()["id"] == url.rsplit("/", 1)[1]
    stopped = wait_job(run_client, url)
    assert stopped["status"] == "cancelled", stopped
    assert stopped["progress"]["evaluation"] < 200
    assert run_client.post(f"{url}/cancel").status_code == 409
