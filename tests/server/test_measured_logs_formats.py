"""Measured logs as rig loggers write them, through a real ``progvalve serve`` (uvicorn in a
subprocess, real SQLite, the calibration in its worker): several logs calibrated together,
one log in every binary format stored as the same series and calibrated identically,
the channel inspection, and each refusal naming the channel and storing nothing."""

from __future__ import annotations

import hashlib
import io
import json
import sqlite3
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from progvalve.config import RunConfig
from progvalve.measured_log import write_measured_log
from progvalve.sim import simulate
from progvalve.trajectory import TrajectoryParams
from progvalve.valves import ValveDeviation
from tests.logfiles import FORMATS, OWN_TIME_BASE, SUFFIX, channel_map, log_bytes, log_columns
from tests.server.serverproc import ServerProcess, running_server, server_env
from tests.server.test_calibrations import wait_job
from tests.server.test_calibrations_measured import _valves

UNITS = {"angle": "deg", "pressure": "psi", "command": "ma"}
SEED = 1


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[ServerProcess, Path]]:
    data_dir = tmp_path_factory.mktemp("logformats")
    env = server_env(PROGVALVE_WORKERS="1", PROGVALVE_PRESTART_WORKERS="false")
    with running_server(data_dir, data_dir.parent / f"{data_dir.name}.log", env=env) as srv:
        yield srv, data_dir


@pytest.fixture(scope="module")
def api(server: tuple[ServerProcess, Path]) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server[0].url, timeout=120.0) as c:
        yield c


def machine_valves(seed: int = SEED) -> tuple[np.ndarray, np.ndarray, tuple[ValveDeviation, ...]]:
    """The true valves of the machine: gain errors within ±0.15, shifts within ±3 %."""
    return _valves(seed)


ORDINARY = (("auto", 0.4), ("auto", 1.0), ("standard", 0.4), ("standard", 1.0))
"""The four ordinary logs: normal moves in auto and standard modes at two speeds."""


def ordinary_log(modes: str, v_max_rad_s: float, k: int, seed: int = SEED) -> str:
    """A 20 s rig log of the reference moves at 10 kg on machine ``seed``, as a logger writes
    it: ``;``-separated with decimal commas, psi, degrees and mA of an 800 mA coil, 500 Hz,
    with the mode."""
    res = simulate(
        RunConfig(
            profile="rig",
            duration_s=20.0,
            payload_kg=10.0,
            modes=modes,  # type: ignore[arg-type]
            seed=seed * 10 + k,
            valves=machine_valves(seed)[2],
            trajectory=TrajectoryParams(v_max_rad_s=v_max_rad_s),
        )
    )
    buf = io.StringIO()
    write_measured_log(
        res, buf, units=UNITS, rate_hz=500.0, mode=True, max_current_ma=800.0, delimiter=";"
    )
    return buf.getvalue()


@pytest.fixture(scope="module")
def ordinary_logs() -> list[str]:
    return [ordinary_log(m, v, k) for k, (m, v) in enumerate(ORDINARY)]


def upload(
    api: httpx.Client,
    data: bytes,
    filename: str,
    channels: dict[str, str] | None = None,
) -> httpx.Response:
    form = {"max_current_ma": "800", "allow_duplicate": "true"}
    if channels is not None:
        form["channels"] = json.dumps(channels)
    return api.post(
        "/api/measurements",
        files={"file": (filename, data, "application/octet-stream")},
        data=form,
    )


def uploaded(api: httpx.Client, data: bytes, filename: str, **kw: Any) -> str:
    r = upload(api, data, filename, **kw)
    assert r.status_code == 201, r.text
    mid: str = r.json()["id"]
    return mid


def calibrated(api: httpx.Client, mids: list[str]) -> dict[str, Any]:
    r = api.post("/api/calibrations", json={"measurement_ids": mids})
    assert r.status_code == 202, r.text
    job = wait_job(api, f"/api/calibrations/{r.json()['id']}", timeout_s=600.0)
    assert job["status"] == "done", job.get("error")
    return job


