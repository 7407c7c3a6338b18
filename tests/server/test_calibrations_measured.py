"""Calibration from a stored measured log through a real ``progvalve serve``: a rig run's log
(psi, degrees, mA at 500 Hz, no mode column) uploaded and calibrated back to its valves;
refusals name the field and store nothing."""

from __future__ import annotations

import io
from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest

from progvalve.config import RunConfig
from progvalve.excitation import excitation_plan
from progvalve.measured_log import write_measured_log
from progvalve.sim import simulate
from progvalve.valves import ValveDeviation
from tests.server.serverproc import running_server, server_env
from tests.server.test_calibrations import wait_job

pytestmark = pytest.mark.slow  # calibrations over long simulated logs


@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[httpx.Client]:
    data_dir = tmp_path_factory.mktemp("calmeasured")
    env = server_env(PROGVALVE_WORKERS="1", PROGVALVE_PRESTART_WORKERS="false")
    with (
        running_server(data_dir, data_dir.parent / f"{data_dir.name}.log", env=env) as srv,
        httpx.Client(base_url=srv.url, timeout=60.0) as c,
    ):
        yield c


def _valves(seed: int) -> tuple[np.ndarray, np.ndarray, tuple[ValveDeviation, ...]]:
    rng = np.random.default_rng(seed)
    g, sh = rng.uniform(-0.15, 0.15, 5), rng.uniform(-3.0, 3.0, 5)
    valves = tuple(
        ValveDeviation(gain_error=float(a), deadband_shift_pct=float(b))
        for a, b in zip(g, sh, strict=True)
    )
    return g, sh, valves


def _rig_log(valves: tuple[ValveDeviation, ...], duration_s: float, seed: int) -> bytes:
    plan = excitation_plan(duration_s)
    res = simulate(
        RunConfig(profile="rig", duration_s=duration_s, seed=seed, valves=valves),
        reference=plan.table,
    )
    buf = io.StringIO()
    units = {"angle": "deg", "pressure": "psi", "command": "ma"}
    write_measured_log(res, buf, units=units, rate_hz=500.0, max_current_ma=800.0)
    return buf.getvalue().encode()


@pytest.fixture(scope="module")
def truth_and_log() -> tuple[np.ndarray, np.ndarray, bytes]:
    g, sh, valves = _valves(1)
    return g, sh, _rig_log(valves, 40.0, seed=1)


def _upload(api: httpx.Client, data: bytes) -> str:
    up = api.post(
        "/api/measurements",
        files={"file": ("rig.csv", data, "text/csv")},
        data={"max_current_ma": "800"},
    )
    assert up.status_code == 201, up.text
    mid: str = up.json()["id"]
    return mid


@pytest.fixture(scope="module")
def measured_calibration(
    api: httpx.Client, truth_and_log: tuple[np.ndarray, np.ndarray, bytes]
) -> dict[str, Any]:
    mid = _upload(api, truth_and_log[2])
    r = api.post("/api/calibrations", json={"measurement_ids": [mid]})
    assert r.status_code == 202, r.text
    job = wait_job(api, f"/api/calibrations/{r.json()['id']}", timeout_s=300.0)
    assert job["status"] == "done", job.get("error")
    assert job["measurement_ids"] == [mid]
    return job


def test_measured_log_calibrates_to_the_true_valves(
    measured_calibration: dict[str, Any], truth_and_log: tuple[np.ndarray, np.ndarray, bytes]
) -> None:
    g, sh, _ = truth_and_log
    job = measured_calibration
    for v in job["valves"]:
        assert v["identified"], v["reason"]
        i = v["valve"] - 1
        if v["valve"] != 4:  # the least excited valve on this boom (docs/calibration.md)
            assert abs(v["gain_error"] - g[i]) <= 0.03, v
            assert abs(v["deadband_shift_pct"] - sh[i]) <= 1.0, v
    assert all(fid is not None for fid in job["flowmap_ids"])
    assert job["true_valves"] is None
    # the plant fitted with the valves is kept with the calibration
    plant = job["plant"]
    assert 0.6 * 7.0e8 < plant["beta_e_pa"] < 0.95 * 7.0e8  # the rig's β_e is 0.8 × nominal
    assert plant["beta_e_std_pa"] > 0.0 and plant["sensor_delay_s"] >= 0.0
    assert plant["lag_s"] == 0.006 and plant["hysteresis_pct"] == 2.0  # the data-sheet values


