"""Deployable parameter sets and MATLAB downloads through the API (real app, SQLite, worker)."""

from __future__ import annotations

import hashlib
import io
import json
import re
import shutil
import subprocess
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import scipy.io
from fastapi.testclient import TestClient

from tests.server.conftest import REPO, wait_run
from tests.server.test_calibrations import excitation_config, start_run, wait_job


@pytest.fixture(scope="module")
def calibration(run_client: TestClient) -> dict[str, Any]:
    ids = [start_run(run_client, excitation_config(v, "auto")) for v in (0.4, 1.0)]
    for rid in ids:
        assert wait_run(run_client, rid, timeout_s=600.0)["status"] == "done"  # cold compile
    r = run_client.post("/api/calibrations", json={"run_ids": ids, "max_current_ma": 800})
    assert r.status_code == 202, r.text
    cal = wait_job(run_client, f"/api/calibrations/{r.json()['id']}", timeout_s=120.0)
    assert cal["status"] == "done", cal
    return cal


def _arrays(header: str) -> dict[str, list[float]]:
    out = {}
    for m in re.finditer(r"static const double (\w+)(?:\[[^\]]*\])+ = \{(.*?)\};", header):
        out[m.group(1)] = [float(x) for x in re.findall(r"[-+0-9.eE]+", m.group(2))]
    return out


