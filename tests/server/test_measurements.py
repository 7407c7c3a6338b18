"""Measured logs through a real ``progvalve serve`` (uvicorn in a subprocess, real SQLite):
upload, list, get, series, delete; refused files store nothing, in the database or on disk."""

from __future__ import annotations

import hashlib
import sqlite3
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from numpy.testing import assert_allclose

from progvalve.measured_log import read_measured_log
from tests.progvalve.test_measured_log import P1_PA, Q_RAD, T_S, U_PCT, _edit, _log, _text
from tests.server.serverproc import ServerProcess, running_server, server_env

MAX_LOG_BYTES = 200_000
"""The served limit of a log upload (small, so that a test file can exceed it)."""
LOG = _text(_log(mode=True)).encode()
LOG_MA = _text(_log(command=("ma", 8.0))).encode()  # commands in mA of an 800 mA coil


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[ServerProcess, Path]]:
    data_dir = tmp_path_factory.mktemp("measurements")
    env = server_env(
        PROGVALVE_MAX_LOG_BYTES=str(MAX_LOG_BYTES),
        PROGVALVE_WORKERS="1",
        PROGVALVE_PRESTART_WORKERS="false",
    )
    with running_server(data_dir, data_dir.parent / f"{data_dir.name}.log", env=env) as srv:
        yield srv, data_dir


@pytest.fixture
def api(server: tuple[ServerProcess, Path]) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server[0].url, timeout=30.0) as c:
        yield c
        for m in c.get("/api/measurements").json():  # each test starts from an empty list
            c.delete(f"/api/measurements/{m['id']}")


def _db_rows(data_dir: Path) -> tuple[int, int]:
    """(measurements, measurement_data) rows, read from the store's file directly."""
    con = sqlite3.connect(f"file:{data_dir / 'progvalve.sqlite3'}?mode=ro", uri=True)
    try:
        a = con.execute("SELECT count(*) FROM measurements").fetchone()[0]
        b = con.execute("SELECT count(*) FROM measurement_data").fetchone()[0]
        return int(a), int(b)
    finally:
        con.close()


def _files(data_dir: Path) -> set[str]:
    """Files of the data dir apart from the store's own (its WAL changes with every read)."""
    return {
        str(p.relative_to(data_dir))
        for p in data_dir.rglob("*")
        if p.is_file() and "kernel-cache" not in p.parts
    }


def _upload(api: httpx.Client, data: bytes, **form: Any) -> httpx.Response:
    return api.post(
        "/api/measurements",
        files={"file": ("rig log.csv", data, "text/csv")},
        data={k: str(v) for k, v in form.items()},
    )


def test_upload_list_get_series_delete(api: httpx.Client, server: tuple[Any, Path]) -> None:
    data_dir = server[1]
    fm = api.get("/api/flowmaps").json()[0]["id"]
    r = _upload(api, LOG_MA, name="boom rig 1", max_current_ma=800, flowmap_id=fm)
    assert r.status_code == 201, r.text
    meta = r.json()
    assert meta["name"] == "boom rig 1" and meta["flowmap_id"] == fm
    assert meta["max_current_ma"] == 800.0
    assert meta["sha256"] == hashlib.sha256(LOG_MA).hexdigest()
    assert meta["size_bytes"] == len(LOG_MA)
    assert meta["n_rows"] == T_S.size
    assert meta["sample_rate_hz"] == pytest.approx(500.0)
    assert meta["duration_s"] == pytest.approx(T_S[-1] - T_S[0])
    assert meta["uniform"] is True and meta["has_mode"] is False
    assert meta["sources"]["u1_pct"] == "u1_ma"
    assert meta["ranges"]["p1_pa"] == pytest.approx([P1_PA.min(), P1_PA.max()])
    mid = meta["id"]

    listed = api.get("/api/measurements").json()
    assert [m["id"] for m in listed] == [mid]
    assert api.get(f"/api/measurements/{mid}").json() == meta

    series = api.get(f"/api/measurements/{mid}/series").json()
    assert series["id"] == mid and series["length"] == T_S.size
    assert series["fields"] == meta["fields"]
    assert series["fields"][:2] == ["t_s", "q_rad"]
    assert_allclose(series["columns"]["t_s"], T_S, rtol=1e-12)
    assert_allclose(series["columns"]["q_rad"], Q_RAD, rtol=1e-12)
    assert_allclose(series["columns"]["u3_pct"], U_PCT[2], rtol=1e-12, atol=1e-12)
    # the same thinning and selection as a run's series
    thin = api.get(f"/api/measurements/{mid}/series", params={"fields": "p1_pa", "every": 3})
    assert thin.json()["fields"] == ["p1_pa"]
    assert_allclose(thin.json()["columns"]["p1_pa"], P1_PA[::3], rtol=1e-12)
    unknown = api.get(f"/api/measurements/{mid}/series", params={"fields": "qd_rad"})
    assert unknown.status_code == 422

    # the stored file is the upload byte for byte, and its series parse to what is served
    con = sqlite3.connect(f"file:{data_dir / 'progvalve.sqlite3'}?mode=ro", uri=True)
    (original,) = con.execute(
        "SELECT original FROM measurement_data WHERE measurement_id = ?", (mid,)
    ).fetchone()
    con.close()
    assert bytes(original) == LOG_MA
    parsed = read_measured_log(bytes(original), max_current_ma=800.0)
    assert_allclose(series["columns"]["p2_pa"], parsed.series["p2_pa"], rtol=0)

    assert api.delete(f"/api/measurements/{mid}").status_code == 204
    assert api.get(f"/api/measurements/{mid}").status_code == 404
    assert api.get(f"/api/measurements/{mid}/series").status_code == 404
    assert api.delete(f"/api/measurements/{mid}").status_code == 404
    assert api.get("/api/measurements").json() == []
    assert _db_rows(data_dir) == (0, 0)


