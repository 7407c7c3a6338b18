"""Calibration from a stored measured log through a real ``progvalve serve``: a rig run's log
(psi, degrees, mA at 500 Hz, no mode column) uploaded and calibrated back to its valves;
refusals name the field and store nothing."""

from __future__ import annotations

import io
import time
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


@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[httpx.Client]:
    data_dir = tmp_path_factory.mktemp("calmeasured")
    env = server_env(PROGVALVE_WORKERS="1", PROGVALVE_PRESTART_WORKERS="false")
    with (
        running_server(data_dir, data_dir.parent / f"{data_dir.name}.log", env=env) as srv,
        httpx.Client(base_url=srv.url, timeout=60.0) as c,
    ):
        yield c


@pytest.fixture(scope="module")
def truth_and_log() -> tuple[np.ndarray, np.ndarray, bytes]:
    rng = np.random.default_rng(1)
    g, sh = rng.uniform(-0.15, 0.15, 5), rng.uniform(-3.0, 3.0, 5)
    valves = tuple(
        ValveDeviation(gain_error=float(a), deadband_shift_pct=float(b))
        for a, b in zip(g, sh, strict=True)
    )
    plan = excitation_plan(40.0)
    res = simulate(
        RunConfig(profile="rig", duration_s=40.0, seed=1, valves=valves), reference=plan.table
    )
    buf = io.StringIO()
    units = {"angle": "deg", "pressure": "psi", "command": "ma"}
    write_measured_log(res, buf, units=units, rate_hz=500.0, max_current_ma=800.0)
    return g, sh, buf.getvalue().encode()


def wait_job(api: httpx.Client, url: str, timeout_s: float = 300.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        job: dict[str, Any] = api.get(url).json()
        if job["status"] in ("done", "failed", "cancelled"):
            return job
        assert time.monotonic() < deadline, f"{url} stuck in {job['status']}"
        time.sleep(0.2)


def test_measured_log_calibrates_to_the_true_valves(
    api: httpx.Client, truth_and_log: tuple[np.ndarray, np.ndarray, bytes]
) -> None:
    g, sh, data = truth_and_log
    up = api.post(
        "/api/measurements",
        files={"file": ("rig.csv", data, "text/csv")},
        data={"max_current_ma": "800"},
    )
    assert up.status_code == 201, up.text
    mid = up.json()["id"]
    r = api.post("/api/calibrations", json={"measurement_ids": [mid]})
    assert r.status_code == 202, r.text
    job = wait_job(api, f"/api/calibrations/{r.json()['id']}")
    assert job["status"] == "done", job.get("error")
    for v in job["valves"]:
        assert v["identified"], v["reason"]
        i = v["valve"] - 1
        if v["valve"] != 4:  # the least excited valve on this boom (docs/calibration.md)
            assert abs(v["gain_error"] - g[i]) <= 0.03, v
            assert abs(v["deadband_shift_pct"] - sh[i]) <= 1.0, v
    assert all(fid is not None for fid in job["flowmap_ids"])
    assert job["true_valves"] is None


def test_measured_calibration_refusals_store_nothing(api: httpx.Client) -> None:
    before = len(api.get("/api/calibrations").json())
    r = api.post("/api/calibrations", json={"measurement_ids": ["meas_nope"]})
    assert r.status_code == 404 and "meas_nope" in r.text
    r = api.post("/api/calibrations", json={"measurement_ids": ["a", "b"]})
    assert r.status_code == 422 and "measurement_ids" in r.text
    r = api.post("/api/calibrations", json={"measurement_ids": ["a"], "run_ids": ["b"]})
    assert r.status_code == 422 and "measurement_ids" in r.text
    r = api.post("/api/calibrations", json={})
    assert r.status_code == 422 and "run_ids" in r.text
    r = api.post("/api/calibrations", json={"measurement_ids": ["a"], "lag_s": -1})
    assert r.status_code == 422 and "lag_s" in r.text
    assert len(api.get("/api/calibrations").json()) == before
