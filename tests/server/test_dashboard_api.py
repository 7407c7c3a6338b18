"""What the dashboard needs from the API: names and labels, duplicate uploads, map kinds, the
boom's joint range, one wording per limit, the vocabulary, θ references, .mat series and the
live rows of a running run."""

from __future__ import annotations

import io
import json
import math
from typing import Any

import numpy as np
import pytest
import scipy.io
from fastapi.testclient import TestClient

from progvalve import RunConfig
from progvalve.boom import BoomParams
from progvalve.experiments import FIG3_GAIN_ERRORS
from progvalve.modes import Mode
from progvalve.sim import SERIES_NAMES
from progvalve.truetheta import true_theta
from progvalve_server.matfile import mat_name
from progvalve_server.storage import FlowMapRecord
from tests.server.conftest import DEFAULT_CSV, LONG, snapshot, wait_run
from tests.waiting import eventually

BOOM = BoomParams()


def upload(client: TestClient, data: bytes, name: str) -> Any:
    return client.post("/api/flowmaps", files={"file": (f"{name}.csv", data)}, data={"name": name})


def test_the_same_file_uploaded_twice_is_stored_once_and_named(client: TestClient) -> None:
    data = DEFAULT_CSV + b"# vendor X\r\n"
    first = upload(client, data, "vendor X")
    assert first.status_code == 201
    before = snapshot(client)
    again = upload(client, data, "vendor X again")
    assert again.status_code == 409
    body = again.json()
    assert body["existing"]["id"] == first.json()["id"]
    assert body["existing"]["sha256"] == first.json()["sha256"]
    assert "vendor X" in body["detail"] and first.json()["id"] in body["detail"]
    assert snapshot(client) == before


def test_maps_have_a_kind_and_the_list_filters_by_it(client: TestClient) -> None:
    fm = upload(client, DEFAULT_CSV + b"# k\r\n", "k").json()
    assert fm["kind"] == "catalogue"
    repo = client.app.state.progvalve.repo  # type: ignore[attr-defined]
    cal = repo.get_flowmap(fm["id"])
    repo.add_flowmap(
        FlowMapRecord(**{**cal.__dict__, "id": "fm-calibrated1", "kind": "calibrated"}), b"x"
    )
    kinds = {m["id"]: m["kind"] for m in client.get("/api/flowmaps").json()}
    assert kinds["fm-calibrated1"] == "calibrated" and kinds[fm["id"]] == "catalogue"
    listed = client.get("/api/flowmaps", params={"kind": "calibrated"}).json()
    assert [m["id"] for m in listed] == ["fm-calibrated1"]
    assert all(m["kind"] == "catalogue" for m in client.get("/api/flowmaps?kind=catalogue").json())


@pytest.mark.parametrize("field", ["q_end_rad", "q_start_rad"])
def test_an_angle_beyond_the_end_stops_is_refused_naming_the_field(
    client: TestClient, field: str
) -> None:
    before = snapshot(client)
    r = client.post("/api/runs", json={"trajectory": {field: math.radians(500.0)}})
    assert r.status_code == 422
    item = r.json()["detail"][0]
    assert item["field"] == f"trajectory.{field}"
    assert "joint range" in item["msg"]
    assert f"{math.degrees(BOOM.q_max_rad):.1f}°" in item["msg"]
    assert snapshot(client) == before
    inside = {"q_start_rad": BOOM.q_min_rad, "q_end_rad": BOOM.q_max_rad}
    RunConfig.from_dict({"trajectory": inside})  # the end stops themselves are reachable


@pytest.mark.parametrize("duration", [601, 1e9])
def test_one_wording_and_one_number_for_the_duration_limit(
    client: TestClient, duration: float
) -> None:
    limit = client.get("/api/health").json()["limits"]["max_duration_s"]
    r = client.post("/api/runs", json={"duration_s": duration})
    assert r.status_code == 422
    msg = r.json()["detail"][0]["msg"]
    assert msg == f"must be > 0 s and at most {limit:g} s, got {duration!r}"
    b = client.post("/api/batches", json={"base": {"duration_s": duration}, "sweep": {}})
    assert b.status_code == 422 and b.json()["detail"][0]["msg"] == msg


def test_runs_and_batches_carry_a_name_and_a_default_label(client: TestClient) -> None:
    fig3 = [{"gain_error": g, "deadband_shift_pct": 0.0} for g in FIG3_GAIN_ERRORS]
    r = client.post("/api/runs", json={"name": "my run", "payload_kg": 25, "duration_s": 1})
    assert r.status_code == 202
    run = client.get(f"/api/runs/{r.json()['id']}").json()
    assert run["name"] == "my run"
    assert run["label"] == "ARC · 25 kg · default map · exact valves"
    assert "name" not in run["config"]  # a label, not part of the simulation
    other = client.post("/api/runs", json={"controller": "drc", "valves": fig3}).json()
    listed = {x["id"]: x for x in client.get("/api/runs").json()}
    assert listed[other["id"]]["name"] is None
    assert listed[other["id"]]["label"].startswith("DRC · 0 kg · default map · valve gain")
    bad = client.post("/api/runs", json={"name": "x" * 201})
    assert bad.status_code == 422 and bad.json()["detail"][0]["field"] == "name"
    b = client.post(
        "/api/batches", json={"name": "sweep A", "base": {"duration_s": 1}, "sweep": {}}
    ).json()
    assert b["name"] == "sweep A"
    assert client.get("/api/batches").json()[0]["name"] == "sweep A"
    schema = client.get("/openapi.json").json()
    body = schema["paths"]["/api/runs"]["post"]["requestBody"]["content"]["application/json"]
    assert "name" in body["schema"]["properties"]