def test_mode_column_is_served_as_mode_codes(api: httpx.Client) -> None:
    r = _upload(api, LOG)
    assert r.status_code == 201, r.text
    assert r.json()["name"] == "rig log"  # the file name's stem
    cols = api.get(f"/api/measurements/{r.json()['id']}/series").json()["columns"]
    assert cols["mode"][:5] == [0.0, 1.0, 2.0, 3.0, 4.0]  # HOLD, SE, HSRE, SR, LSRR


@pytest.mark.parametrize(
    ("data", "form", "line", "column"),
    [
        (_text(_edit(_log(), 7, "t_s", "0.1")).encode(), {}, 8, "t_s"),
        (_text(_edit(_log(), 3, "p1_bar", "400")).encode(), {}, 4, "p1_bar"),
        (_text(_edit(_log(), 0, "p2_bar", "p2_kpa")).encode(), {}, 1, "p2_kpa"),
        (LOG_MA, {}, 1, "u1_ma"),  # mA without the max current
        (
            _text(_edit(_log(command=("ma", 8.0)), 5, "u2_ma", "801")).encode(),
            {"max_current_ma": 800},
            6,
            "u2_ma",
        ),
    ],
    ids=["time", "pressure", "unit", "no-max-current", "current"],
)
def test_bad_log_is_422_with_line_and_column_and_stores_nothing(
    api: httpx.Client,
    server: tuple[Any, Path],
    data: bytes,
    form: dict[str, Any],
    line: int,
    column: str,
) -> None:
    data_dir = server[1]
    before = _files(data_dir)
    r = _upload(api, data, **form)
    assert r.status_code == 422, r.text
    (item,) = r.json()["detail"]
    assert item["type"] == "measured_log_error"
    assert (item["line"], item["column"]) == (line, column)
    assert item["msg"].startswith(f"line {line}, column '{column}'")
    assert api.get("/api/measurements").json() == []
    assert _db_rows(data_dir) == (0, 0)
    assert _files(data_dir) == before


def test_unknown_flowmap_id_is_422_naming_the_field(
    api: httpx.Client, server: tuple[Any, Path]
) -> None:
    r = _upload(api, LOG, flowmap_id="fm-000000000000")
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", "flowmap_id"]
    assert _db_rows(server[1]) == (0, 0)


