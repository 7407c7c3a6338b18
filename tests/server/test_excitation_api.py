"""``GET /api/excitation.csv``: the plan as CSV, its duration, 422 naming the field."""

from __future__ import annotations

import csv
import io

from fastapi.testclient import TestClient

from progvalve.excitation import excitation_plan


def test_excitation_csv_is_the_plan(client: TestClient) -> None:
    r = client.get("/api/excitation.csv", params={"duration_s": 12})
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(r.text)))
    plan = excitation_plan(12.0)
    assert len(rows) == plan.t_s.size
    assert [row["mode"] for row in rows] == list(plan.mode)
    assert float(rows[-1]["t_s"]) == 12.0


def test_excitation_csv_default_duration(client: TestClient) -> None:
    rows = list(csv.DictReader(io.StringIO(client.get("/api/excitation.csv").text)))
    assert float(rows[-1]["t_s"]) == 40.0


def test_excitation_csv_refuses_a_duration_out_of_range(client: TestClient) -> None:
    for bad in ("61", "1", "abc"):
        r = client.get("/api/excitation.csv", params={"duration_s": bad})
        assert r.status_code == 422
        assert "duration_s" in r.text