def test_the_vocabulary_is_served_once(client: TestClient) -> None:
    v = client.get("/api/vocabulary").json()
    assert [m["name"] for m in v["modes"]] == [m.name for m in Mode]
    assert v["modes"][2]["title"] == "high-side regeneration extension"
    assert [s["name"] for s in v["series"]] == list(SERIES_NAMES)
    assert [x["gain_error"] for x in v["fig3_valves"]] == list(FIG3_GAIN_ERRORS)
    assert len(v["valves"]) == 5 and v["valves"][0]["label"].startswith("1 ")
    assert {"gains.eps_p", "adaptation.gamma[2]", "adaptation.gamma_q"} <= set(v["field_units"])
    fig3 = next(p for p in v["presets"] if p["key"] == "fig3_25")
    assert fig3["config"]["valves"] == v["fig3_valves"]
    for p in v["presets"]:  # every preset is a valid run config
        RunConfig.from_dict(p["config"])


def test_theta_reference_is_known_before_the_run_starts(client: TestClient) -> None:
    exact = client.post(
        "/api/runs", json={"profile": "ideal", "payload_kg": 25, "flow_offset_lpm": [1.5, -2.0]}
    )
    ref = client.get(f"/api/runs/{exact.json()['id']}/reference").json()
    truth = true_theta(BOOM, RunConfig(profile="ideal", payload_kg=25.0))
    assert ref["true"]["theta1"] == pytest.approx(truth["theta1"], rel=1e-15)
    assert ref["true"]["theta3"] == pytest.approx(1.5e-3 / 60.0, rel=1e-12)
    assert ref["true"]["theta4"] == pytest.approx(-2.0e-3 / 60.0, rel=1e-12)
    assert ref["lo"][0] < ref["true"]["theta1"] < ref["hi"][0]
    assert ref["p_supply_pa"] == BOOM.p_supply_pa and ref["p0_pa"] == BOOM.p0_pa
    fig3 = client.post(
        "/api/runs", json={"profile": "ideal", "valves": [{"gain_error": 0.1}] * 5}
    ).json()
    ref = client.get(f"/api/runs/{fig3['id']}/reference").json()
    assert ref["true"]["theta3"] is None and ref["true"]["theta4"] is None


def test_theta_reference_of_a_finished_rig_run_is_its_theta_true(run_client: TestClient) -> None:
    rig = RunConfig(profile="rig", payload_kg=25.0)
    cfg = {"profile": "rig", "payload_kg": 25, "duration_s": 2.0}
    rid = run_client.post("/api/runs", json=cfg).json()["id"]
    run = wait_run(run_client, rid)
    assert run["status"] == "done"
    ref = run_client.get(f"/api/runs/{rid}/reference").json()["true"]
    theta_true = run["metrics"]["theta_true"]
    # θ1 from the config (the rig's true inertia), the rest from the finished run
    assert ref["theta1"] == theta_true["theta1"] == true_theta(BOOM, rig)["theta1"]
    assert ref["theta1"] == pytest.approx(
        BOOM.j_c_kg_m2 / (1.1 * BOOM.j_c_kg_m2 + 25.0 * BOOM.l_e_m**2), rel=1e-12
    )
    for key in ("theta2", "theta3", "theta4", "thetaq"):
        assert ref[key] == theta_true[key] and ref[key] is not None, key
    # before a rig run ends, only θ1 is known: what a config alone fixes
    known = true_theta(BOOM, rig)
    assert [known[k] for k in ("theta2", "theta3", "theta4", "thetaq")] == [None] * 4


def test_series_mat_holds_every_series_and_the_config(run_client: TestClient) -> None:
    rid = run_client.post("/api/runs", json={"duration_s": 0.5}).json()["id"]
    assert wait_run(run_client, rid)["status"] == "done"
    r = run_client.get(f"/api/runs/{rid}/series.mat")
    assert r.status_code == 200
    assert f"{rid}-series.mat" in r.headers["content-disposition"]
    mat = scipy.io.loadmat(io.BytesIO(r.content))
    series = run_client.get(
        f"/api/runs/{rid}/series", params={"fields": "t_s,q_rad,theta3_hat"}
    ).json()
    np.testing.assert_array_equal(mat["t_s"].ravel(), series["columns"]["t_s"])
    np.testing.assert_array_equal(mat["q_rad"].ravel(), series["columns"]["q_rad"])
    # every series, its SI unit in the variable's name where the series name lacks it
    assert {mat_name(n) for n in SERIES_NAMES} <= set(mat)
    assert "theta3_hat_m3_s" in mat and "z1_rad" in mat and "theta1_hat" in mat
    np.testing.assert_array_equal(mat["theta3_hat_m3_s"].ravel(), series["columns"]["theta3_hat"])
    assert json.loads(str(mat["config_json"][0]))["duration_s"] == 0.5
    live = run_client.get(f"/api/runs/{rid}/live/series")
    assert live.status_code == 409  # finished: the stored series are complete


def test_a_running_run_serves_its_live_rows_so_far(run_client: TestClient) -> None:
    rid = run_client.post("/api/runs", json=LONG).json()["id"]  # live rows every 20 ms
    try:
        live = eventually(
            lambda: run_client.get(f"/api/runs/{rid}/live/series").json(),
            60,
            until=lambda rows: rows.get("length", 0) >= 3,
            what=f"three live rows of {rid}",
        )
        t = live["columns"]["t_s"]
        assert t == sorted(t) and len(set(t)) == len(t)
        assert set(live["fields"]) == set(SERIES_NAMES)
        assert all(len(live["columns"][n]) == live["length"] for n in SERIES_NAMES)
    finally:
        run_client.post(f"/api/runs/{rid}/cancel")
    wait_run(run_client, rid)