def errors(job: dict[str, Any]) -> tuple[float, float]:
    """Largest gain and shift error of a calibration's five valves (inf if one is missing)."""
    g, sh, _ = machine_valves()
    worst_g = worst_s = 0.0
    for v in job["valves"]:
        if not v["identified"]:
            return float("inf"), float("inf")
        worst_g = max(worst_g, abs(v["gain_error"] - g[v["valve"] - 1]))
        worst_s = max(worst_s, abs(v["deadband_shift_pct"] - sh[v["valve"] - 1]))
    return worst_g, worst_s


# -- several logs ------------------------------------------------------------------------------


def test_four_ordinary_logs_calibrated_together_identify_every_valve(
    api: httpx.Client, ordinary_logs: list[str]
) -> None:
    mids = [
        uploaded(api, text.encode(), f"{m}-{v}.csv")
        for text, (m, v) in zip(ordinary_logs, ORDINARY, strict=True)
    ]
    job = calibrated(api, mids)
    assert job["measurement_ids"] == mids
    worst_g, worst_s = errors(job)
    assert worst_g <= 0.03 and worst_s <= 1.0, (worst_g, worst_s, job["valves"])
    assert all(fid is not None for fid in job["flowmap_ids"])
    # which log identified which valve: the standard-mode logs never open valve 3
    logs = job["logs"]
    assert [log["measurement_id"] for log in logs] == mids
    alone = [[v["identifiable"] for v in log["valves"]] for log in logs]
    assert not alone[2][2] and not alone[3][2], alone
    assert logs[2]["valves"][2]["n_open_samples"] == 0
    assert "valve 3" in (logs[2]["valves"][2]["reason"] or "")
    assert sum(log["n_windows"] for log in logs) * 2 == job["n_samples"]
    assert all(log["mode_source"] == "logged" for log in logs)
    # one plant for the machine; model validation with the joint calibration replays a log
    assert 0.6 * 7.0e8 < job["plant"]["beta_e_pa"] < 0.95 * 7.0e8
    body = {"measurement_id": mids[1], "calibration_id": job["id"]}
    val = api.post("/api/validations", json=body)
    assert val.status_code == 200, val.text
    assert val.json()["plant"]["source"] == "calibration"
    assert [m["source"] for m in val.json()["maps"]] == ["calibrated"] * 5
    cat = api.post("/api/validations", json={"measurement_id": mids[1]}).json()
    assert val.json()["fit_p1_pct"] > cat["fit_p1_pct"]
    # the same log twice, or a log that is not stored, is refused and nothing is queued
    before = len(api.get("/api/calibrations").json())
    twice = api.post("/api/calibrations", json={"measurement_ids": [mids[0], mids[0]]})
    assert twice.status_code == 422 and "twice" in twice.text
    gone = api.post("/api/calibrations", json={"measurement_ids": [mids[0], "ms-nope"]})
    assert gone.status_code == 404 and "ms-nope" in gone.text
    assert len(api.get("/api/calibrations").json()) == before


# -- one log in every format -------------------------------------------------------------------


@pytest.fixture(scope="module")
def one_log_everywhere(
    api: httpx.Client, server: tuple[ServerProcess, Path], ordinary_logs: list[str]
) -> dict[str, dict[str, Any]]:
    """The 1 rad/s auto-mode log uploaded as its CSV and in every binary format with the
    logger's own names and a channel map, each calibrated."""
    csv = ordinary_logs[1]
    cols = log_columns(csv)
    out: dict[str, dict[str, Any]] = {}
    files: dict[str, tuple[bytes, dict[str, str] | None]] = {"csv": (csv.encode(), None)}
    for fmt in FORMATS:
        files[fmt] = (log_bytes(fmt, cols, own_names=True), channel_map(cols, fmt))
    for fmt, (data, chans) in files.items():
        mid = uploaded(api, data, f"rig{SUFFIX.get(fmt, '.csv')}", channels=chans)
        meta = api.get(f"/api/measurements/{mid}").json()
        series = api.get(f"/api/measurements/{mid}/series").json()["columns"]
        out[fmt] = {"id": mid, "data": data, "channels": chans, "meta": meta, "series": series}
    for entry in out.values():
        entry["calibration"] = calibrated(api, [entry["id"]])
    return out


