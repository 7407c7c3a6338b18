"""Flow maps: defaults, upload in several units, grid, CSV, delete."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
from fastapi.testclient import TestClient
from numpy.testing import assert_allclose

from progvalve.flowmap import default_flowmap_paths, load_default_flowmap
from progvalve.units import M3_S_PER_LPM
from progvalve_server.main import create_app
from tests.server.conftest import DEFAULT_CSV, make_settings, psi_gpm_csv


def upload(client: TestClient, data: bytes, **form: str) -> dict[str, object]:
    r = client.post("/api/flowmaps", files={"file": ("map.csv", data, "text/csv")}, data=form)
    assert r.status_code == 201, r.text
    out: dict[str, object] = r.json()
    return out


def test_defaults_loaded_once(tmp_path: Path) -> None:
    settings = make_settings(tmp_path)
    with TestClient(create_app(settings)) as c:
        maps = c.get("/api/flowmaps").json()
        assert len(maps) == len(default_flowmap_paths()) >= 1
        assert {m["source"] for m in maps} == {"default"}
        assert (
            maps[0]["sha256"] == hashlib.sha256(default_flowmap_paths()[0].read_bytes()).hexdigest()
        )
    with TestClient(create_app(settings)) as c:
        again = c.get("/api/flowmaps").json()
        assert [m["id"] for m in again] == [m["id"] for m in maps]
        # a deleted default stays deleted
        assert c.delete(f"/api/flowmaps/{maps[0]['id']}").status_code == 204
    with TestClient(create_app(settings)) as c:
        assert all(m["id"] != maps[0]["id"] for m in c.get("/api/flowmaps").json())


def test_upload_get_csv_delete(client: TestClient) -> None:
    fm = upload(client, DEFAULT_CSV, name="catalogue A")
    assert fm["name"] == "catalogue A"
    assert fm["source"] == "upload"
    assert fm["sha256"] == hashlib.sha256(DEFAULT_CSV).hexdigest()
    assert fm["n_dp"] == 7 and fm["n_u"] == 21
    assert fm["warnings"], "the shipped map is mildly non-monotone in ΔP"
    assert any("SYNTHETIC" in c for c in fm["comments"])  # type: ignore[attr-defined]
    detail = client.get(f"/api/flowmaps/{fm['id']}").json()
    ref = load_default_flowmap()
    grid = detail["grid"]
    assert_allclose(grid["command_pct"], ref.command_pct)
    assert_allclose(grid["dp_pa"], ref.dp_pa)
    assert_allclose(np.array(grid["dp_bar"]) * 1e5, ref.dp_pa)
    assert_allclose(np.array(grid["q_lpm"]) * M3_S_PER_LPM, ref.q_m3_s)
    assert_allclose(grid["cracking_pct"], ref.cracking_pct)
    assert grid["q_lpm"][2][-1] == 30.0  # rated 30 L/min at 14 bar and 100 %
    r = client.get(f"/api/flowmaps/{fm['id']}/csv")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/csv")
    assert r.content == DEFAULT_CSV
    listed = [m["id"] for m in client.get("/api/flowmaps").json()]
    assert fm["id"] in listed
    assert client.delete(f"/api/flowmaps/{fm['id']}").status_code == 204
    assert client.get(f"/api/flowmaps/{fm['id']}").status_code == 404


def test_upload_name_defaults_to_file_name(client: TestClient) -> None:
    r = client.post("/api/flowmaps", files={"file": ("vendor-x.csv", DEFAULT_CSV, "text/csv")})
    assert r.status_code == 201
    assert r.json()["name"] == "vendor-x"


def test_upload_psi_gpm(client: TestClient) -> None:
    fm = upload(client, psi_gpm_csv())
    grid = client.get(f"/api/flowmaps/{fm['id']}").json()["grid"]
    ref = load_default_flowmap()
    assert_allclose(grid["dp_pa"], ref.dp_pa, rtol=1e-12)
    assert_allclose(grid["q_m3_s"], ref.q_m3_s, rtol=1e-12, atol=1e-15)


def test_upload_current_ma(client: TestClient) -> None:
    text = DEFAULT_CSV.decode().replace("command_pct", "current_ma")
    rows = []
    for line in text.splitlines():
        if line and line[0].isdigit():
            u, dp, q = line.split(",")
            line = f"{float(u) * 6.0:g},{dp},{q}"  # 600 mA full scale
        rows.append(line)
    data = ("\n".join(rows) + "\n").encode()
    r = client.post("/api/flowmaps", files={"file": ("ma.csv", data)})
    assert r.status_code == 422
    assert r.json()["detail"][0]["column"] == "current_ma"
    fm = upload(client, data, max_current_ma="600")
    assert fm["max_current_ma"] == 600.0
    grid = client.get(f"/api/flowmaps/{fm['id']}").json()["grid"]
    assert_allclose(grid["command_pct"], load_default_flowmap().command_pct)