def _big_log(min_bytes: int) -> bytes:
    """A valid log of at least ``min_bytes`` (commented lines pad it)."""
    pad = ("# " + "x" * 98 + "\n") * (min_bytes // 100 + 1)
    return pad.encode() + LOG


def test_over_the_size_limit_is_413_and_stores_nothing(
    api: httpx.Client, server: tuple[Any, Path]
) -> None:
    data_dir = server[1]
    before = _files(data_dir)
    assert api.get("/api/health").json()["limits"]["max_log_bytes"] == MAX_LOG_BYTES
    # within the body limit (which allows for the multipart overhead) but over the file limit
    just_over = _big_log(MAX_LOG_BYTES + 1)
    assert read_measured_log(just_over).n_rows == T_S.size  # valid but for its size
    r = _upload(api, just_over)
    assert r.status_code == 413, r.text
    assert str(MAX_LOG_BYTES) in r.json()["detail"]
    # far over: refused from the declared length before the body is read
    r = _upload(api, _big_log(4 * MAX_LOG_BYTES))
    assert r.status_code == 413, r.text
    assert _db_rows(data_dir) == (0, 0)
    assert _files(data_dir) == before
    # the limit is the logs': the same body to the flow maps is judged by theirs (2 MiB)
    r = api.post("/api/flowmaps", files={"file": ("x.csv", _big_log(4 * MAX_LOG_BYTES))})
    assert r.status_code == 422, r.text


def test_foreign_origin_writes_are_refused(api: httpx.Client, server: tuple[Any, Path]) -> None:
    cross = {"Origin": "https://evil.example", "Sec-Fetch-Site": "cross-site"}
    r = api.post("/api/measurements", files={"file": ("x.csv", LOG, "text/csv")}, headers=cross)
    assert r.status_code == 403, r.text
    assert "cross-site request refused" in r.json()["detail"]
    assert _db_rows(server[1]) == (0, 0)
    mid = _upload(api, LOG).json()["id"]
    assert api.delete(f"/api/measurements/{mid}", headers=cross).status_code == 403
    assert api.get(f"/api/measurements/{mid}").status_code == 200
    assert np.isclose(api.get(f"/api/measurements/{mid}").json()["sample_rate_hz"], 500.0)


def test_duplicate_is_409_naming_the_stored_log_unless_allowed(
    api: httpx.Client, server: tuple[Any, Path]
) -> None:
    data_dir = server[1]
    first = _upload(api, LOG, name="rig A, Monday")
    assert first.status_code == 201, first.text
    first_id = first.json()["id"]
    before = _files(data_dir)
    # the same bytes under another name and settings: refused, naming the stored log
    again = _upload(api, LOG, name="rig A, again", max_current_ma=800)
    assert again.status_code == 409, again.text
    body = again.json()
    assert first_id in body["detail"] and "'rig A, Monday'" in body["detail"]
    assert "allow_duplicate" in body["detail"]
    assert body["existing"]["id"] == first_id
    assert body["existing"]["name"] == "rig A, Monday"
    assert body["existing"]["sha256"] == hashlib.sha256(LOG).hexdigest()
    assert [m["id"] for m in api.get("/api/measurements").json()] == [first_id]
    assert _db_rows(data_dir) == (1, 1)
    assert _files(data_dir) == before
    # asked for, it is stored again, as a log of its own
    allowed = _upload(api, LOG, name="rig A, again", allow_duplicate="true")
    assert allowed.status_code == 201, allowed.text
    second_id = allowed.json()["id"]
    assert second_id != first_id and allowed.json()["sha256"] == body["existing"]["sha256"]
    assert _db_rows(data_dir) == (2, 2)
    # a third upload is refused naming the first stored
    third = _upload(api, LOG, allow_duplicate="false")
    assert third.status_code == 409 and third.json()["existing"]["id"] == first_id
    # one byte more is another file
    other = _upload(api, LOG + b"\n")
    assert other.status_code == 201, other.text
    # once the stored copies are deleted, the file is new again
    for mid in (first_id, second_id, other.json()["id"]):
        assert api.delete(f"/api/measurements/{mid}").status_code == 204
    assert _upload(api, LOG).status_code == 201
    # a value that is not a boolean is named
    bad = _upload(api, LOG_MA, max_current_ma=800, allow_duplicate="perhaps")
    assert bad.status_code == 422 and bad.json()["detail"][0]["loc"] == ["body", "allow_duplicate"]


def _long_log(n_rows: int) -> bytes:
    """A valid log of ``n_rows`` samples at 500 Hz in psi, degrees and %, CRLF line ends."""
    t = np.arange(n_rows) * 0.002
    cols = [
        t,
        np.degrees(0.2 * np.sin(t)),
        (60e5 + 20e5 * np.sin(3 * t)) / 6894.757293168,
        (15e5 + 5e5 * np.cos(2 * t)) / 6894.757293168,
        *(50.0 + 40.0 * np.sin(t * (k + 1)) for k in range(5)),
    ]
    fmt = ",".join(["%.6f", "%.4f", "%.2f", "%.2f", *(["%.3f"] * 5)])
    rows = "\r\n".join(fmt % row for row in zip(*cols, strict=True))
    header = "t_s,q_deg,p1_psi,p2_psi,u1_pct,u2_pct,u3_pct,u4_pct,u5_pct"
    return f"# rig B\r\n{header}\r\n{rows}\r\n".encode()


@pytest.fixture(scope="module")
def large_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    data_dir = tmp_path_factory.mktemp("measurements-large")
    env = server_env(PROGVALVE_WORKERS="1", PROGVALVE_PRESTART_WORKERS="false")
    with running_server(data_dir, data_dir.parent / f"{data_dir.name}.log", env=env) as srv:
        yield srv


def test_log_of_several_chunks_is_read_and_stored_whole(large_server: ServerProcess) -> None:
    data = _long_log(40_000)  # about 3 MB: three chunks of the reader, CRLFs split among them
    assert len(data) > 2.5e6
    expected = read_measured_log(data)
    with httpx.Client(base_url=large_server.url, timeout=120.0) as api:
        r = _upload(api, data)
        assert r.status_code == 201, r.text
        meta = r.json()
        assert meta["n_rows"] == 40_000 and meta["size_bytes"] == len(data)
        assert meta["sha256"] == hashlib.sha256(data).hexdigest()
        assert meta["comments"] == ["rig B"]
        assert meta["ranges"] == {k: list(v) for k, v in expected.ranges.items()}
        fields = ["t_s", "q_rad", "p2_pa", "u5_pct"]
        got = api.get(f"/api/measurements/{meta['id']}/series", params={"fields": ",".join(fields)})
        for name in fields:
            assert_allclose(got.json()["columns"][name], expected.series[name], rtol=0)
        mat = api.get(f"/api/measurements/{meta['id']}/series.mat")
        assert mat.status_code == 200
        assert api.delete(f"/api/measurements/{meta['id']}").status_code == 204
