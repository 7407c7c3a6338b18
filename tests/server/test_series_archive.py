"""The stored series (progvalve_server.series_archive): the archive round trip bit for bit,
runs stored in the format before it still read, and every export equal to what is stored."""

from __future__ import annotations

import csv
import io
import sqlite3
from typing import Any

import numpy as np
import pytest
import scipy.io
from fastapi.testclient import TestClient

from progvalve_server import series_archive
from progvalve_server.matfile import mat_name
from progvalve_server.worker import load_series
from tests.server.conftest import SHORT, wait_run


def bits(a: np.ndarray) -> np.ndarray:
    return np.asarray(a, dtype=np.float64).view(np.uint64)


def tricky(n: int) -> dict[str, np.ndarray]:
    """Series of every kind a run logs, and the values a narrowing could get wrong."""
    k = np.arange(n)
    return {
        "t_s": k * 1e-3,
        "smooth": np.sin(k * 1e-3) * 2e6,
        "mode": (k // 700 % 5).astype(np.float64),
        "signed_ints": (k % 300 - 150).astype(np.float64),
        "large_ints": k * 1000.0,
        "zero_signs": np.where(k % 2 == 0, 0.0, -0.0),
        "singles": np.float32(k * 0.1).astype(np.float64),
        "specials": np.where(k % 3 == 0, np.nan, np.where(k % 3 == 1, np.inf, -np.inf)),
        "tiny": k * 1e-310,  # subnormal float64
    }


@pytest.mark.parametrize("n", [0, 1, 5, series_archive.BLOCK_VALUES * 2 + 17])
def test_the_archive_gives_back_every_series_bit_for_bit(n: int) -> None:
    series = tricky(n)
    blob = series_archive.pack(series)
    assert blob.startswith(series_archive.MAGIC)
    back = series_archive.load(blob)
    assert list(back) == list(series)
    for name, values in series.items():
        assert back[name].dtype == np.float64 and np.array_equal(bits(back[name]), bits(values))
    with series_archive.open_archive(blob) as a:
        assert a.format == series_archive.FORMAT and a.fields == tuple(series)
        for every in (1, 2, 7, 65_537):
            kept, chunks = a.chunks("smooth", every)
            got = np.concatenate([np.zeros(0), *chunks])
            assert kept == len(got) and np.array_equal(bits(got), bits(series["smooth"][::every]))


def test_each_series_is_stored_at_the_precision_it_carries_and_smaller_than_npz() -> None:
    n = 12_001
    series = tricky(n)
    blob = series_archive.pack(series)
    with series_archive.open_archive(blob) as a:
        dtypes = {e["name"]: e["dtype"] for e in a._series.values()}  # type: ignore[attr-defined]
    assert dtypes["mode"] == "|i1" and dtypes["signed_ints"] == "<i2"
    assert dtypes["singles"] == "<f4"  # a float32's values
    assert dtypes["zero_signs"] == "<f4"  # -0.0 is not an integer's: kept as a float
    assert dtypes["smooth"] == dtypes["t_s"] == dtypes["tiny"] == "<f8"
    buf = io.BytesIO()
    np.savez_compressed(buf, **series)  # type: ignore[arg-type]
    assert len(blob) < len(buf.getvalue())


def test_a_blob_of_neither_format_is_refused() -> None:
    with pytest.raises(series_archive.ArchiveError, match="neither pvs1 nor npz"):
        series_archive.open_archive(b"not a series archive")


def exports(client: TestClient, rid: str) -> dict[str, Any]:
    js = client.get(f"/api/runs/{rid}/series").json()
    text = client.get(f"/api/runs/{rid}/series.csv").text
    rows = list(csv.reader(io.StringIO(text)))
    mat = scipy.io.loadmat(io.BytesIO(client.get(f"/api/runs/{rid}/series.mat").content))
    return {"json": js, "csv": rows, "mat": mat}


def assert_exports_equal(stored: dict[str, np.ndarray], out: dict[str, Any]) -> None:
    names = list(stored)
    assert out["json"]["fields"] == names and out["csv"][0] == names
    for i, name in enumerate(names):
        values = stored[name]
        js = np.array([np.nan if v is None else v for v in out["json"]["columns"][name]])
        assert np.array_equal(bits(js), bits(values)), name
        column = np.array([float(row[i]) for row in out["csv"][1:]])
        assert np.array_equal(bits(column), bits(values)), name
        assert np.array_equal(bits(out["mat"][mat_name(name)].ravel()), bits(values)), name


def test_a_stored_run_exports_exactly_what_is_stored_in_either_format(
    run_client: TestClient,
) -> None:
    rid = run_client.post("/api/runs", json={**SHORT, "seed": 11}).json()["id"]
    assert wait_run(run_client, rid)["status"] == "done"
    repo = run_client.app.state.progvalve.repo  # type: ignore[attr-defined]
    blob = repo.get_series(rid)
    assert blob.format == series_archive.FORMAT and blob.data.startswith(series_archive.MAGIC)
    stored = load_series(blob.data)
    assert_exports_equal(stored, exports(run_client, rid))

    # the same run as an older release stored it: numpy's deflated npz, format 'npz'
    old = io.BytesIO()
    np.savez_compressed(old, **stored)  # type: ignore[arg-type]
    url = run_client.app.state.progvalve.settings.resolved_database_url  # type: ignore[attr-defined]
    with sqlite3.connect(url.removeprefix("sqlite:///")) as conn:
        conn.execute(
            "UPDATE series SET format = 'npz', data = ? WHERE run_id = ?", (old.getvalue(), rid)
        )
    assert repo.get_series(rid).format == "npz"
    again = load_series(repo.get_series(rid).data)
    assert all(np.array_equal(bits(again[k]), bits(v)) for k, v in stored.items())
    assert_exports_equal(stored, exports(run_client, rid))
    thinned = run_client.get(f"/api/runs/{rid}/series", params={"every": 7, "fields": "p1_pa"})
    assert thinned.json()["columns"]["p1_pa"] == stored["p1_pa"][::7].tolist()