@pytest.mark.parametrize("fmt", FORMATS)
def test_every_format_is_stored_as_the_csvs_series(
    one_log_everywhere: dict[str, dict[str, Any]], server: tuple[ServerProcess, Path], fmt: str
) -> None:
    ref, got = one_log_everywhere["csv"], one_log_everywhere[fmt]
    assert got["meta"]["format"] == fmt
    assert got["meta"]["channel_map"] == got["channels"]
    assert got["meta"]["n_rows"] == ref["meta"]["n_rows"] == 10_001
    assert set(got["series"]) == set(ref["series"])
    q = np.asarray(got["series"]["q_rad"]) - np.asarray(ref["series"]["q_rad"])
    assert np.max(np.abs(q)) <= 1e-6
    for p in ("p1_pa", "p2_pa", "ps_pa"):
        assert np.max(np.abs(np.asarray(got["series"][p]) - ref["series"][p])) <= 1.0, p
    for k in ("t_s", "u1_pct", "u5_pct", "mode"):
        assert np.max(np.abs(np.asarray(got["series"][k]) - ref["series"][k])) <= 1e-9, k
    if fmt in OWN_TIME_BASE:  # no time channel: the waveform's or the channel group's own
        assert "t_s" not in got["channels"]
    # the stored original is the file, byte for byte, under its SHA-256
    assert got["meta"]["sha256"] == hashlib.sha256(got["data"]).hexdigest()
    con = sqlite3.connect(f"file:{server[1] / 'progvalve.sqlite3'}?mode=ro", uri=True)
    try:
        (blob,) = con.execute(
            "SELECT original FROM measurement_data WHERE measurement_id = ?", (got["id"],)
        ).fetchone()
    finally:
        con.close()
    assert bytes(blob) == got["data"]


@pytest.mark.parametrize("fmt", FORMATS)
def test_every_format_calibrates_as_the_csv(
    one_log_everywhere: dict[str, dict[str, Any]], fmt: str
) -> None:
    ref = one_log_everywhere["csv"]["calibration"]
    got = one_log_everywhere[fmt]["calibration"]
    # a format that stores the angle in single precision (TDMS, within 1e-6 rad of the CSV)
    # moves the estimates by far less than their own uncertainty: a thousandth of it
    for a, b in zip(got["valves"], ref["valves"], strict=True):
        assert a["identified"] == b["identified"]
        if not b["identified"]:
            continue
        assert abs(a["gain_error"] - b["gain_error"]) <= 1e-3 * b["gain_error_std"]
        assert (
            abs(a["deadband_shift_pct"] - b["deadband_shift_pct"])
            <= 1e-3 * b["deadband_shift_std_pct"]
        )
    beta, beta_ref = got["plant"]["beta_e_pa"], ref["plant"]["beta_e_pa"]
    assert abs(beta - beta_ref) <= 1e-3 * ref["plant"]["beta_e_std_pa"]
    assert got["n_samples"] == ref["n_samples"]


# -- the channels of a file --------------------------------------------------------------------


def test_inspect_lists_the_channels_and_guesses_their_map(
    api: httpx.Client, server: tuple[ServerProcess, Path], ordinary_logs: list[str]
) -> None:
    cols = log_columns(ordinary_logs[0])
    before = len(api.get("/api/measurements").json())
    data = log_bytes("tdms", cols, own_names=True, units=True)
    r = api.post("/api/log-channels", files={"file": ("x.bin", data)})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["format"] == "tdms" and body["format_name"] == "NI TDMS"
    names = {c["name"]: c for c in body["channels"]}
    assert names["rig/P_head"]["unit"] == "psi" and names["rig/P_head"]["n_samples"] == 10_001
    assert names["rig/P_head"]["time_base"] is not None
    assert body["guess"]["p1_psi"] == "rig/P_head"
    assert body["guess"]["u3_ma"] == "rig/Valve3_cmd"
    assert body["guess"]["q_deg"] == "rig/BoomAngle"
    assert body["guess"]["mode"] == "rig/WorkMode"
    # the guess is a map the upload takes as it is
    up = upload(api, data, "x.tdms", channels=body["guess"])
    assert up.status_code == 201, up.text
    api.delete(f"/api/measurements/{up.json()['id']}")
    csv = api.post("/api/log-channels", files={"file": ("x.csv", ordinary_logs[0])})
    assert csv.json()["format"] == "csv" and csv.json()["guess"]["p1_psi"] == "p1_psi"
    assert len(api.get("/api/measurements").json()) == before


