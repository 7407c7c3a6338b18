"""``POST /api/flowmaps/chart`` and ``/chart/render`` through a real ``progvalve serve``.

The floors: a vendor-style vector PDF of flow against command at four pressure drops, and the
same chart as a 100 dpi PNG, become maps within 2 % (PDF) and 3 % (PNG) of full-scale flow at
every command from 5 to 100 % on the four curves; a colour on no curve is refused naming the
curve; refusals store nothing; a file beyond the reader's time or memory is refused and the
service carries on (docs/chart-digitising.md).
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import time
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from numpy.testing import assert_allclose

from progvalve.flowmap import FlowMap
from tests.chartmaker import Chart, command_chart, command_errors_pct_fs, loop_chart
from tests.server.serverproc import running_server, server_env

FINISHED = ("done", "failed", "cancelled")


@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[httpx.Client]:
    data_dir = tmp_path_factory.mktemp("chart-store")
    with (
        running_server(data_dir, data_dir / "server.log") as srv,
        httpx.Client(base_url=srv.url, timeout=120.0) as client,
    ):
        yield client


@pytest.fixture(scope="module")
def pdf_chart() -> Chart:
    return command_chart("pdf")


@pytest.fixture(scope="module")
def png_chart() -> Chart:
    return command_chart("png", 100)


def post_chart(
    api: httpx.Client, chart: Chart, spec: dict[str, Any] | None = None, **form: str
) -> httpx.Response:
    kind = {"pdf": "application/pdf", "png": "image/png", "jpeg": "image/jpeg"}[chart.fmt]
    return api.post(
        "/api/flowmaps/chart",
        files={"file": (f"vendor-sheet.{chart.fmt}", chart.data, kind)},
        data={"spec": json.dumps(spec or chart.spec), **form},
    )


def grid_map(grid: dict[str, Any]) -> FlowMap:
    return FlowMap(
        name="read",
        command_pct=np.array(grid["command_pct"]),
        dp_pa=np.array(grid["dp_pa"]),
        q_m3_s=np.array(grid["q_m3_s"]),
    )


def map_ids(api: httpx.Client) -> list[str]:
    return [m["id"] for m in api.get("/api/flowmaps").json()]


def only_error(r: httpx.Response) -> dict[str, Any]:
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert isinstance(detail, list) and len(detail) == 1
    item: dict[str, Any] = detail[0]
    return item


def test_a_vector_pdf_chart_becomes_a_map_within_2_percent(
    api: httpx.Client, pdf_chart: Chart
) -> None:
    r = post_chart(api, pdf_chart, name="Vendor X, 40 L/min")
    assert r.status_code == 201, r.text
    stored = r.json()
    assert stored["source"] == "chart" and stored["kind"] == "catalogue"
    assert stored["name"] == "Vendor X, 40 L/min" and (stored["n_dp"], stored["n_u"]) == (4, 41)
    detail = api.get(f"/api/flowmaps/{stored['id']}").json()
    err = command_errors_pct_fs(pdf_chart, grid_map(detail["grid"]))
    assert err.shape == (4, 96)  # every command 5, 6, ..., 100 % on the four curves
    assert err.max() <= 2.0, err.max(axis=1)
    prov = detail["provenance"]
    assert prov["file_sha256"] == hashlib.sha256(pdf_chart.data).hexdigest()
    assert (prov["file_type"], prov["page"], prov["mode"], prov["page_unit"]) == (
        "pdf", 1, "vector", "pt",
    )  # fmt: skip
    assert prov["spec"] == pdf_chart.spec
    assert [c["color"] for c in prov["curves"]] == list(pdf_chart.colors)
    assert [c["held_at"] for c in prov["curves"]] == [f"Δp {d:g} bar" for d in (3.5, 7, 14, 28)]
    curve = prov["curves"][2]
    assert curve["method"] == "vector" and curve["n_points"] == 21
    assert_allclose(curve["x"], pdf_chart.truth.command_pct, atol=1e-6)
    assert_allclose(curve["y"], pdf_chart.truth.q_m3_s[2] * 60_000.0, atol=1e-5)
    # the page positions are where the curve was drawn
    assert_allclose(
        curve["page_xy"], pdf_chart.to_page(np.array(curve["x"]), np.array(curve["y"])), atol=0.01
    )
    # the stored CSV is the one the chart made, and it reads back as the same grid
    text = api.get(f"/api/flowmaps/{stored['id']}/csv").text
    rows = list(csv.reader(line for line in text.splitlines() if not line.startswith("#")))
    assert rows[0] == ["command_pct", "dp_bar", "q_lpm"] and len(rows) == 1 + 4 * 41
    assert prov["file_sha256"] in text
    listed = {m["id"]: m for m in api.get("/api/flowmaps").json()}
    assert listed[stored["id"]]["source"] == "chart" and "provenance" not in listed[stored["id"]]
    # the same chart again: 409 with the stored map, nothing new
    before = map_ids(api)
    again = post_chart(api, pdf_chart, name="another name")
    assert again.status_code == 409 and again.json()["existing"]["id"] == stored["id"]
    assert map_ids(api) == before


def test_the_same_chart_as_a_100_dpi_png_is_within_3_percent(
    api: httpx.Client, png_chart: Chart
) -> None:
    r = post_chart(api, png_chart)
    assert r.status_code == 201, r.text
    stored = r.json()
    assert stored["name"] == "vendor-sheet"
    detail = api.get(f"/api/flowmaps/{stored['id']}").json()
    err = command_errors_pct_fs(png_chart, grid_map(detail["grid"]))
    assert err.max() <= 3.0, err.max(axis=1)
    prov = detail["provenance"]
    assert (prov["file_type"], prov["mode"], prov["page_unit"]) == ("png", "raster", "px")
    for c in prov["curves"]:
        assert c["method"] == "raster" and c["columns"] > 200
        assert 0 <= c["columns_without_trace"] < 0.05 * c["columns"]
        assert c["n_points"] == len(c["page_xy"]) == len(c["x"]) == len(c["y"])


def test_a_colour_on_no_curve_is_refused_naming_the_curve_and_nothing_is_stored(
    api: httpx.Client, pdf_chart: Chart, png_chart: Chart
) -> None:
    before = map_ids(api)
    for chart in (pdf_chart, png_chart):
        spec = json.loads(json.dumps(chart.spec))
        spec["curves"][2]["pick"] = {"color": "#00ffff"}
        item = only_error(post_chart(api, chart, spec))
        assert item["type"] == "chart_error"
        assert item["loc"] == ["body", "spec", "curves", 2, "pick", "color"]
        assert item["field"] == "spec.curves[2].pick.color" and item["curve"] == 2
        assert "no line of colour #00ffff" in item["msg"]
        dry = post_chart(api, chart, spec, dry_run="true")
        assert dry.status_code == 422 and only_error(dry)["curve"] == 2
    assert map_ids(api) == before


def test_a_dry_run_answers_with_points_and_map_and_stores_nothing(
    api: httpx.Client, pdf_chart: Chart
) -> None:
    before = map_ids(api)
    spec = {**pdf_chart.by_point(), "grid": {"step": 5}}
    for form, body in (({"dry_run": "true"}, spec), ({}, {**spec, "dry_run": True})):
        r = post_chart(api, pdf_chart, body, **form)
        assert r.status_code == 200, r.text
        preview = r.json()
        assert preview["dry_run"] is True and "id" not in preview
        assert (preview["n_dp"], preview["n_u"]) == (4, 21)
        assert preview["grid"]["command_pct"] == list(np.arange(0.0, 101.0, 5.0))
        assert command_errors_pct_fs(pdf_chart, grid_map(preview["grid"])).max() < 0.01
        assert [len(c["page_xy"]) for c in preview["provenance"]["curves"]] == [21] * 4
    assert map_ids(api) == before


def test_a_curve_that_is_not_a_function_of_x_is_refused_with_its_columns(
    api: httpx.Client,
) -> None:
    chart, pg = loop_chart("png")
    before = map_ids(api)
    item = only_error(post_chart(api, chart))
    assert item["curve"] == 1 and item["field"] == "spec.curves[1].pick.color"
    assert "not a function of x" in item["msg"] and "image columns" in item["msg"]
    x0, y0, x1, y1 = item["region"]
    assert pg(30, 0)[0] - 5 <= x0 < x1 <= pg(100, 0)[0] + 5 and y0 < y1
    assert map_ids(api) == before


def test_a_page_is_rendered_for_the_browser(api: httpx.Client, pdf_chart: Chart) -> None:
    from PIL import Image

    r = api.post(
        "/api/flowmaps/chart/render",
        files={"file": ("sheet.pdf", pdf_chart.data, "application/pdf")},
        data={"page": "1", "dpi": "144"},
    )
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    w, h = float(r.headers["x-page-width"]), float(r.headers["x-page-height"])
    assert (w, h) == pytest.approx(pdf_chart.page_size)
    assert r.headers["x-page-unit"] == "pt" and float(r.headers["x-page-scale"]) == 2.0
    assert r.headers["x-page-count"] == "1" and r.headers["x-file-type"] == "pdf"
    assert Image.open(io.BytesIO(r.content)).size[0] == round(w * 2)
    item = only_error(
        api.post(
            "/api/flowmaps/chart/render",
            files={"file": ("sheet.pdf", pdf_chart.data)},
            data={"page": "4"},
        )
    )
    assert item["loc"] == ["body", "page"] and "1 page" in item["msg"]
    item = only_error(
        api.post("/api/flowmaps/chart/render", files={"file": ("notes.txt", b"just text")})
    )
    assert item["loc"] == ["body", "file"]


def test_a_foreign_page_cannot_post_a_chart(api: httpx.Client, pdf_chart: Chart) -> None:
    """What a browser adds to a form posted by another site: refused before the file is read."""
    before = map_ids(api)
    cross = {"Origin": "https://evil.example", "Sec-Fetch-Site": "cross-site"}
    for path in ("/api/flowmaps/chart", "/api/flowmaps/chart/render"):
        r = api.post(
            path,
            files={"file": ("sheet.pdf", pdf_chart.data)},
            data={"spec": json.dumps(pdf_chart.spec)},
            headers=cross,
        )
        assert r.status_code == 403, (path, r.text)
    assert map_ids(api) == before


def test_a_run_flies_on_a_map_read_from_a_chart(api: httpx.Client, pdf_chart: Chart) -> None:
    """The digitised map is a catalogue map like any other: a real simulation runs on it."""
    spec = {**pdf_chart.spec, "grid": {"step": 10}}
    r = post_chart(api, pdf_chart, spec, name="for a run")
    assert r.status_code == 201, r.text
    fm_id = r.json()["id"]
    run = api.post("/api/runs", json={"flowmap_id": fm_id, "duration_s": 1.0}).json()
    deadline = time.monotonic() + 900  # a cold server compiles its kernels first
    while (state := api.get(f"/api/runs/{run['id']}").json())["status"] not in FINISHED:
        assert time.monotonic() < deadline
        time.sleep(0.2)
    assert state["status"] == "done", state
    assert state["flowmap_id"] == fm_id
    assert api.delete(f"/api/flowmaps/{fm_id}").status_code == 204


# -- limits ----------------------------------------------------------------------------------


def one_page_pdf(content: bytes) -> bytes:
    """A minimal PDF whose one page has ``content`` as its (deflated) content stream."""
    stream = zlib.compress(content, 9)
    objects = [
        b"<< /Type /Catalog /Pages 2 0 R >>",
        b"<< /Type /Pages /Kids [3 0 R] /Count 1 >>",
        b"<< /Type /Page /Parent 2 0 R /MediaBox [0 0 400 300] /Contents 4 0 R >>",
        b"<< /Length %d /Filter /FlateDecode >>\nstream\n%s\nendstream" % (len(stream), stream),
    ]
    out = io.BytesIO()
    out.write(b"%PDF-1.4\n")
    offsets = []
    for i, obj in enumerate(objects, 1):
        offsets.append(out.tell())
        out.write(b"%d 0 obj\n%s\nendobj\n" % (i, obj))
    xref = out.tell()
    out.write(b"xref\n0 %d\n0000000000 65535 f \n" % (len(objects) + 1))
    for off in offsets:
        out.write(b"%010d 00000 n \n" % off)
    out.write(
        b"trailer\n<< /Size %d /Root 1 0 R >>\nstartxref\n%d\n%%%%EOF\n" % (len(objects) + 1, xref)
    )
    return out.getvalue()


SPEC_400x300 = {
    "x": {"unit": "pct", "ref": [{"at": [50, 250], "value": 0}, {"at": [350, 250], "value": 100}]},
    "y": {"unit": "lpm", "ref": [{"at": [50, 250], "value": 0}, {"at": [50, 50], "value": 40}]},
    "curves": [{"fixed": {"value": 14, "unit": "bar"}, "pick": {"color": "#ff0000"}}],
    "mode": "vector",
}  # fmt: skip


@pytest.fixture(scope="module")
def limited(tmp_path_factory: pytest.TempPathFactory) -> Iterator[httpx.Client]:
    """A server with small chart limits: 600 kB files, 256 MiB and 5 s per reading."""
    data_dir = tmp_path_factory.mktemp("chart-limits")
    env = server_env(
        PROGVALVE_MAX_CHART_BYTES="600000",
        PROGVALVE_CHART_MEMORY_BYTES=str(256 * 1024 * 1024),
        PROGVALVE_CHART_TIMEOUT_S="5",
    )
    with (
        running_server(data_dir, Path(data_dir) / "server.log", env=env) as srv,
        httpx.Client(base_url=srv.url, timeout=120.0) as client,
    ):
        yield client


def test_a_file_over_the_size_limit_gets_413(limited: httpx.Client) -> None:
    before = map_ids(limited)
    big = b"%PDF-1.4\n" + b"0" * 700_000
    r = limited.post(
        "/api/flowmaps/chart",
        files={"file": ("big.pdf", big)},
        data={"spec": json.dumps(SPEC_400x300)},
    )
    assert r.status_code == 413, r.text
    assert map_ids(limited) == before
    assert limited.get("/api/health").json()["limits"]["max_chart_bytes"] == 600_000


def test_a_pdf_that_inflates_beyond_the_memory_limit_is_refused(
    limited: httpx.Client, pdf_chart: Chart
) -> None:
    bomb = one_page_pdf(b" " * (400 * 1024 * 1024))  # 400 MiB of content in 0.4 MB
    assert len(bomb) < 600_000
    t0 = time.monotonic()
    item = only_error(
        limited.post(
            "/api/flowmaps/chart",
            files={"file": ("bomb.pdf", bomb)},
            data={"spec": json.dumps(SPEC_400x300)},
        )
    )
    assert item["loc"] == ["body", "file"] and "memory" in item["msg"], item
    assert time.monotonic() - t0 < 60
    # the service carries on: a real chart still reads
    r = post_chart(limited, pdf_chart, dry_run="true")
    assert r.status_code == 200, r.text


def test_a_pdf_that_takes_too_long_is_stopped(limited: httpx.Client, pdf_chart: Chart) -> None:
    slow = one_page_pdf(b"q Q " * 3_000_000)  # three million operators: about a minute
    t0 = time.monotonic()
    item = only_error(
        limited.post(
            "/api/flowmaps/chart",
            files={"file": ("slow.pdf", slow)},
            data={"spec": json.dumps(SPEC_400x300)},
        )
    )
    assert item["loc"] == ["body", "file"] and "longer than 5 s" in item["msg"], item
    assert time.monotonic() - t0 < 30
    assert post_chart(limited, pdf_chart, dry_run="true").status_code == 200