def _compiles(header: str, tmp_path: Path) -> None:
    (tmp_path / "controller.h").write_text(header)
    (tmp_path / "use.c").write_text(
        '#include "controller.h"\n'
        "double use(void) { return pv_v5_q_m3_s[PV_V5_N_DP - 1][PV_V5_N_CMD - 1] + PV_GAIN_K3; }\n"
    )
    proc = subprocess.run(
        [
            "gcc",
            "-std=c99",
            "-Wall",
            "-Werror",
            "-Wno-unused-const-variable",
            "-fsyntax-only",
            str(tmp_path / "use.c"),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr + header[:2000]


@pytest.mark.slow
def test_calibration_controller_json_holds_its_maps_settings_and_provenance(
    run_client: TestClient, calibration: dict[str, Any]
) -> None:
    cid = calibration["id"]
    r = run_client.get(f"/api/calibrations/{cid}/controller.json")
    assert r.status_code == 200, r.text
    doc = r.json()
    prov = doc["provenance"]
    assert prov["calibration_id"] == cid
    created = datetime.fromisoformat(prov["created_at"])
    assert created == datetime.fromisoformat(calibration["created_at"])
    assert prov["source_runs"] == calibration["run_ids"]
    assert prov["progvalve_version"] == run_client.get("/api/health").json()["version"]
    assert doc["catalogue"]["sha256"] == calibration["flowmap_sha256"]
    fm_id = doc["catalogue"]["flowmap_id"]
    if fm_id is not None:
        stored = run_client.get(f"/api/flowmaps/{fm_id}/csv").content
        assert doc["catalogue"]["sha256"] == hashlib.sha256(stored).hexdigest()
    assert len(doc["valves"]) == 5
    n_calibrated = 0
    for v, fm_id in zip(doc["valves"], calibration["flowmap_ids"], strict=True):
        if fm_id is None:
            assert v["source"] == "catalogue"
            continue
        n_calibrated += 1
        assert v["source"] == "calibrated"
        grid = run_client.get(f"/api/flowmaps/{fm_id}").json()["grid"]
        assert v["command_pct"] == grid["command_pct"]
        assert v["dp_pa"] == grid["dp_pa"]
        assert v["q_m3_s"] == grid["q_m3_s"]
    assert n_calibrated >= 1
    assert doc["amplifier"] == calibration["amplifier_settings"]
    assert doc["amplifier"][0]["threshold_ma"] is not None  # the 800 mA coil
    assert doc["gains"]["k3"] > 0 and len(doc["adaptation"]["gamma"]) == 4
    assert doc["theta_bounds"]["lo"][0] < doc["theta_bounds"]["hi"][0]
    assert doc["units"]["valves[].q_m3_s"] == "m³/s" and doc["units"]["gains.k1"] == "1/s"


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")
def test_calibration_controller_h_compiles_with_the_json_numbers(
    run_client: TestClient, calibration: dict[str, Any], tmp_path: Path
) -> None:
    cid = calibration["id"]
    doc = run_client.get(f"/api/calibrations/{cid}/controller.json").json()
    r = run_client.get(f"/api/calibrations/{cid}/controller.h")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/x-c")
    assert "attachment" in r.headers["content-disposition"]
    _compiles(r.text, tmp_path)
    arrays = _arrays(r.text)
    for v in doc["valves"]:
        n = v["valve"]
        assert arrays[f"pv_v{n}_q_m3_s"] == [x for row in v["q_m3_s"] for x in row]
        assert arrays[f"pv_v{n}_command_pct"] == v["command_pct"]
    assert arrays["pv_amp_rated_command_ma"] == [a["rated_command_ma"] for a in doc["amplifier"]]
    assert cid in r.text


def test_unknown_ids_are_404(run_client: TestClient) -> None:
    for url in (
        "/api/calibrations/nope/controller.json",
        "/api/calibrations/nope/controller.h",
        "/api/tunings/nope/controller.json",
        "/api/measurements/nope/series.mat",
    ):
        r = run_client.get(url)
        assert r.status_code == 404, (url, r.text)
        assert "detail" in r.json()


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")
def test_tuning_controller_set_carries_the_tuned_gains(
    run_client: TestClient, tmp_path: Path
) -> None:
    body = {"scenario": {"duration_s": 1.0, "payload_kg": 10.0}, "max_evals": 3}
    r = run_client.post("/api/tunings", json=body)
    assert r.status_code == 202, r.text
    tid = r.json()["id"]
    tuning = wait_job(run_client, f"/api/tunings/{tid}", timeout_s=120.0)
    assert tuning["status"] == "done", tuning
    doc = run_client.get(f"/api/tunings/{tid}/controller.json").json()
    assert doc["gains"] == tuning["gains"]
    assert doc["adaptation"]["gamma"] == tuning["adaptation"]["gamma"]
    assert doc["provenance"]["tuning_id"] == tid
    assert [v["source"] for v in doc["valves"]] == ["catalogue"] * 5
    h = run_client.get(f"/api/tunings/{tid}/controller.h").text
    _compiles(h, tmp_path)
    defines = dict(re.findall(r"#define (PV_GAIN_\w+) (\S+)", h))
    for k, v in tuning["gains"].items():
        assert float(defines[f"PV_GAIN_{k.upper()}"]) == v


@pytest.mark.slow
def test_run_series_mat_loads_with_the_json_series(
    run_client: TestClient, calibration: dict[str, Any]
) -> None:
    rid = calibration["run_ids"][0]
    r = run_client.get(f"/api/runs/{rid}/series.mat")
    assert r.status_code == 200
    mat = scipy.io.loadmat(io.BytesIO(r.content))
    js = run_client.get(f"/api/runs/{rid}/series", params={"fields": "t_s,p1_pa,u2_pct"}).json()
    for name in ("t_s", "p1_pa", "u2_pct"):
        assert mat[name].shape == (js["length"], 1)
        np.testing.assert_array_equal(mat[name][:, 0], js["columns"][name])
    assert json.loads(str(mat["config_json"][0]))["controller"] == "drc"


@pytest.fixture(scope="module")
def rig_log() -> bytes:
    """A measured log of a 2 s rig-profile run with the calibration runs' valves."""
    from progvalve import simulate
    from progvalve.measured_log import write_measured_log

    cfg = excitation_config(0.6, "auto")
    res = simulate({**cfg, "controller": "arc", "profile": "rig", "duration_s": 2.0})
    buf = io.StringIO()
    write_measured_log(res, buf, rate_hz=500.0)
    return buf.getvalue().encode()


def test_measurement_series_mat_loads_with_the_json_series(
    run_client: TestClient, rig_log: bytes
) -> None:
    r = run_client.post(
        "/api/measurements", files={"file": ("rig.csv", rig_log, "text/csv")}, data={"name": "r"}
    )
    assert r.status_code == 201, r.text
    mid = r.json()["id"]
    m = run_client.get(f"/api/measurements/{mid}/series.mat")
    assert m.status_code == 200 and "attachment" in m.headers["content-disposition"]
    mat = scipy.io.loadmat(io.BytesIO(m.content))
    js = run_client.get(f"/api/measurements/{mid}/series").json()
    assert js["length"] == 1001
    for name in js["fields"]:
        np.testing.assert_array_equal(mat[name][:, 0], js["columns"][name])
    assert str(mat["measurement_id"][0]) == mid
    assert run_client.delete(f"/api/measurements/{mid}").status_code == 204
    assert run_client.get(f"/api/measurements/{mid}/series.mat").status_code == 404


def _upload(client: TestClient, data: bytes) -> str:
    """Store the log as a measurement of the calling test's own (the module's tests upload one
    rig log each, which the store would otherwise refuse as a duplicate)."""
    r = client.post(
        "/api/measurements",
        files={"file": ("rig.csv", data, "text/csv")},
        data={"allow_duplicate": "true"},
    )
    assert r.status_code == 201, r.text
    mid: str = r.json()["id"]
    return mid


@pytest.mark.slow
def test_validation_replays_the_log_and_fits_better_with_calibrated_maps(
    run_client: TestClient, rig_log: bytes, calibration: dict[str, Any]
) -> None:
    from progvalve.measured_log import read_measured_log
    from progvalve.validation import validate_log

    mid = _upload(run_client, rig_log)
    r = run_client.post("/api/validations", json={"measurement_id": mid})
    assert r.status_code == 200, r.text
    cat = r.json()
    assert cat["n_samples"] == 1001 and [m["source"] for m in cat["maps"]] == ["catalogue"] * 5
    # the service's figures are the library's on the same log
    lib = validate_log(read_measured_log(rig_log).series)
    assert cat["fit_p1_pct"] == pytest.approx(lib.fit_p1_pct, rel=1e-12)
    assert cat["fit_p2_pct"] == pytest.approx(lib.fit_p2_pct, rel=1e-12)
    assert cat["columns"]["p1_pred_pa"] == lib.p1_predicted_pa.tolist()
    assert cat["columns"]["p1_meas_pa"][0] == cat["columns"]["p1_pred_pa"][0]

    body = {"measurement_id": mid, "calibration_id": calibration["id"], "every": 10}
    cal = run_client.post("/api/validations", json=body).json()
    assert "calibrated" in [m["source"] for m in cal["maps"]]
    assert len(cal["columns"]["t_s"]) == 101
    assert cal["fit_p1_pct"] > cat["fit_p1_pct"]
    assert cal["fit_p2_pct"] > cat["fit_p2_pct"]


def test_bad_validation_requests(run_client: TestClient, rig_log: bytes) -> None:
    r = run_client.post("/api/validations", json={"measurement_id": "nope"})
    assert r.status_code == 404 and "nope" in r.json()["detail"]
    mid = _upload(run_client, rig_log)
    r = run_client.post("/api/validations", json={"measurement_id": mid, "calibration_id": "x"})
    assert r.status_code == 404
    r = run_client.post("/api/validations", json={})
    assert r.status_code == 422 and "measurement_id" in r.text
    r = run_client.post("/api/validations", json={"measurement_id": mid, "every": 0})
    assert r.status_code == 422 and "every" in r.text
    r = run_client.post("/api/validations", json={"measurement_id": mid, "flowmap_id": "fm-x"})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "flowmap_id"]
    both = {"measurement_id": mid, "flowmap_id": "fm-x", "calibration_id": "cal-x"}
    r = run_client.post("/api/validations", json=both)
    assert r.status_code == 422 and "not both" in r.text


def test_validation_with_a_chosen_catalogue_map(run_client: TestClient, rig_log: bytes) -> None:
    mid = _upload(run_client, rig_log)
    default = run_client.post("/api/validations", json={"measurement_id": mid}).json()
    text = (REPO / "data" / "flowmaps" / "generic-poppet-30lpm.csv").read_text()
    wider = text.replace("# ", "# scaled: 20 % more flow\n# ", 1)
    rows = [ln.split(",") for ln in wider.splitlines()]
    head = next(i for i, cells in enumerate(rows) if not cells[0].startswith("#"))
    q = rows[head].index("q_lpm")
    for cells in rows[head + 1 :]:
        cells[q] = repr(1.2 * float(cells[q]))
    up = run_client.post(
        "/api/flowmaps",
        files={"file": ("wide.csv", "\n".join(",".join(c) for c in rows) + "\n", "text/csv")},
        data={"name": "wide"},
    )
    assert up.status_code == 201, up.text
    body = {"measurement_id": mid, "flowmap_id": up.json()["id"]}
    r = run_client.post("/api/validations", json=body)
    assert r.status_code == 200, r.text
    wide = r.json()
    assert [m["name"] for m in wide["maps"]] == ["wide"] * 5
    assert wide["columns"]["p1_meas_pa"] == default["columns"]["p1_meas_pa"]
    assert wide["columns"]["p1_pred_pa"] != default["columns"]["p1_pred_pa"]