# -- refusals ----------------------------------------------------------------------------------


def _columns_of(ordinary_logs: list[str]) -> dict[str, np.ndarray]:
    cols = log_columns(ordinary_logs[0])
    return {k: v[:2000] for k, v in cols.items()}


def _case(name: str, cols: dict[str, np.ndarray]) -> tuple[bytes, str, dict[str, str] | None]:
    """(file, file name, channel map) of a refused upload."""
    if name == "missing channel":
        return log_bytes("hdf5", cols, own_names=True), "a.h5", {"t_s": "rig/Time"}
    if name == "non-monotonic time":
        bad = dict(cols)
        bad["t_s"] = bad["t_s"].copy()
        bad["t_s"][700] = bad["t_s"][699]
        return log_bytes("parquet", bad), "a.parquet", None
    if name == "unknown unit":
        return log_bytes("parquet", cols, own_names=True), "a.parquet", {"p1_kpa": "P_head"}
    if name == "raster that cannot be resampled":
        short = {k: (v[:1500] if k == "p2_psi" else v) for k, v in cols.items()}
        return log_bytes("mat5", short), "a.mat", None
    if name == "struct with no recognisable channel":
        import scipy.io

        buf = io.BytesIO()
        scipy.io.savemat(buf, {"rig": {"note": "bench 3", "setup": {"gain": 2.0}}})
        return buf.getvalue(), "a.mat", None
    if name == "unreadable file":
        data = log_bytes("hdf5", cols)
        return data[:4096], "a.h5", None  # cut short: the superblock points past the end
    raise AssertionError(name)


REFUSALS = {
    "missing channel": ("rig/Time", "missing channel"),
    "non-monotonic time": ("t_s", "non-monotonic time"),
    "unknown unit": ("P_head", "unknown unit 'kpa'"),
    "raster that cannot be resampled": ("p2_psi", "cannot be resampled"),
    "struct with no recognisable channel": ("rig", "no recognisable channel"),
    "unreadable file": (None, "unreadable HDF5 file"),
}


@pytest.mark.parametrize("case", list(REFUSALS))
def test_a_refused_binary_log_names_the_channel_and_stores_nothing(
    api: httpx.Client, server: tuple[ServerProcess, Path], ordinary_logs: list[str], case: str
) -> None:
    data, filename, chans = _case(case, _columns_of(ordinary_logs))
    con = sqlite3.connect(f"file:{server[1] / 'progvalve.sqlite3'}?mode=ro", uri=True)
    try:
        rows_before = con.execute("SELECT COUNT(*) FROM measurement_data").fetchone()[0]
        r = upload(api, data, filename, channels=chans)
        rows_after = con.execute("SELECT COUNT(*) FROM measurement_data").fetchone()[0]
    finally:
        con.close()
    assert r.status_code == 422, r.text
    (err,) = r.json()["detail"]
    column, problem = REFUSALS[case]
    assert err["type"] == "measured_log_error"
    assert err["column"] == column, err
    assert problem in err["msg"], err["msg"]
    assert rows_after == rows_before


def test_a_bad_channel_map_is_refused_naming_the_field(api: httpx.Client) -> None:
    for text, words in (("{not json", "not JSON"), ('["t_s"]', "JSON object")):
        r = api.post(
            "/api/measurements",
            files={"file": ("a.csv", b"t_s\n")},
            data={"channels": text},
        )
        assert r.status_code == 422 and words in r.text, r.text
        assert r.json()["detail"][0]["loc"] == ["body", "channels"]