def test_the_calibration_predicts_a_fresh_log_of_the_machine(
    api: httpx.Client, measured_calibration: dict[str, Any]
) -> None:
    """Validation of another log of the same valves (another plan length and noise) with the
    calibration: its maps and its fitted plant, against the catalogue maps and the nominal
    plant (docs/calibration.md, §Model validation)."""
    from progvalve.measured_log import read_measured_log
    from progvalve.validation import ReplayPlant, validate_log

    fresh = _rig_log(_valves(1)[2], 30.0, seed=7)
    mid = _upload(api, fresh)
    cat = api.post("/api/validations", json={"measurement_id": mid})
    assert cat.status_code == 200, cat.text
    assert cat.json()["plant"]["source"] == "nominal"
    body = {"measurement_id": mid, "calibration_id": measured_calibration["id"]}
    r = api.post("/api/validations", json=body)
    assert r.status_code == 200, r.text
    cal = r.json()
    assert cal["plant"]["source"] == "calibration"
    assert cal["plant"]["beta_e_pa"] == measured_calibration["plant"]["beta_e_pa"]
    assert [m["source"] for m in cal["maps"]] == ["calibrated"] * 5
    assert cal["fit_p1_pct"] >= 70.0 and cal["fit_p2_pct"] >= 70.0, cal[
        "fit_p1_pct"
    ]  # the chambers rest shut in the dwells, where an open-loop replay keeps its offset
    assert cal["fit_p1_pct"] > cat.json()["fit_p1_pct"]
    assert cal["fit_p2_pct"] > cat.json()["fit_p2_pct"]
    # the service's figures are the library's replay of the stored maps and parameters
    from progvalve.flowmap import parse_flowmap_csv

    maps = [
        parse_flowmap_csv(api.get(f"/api/flowmaps/{fid}/csv").content, name=fid)
        for fid in measured_calibration["flowmap_ids"]
    ]
    series = read_measured_log(fresh, max_current_ma=800.0).series
    lib = validate_log(
        series, maps, plant=ReplayPlant.from_parameters(measured_calibration["plant"])
    )
    assert cal["fit_p1_pct"] == pytest.approx(lib.fit_p1_pct, rel=1e-9)
    assert cal["fit_p2_pct"] == pytest.approx(lib.fit_p2_pct, rel=1e-9)
    ideal = api.post("/api/validations", json={**body, "profile": "ideal"}).json()
    assert ideal["plant"]["profile"] == "ideal" and ideal["plant"]["source"] == "nominal"
    assert ideal["fit_p1_pct"] < cal["fit_p1_pct"]
    bad = api.post("/api/validations", json={**body, "profile": "real"})
    assert bad.status_code == 422 and "profile" in bad.text


def test_measured_calibration_refusals_store_nothing(api: httpx.Client) -> None:
    before = len(api.get("/api/calibrations").json())
    r = api.post("/api/calibrations", json={"measurement_ids": ["meas_nope"]})
    assert r.status_code == 404 and "meas_nope" in r.text
    r = api.post("/api/calibrations", json={"measurement_ids": ["a", "b"]})
    assert r.status_code == 404 and "a, b" in r.text  # both named
    r = api.post("/api/calibrations", json={"measurement_ids": ["a", "a"]})
    assert r.status_code == 422 and "measurement_ids" in r.text and "twice" in r.text
    r = api.post("/api/calibrations", json={"measurement_ids": [f"m{i}" for i in range(11)]})
    assert r.status_code == 422 and "measurement_ids" in r.text
    r = api.post("/api/calibrations", json={"measurement_ids": ["a"], "run_ids": ["b"]})
    assert r.status_code == 422 and "measurement_ids" in r.text
    r = api.post("/api/calibrations", json={})
    assert r.status_code == 422 and "run_ids" in r.text
    r = api.post("/api/calibrations", json={"measurement_ids": ["a"], "lag_s": -1})
    assert r.status_code == 422 and "lag_s" in r.text
    assert len(api.get("/api/calibrations").json()) == before
