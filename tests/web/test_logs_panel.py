"""The Logs tab in a real browser against a real ``progvalve serve`` (fixtures in conftest.py):
a rig run's measured series written as a log (degrees, psi, mA, 500 Hz) uploaded through the
file input, listed, shown with the run view's plots and sent to the 3D scene; a refused log;
markup in a log's name; the excitation plan; validation; calibration from a log.

Assertions read what uPlot draws (``window.pv.plots[key].data``), the tab's scene state on the
server (``GET /api/scene/tabs/<id>``) and the API's own answers, not pixels.
"""

from __future__ import annotations

import io
import math
import types
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from playwright.sync_api import expect

from progvalve.measured_log import write_measured_log
from tests.progvalve.test_measured_log import _edit, _log, _text
from tests.web.conftest import (
    Server,
    _open_dashboard,
    open_dashboard,
    serve_dashboard,
    wait_tab,
)
from tests.web.test_dashboard import open_tab, plot_data

pytestmark = pytest.mark.slow  # Chromium

LOG_FIELDS = (
    "t_s",
    "q_meas_rad",
    "p1_meas_pa",
    "p2_meas_pa",
    "ps_pa",
    *(f"u{i}_pct" for i in range(1, 6)),
    "mode",
)
CRAFTED = '<img src=x onerror="parent.pvPwned=1"><script>parent.pvPwned=2</script> rig *B*'


@pytest.fixture(scope="module")
def rig_log(server: Server) -> bytes:
    """A 6 s DRC run on the rig profile, written as its sensors saw it: degrees, psi and mA
    of an 800 mA coil at 500 Hz, with the mode column."""
    run = server.run(
        {"profile": "rig", "controller": "drc", "duration_s": 6, "payload_kg": 25, "log_every": 1}
    )
    assert run["status"] == "done", run.get("error")
    s = server.api.get(
        f"/api/runs/{run['id']}/series", params={"fields": ",".join(LOG_FIELDS)}
    ).json()
    result = types.SimpleNamespace(series={k: np.asarray(v) for k, v in s["columns"].items()})
    buf = io.StringIO()
    write_measured_log(
        result,
        buf,
        units={"angle": "deg", "pressure": "psi", "command": "ma"},
        rate_hz=500.0,
        max_current_ma=800.0,
        mode=True,
        comments=["boom rig, browser test"],
    )
    return buf.getvalue().encode()


@pytest.fixture
def log_file(rig_log: bytes, tmp_path: Path) -> Path:
    path = tmp_path / "rig-run-a.csv"
    path.write_bytes(rig_log)
    return path


def upload(server: Server, data: bytes, **form: Any) -> dict[str, Any]:
    r = server.api.post(
        "/api/measurements",
        files={"file": ("rig.csv", data, "text/csv")},
        data={k: str(v) for k, v in form.items()},
    )
    assert r.status_code == 201, r.text
    rec: dict[str, Any] = r.json()
    return rec


def close(a: list[float | None], b: list[float], rel: float = 1e-9) -> bool:
    return len(a) == len(b) and all(
        x is not None and math.isclose(x, y, rel_tol=rel, abs_tol=1e-9)
        for x, y in zip(a, b, strict=True)
    )


def test_upload_list_view_plots_and_scene(page: Any, server: Server, log_file: Path) -> None:
    fm = server.api.get("/api/flowmaps", params={"kind": "catalogue"}).json()[0]
    open_tab(page, "logs")
    page.set_input_files("#lg-file", str(log_file))
    expect(page.locator("#lg-file-name")).to_contain_text("press Upload")
    expect(page.locator("#lg-name")).to_have_value("rig-run-a")
    page.fill("#lg-name", "boom rig A")
    page.fill("#lg-max-current", "800")
    page.select_option("#lg-flowmap", fm["id"])
    page.click("#lg-upload")
    expect(page.locator("#lg-file-name")).to_contain_text("stored", timeout=30_000)
    row = page.locator("#lg-list tbody tr", has_text="boom rig A")
    expect(row).to_have_count(1)
    rec = next(m for m in server.api.get("/api/measurements").json() if m["name"] == "boom rig A")
    assert rec["flowmap_id"] == fm["id"] and rec["max_current_ma"] == 800.0
    assert rec["has_mode"] and math.isclose(rec["sample_rate_hz"], 500.0, rel_tol=1e-6)
    cells = row.locator("td")
    assert cells.nth(2).text_content() == "500" and cells.nth(3).text_content() == str(
        rec["n_rows"]
    )
    mat = row.locator(".lg-mat").get_attribute("href")
    assert mat == f"/api/measurements/{rec['id']}/series.mat"
    assert server.api.get(mat).status_code == 200
    # View: the run view's plots, drawn from the log's SI series in the page's units
    tab = page.evaluate("window.pv.scene.tabId")
    row.locator(".lg-view").click()
    expect(page.locator("#tab-run")).to_be_visible()
    expect(page.locator("#rv-status")).to_have_text("measured log")
    expect(page.locator("#rv-title")).to_contain_text("boom rig A")
    page.wait_for_function("() => window.pv.plots['run.q'].data[0].length > 100", timeout=30_000)
    s = server.api.get(f"/api/measurements/{rec['id']}/series").json()["columns"]
    t, q = plot_data(page, "run.q")  # a log has no reference q_d: no such series
    assert close(t, s["t_s"]) and close(q, [math.degrees(v) for v in s["q_rad"]])
    _, p1, p2, ps = plot_data(page, "run.p")  # nor an off-side set-point P0
    assert close(p1, [v / 1e5 for v in s["p1_pa"]]) and close(p2, [v / 1e5 for v in s["p2_pa"]])
    assert close(ps, [v / 1e5 for v in s["ps_pa"]])
    for key in ("#pl-q", "#pl-p"):
        legend = page.locator(f"{key} .u-legend")
        expect(legend).not_to_contain_text("q_d")
        expect(legend).not_to_contain_text("P0")
    u = plot_data(page, "run.u")
    for i in range(5):
        assert close(u[i + 1], s[f"u{i + 1}_pct"]), i
    assert close(plot_data(page, "run.mode")[1], s["mode"])
    assert len(set(s["mode"])) > 1  # the band has more than one mode to show
    for hidden in ("#pl-e", "#pl-th1", "#pl-th4"):  # what only a run has
        expect(page.locator(hidden)).to_be_hidden()
    expect(page.locator("#pl-mode")).to_be_visible()
    expect(page.locator("#rv-cards")).to_contain_text("500")
    assert page.get_attribute("#rv-mat", "href") == mat
    # the 3D scene of this page was told to show the log, by id, through the scene's load
    state = wait_tab(server.api, tab, lambda st: st["measurement_id"] == rec["id"])
    assert state["source"] == "measurement" and state["run_id"] is None
    assert state["samples"] > 100 and math.isclose(state["duration_s"], s["t_s"][-1])
    assert "boom rig A" in state["label"]
    page.click("#rv-3d")
    wait_tab(server.api, tab, lambda st: st["playing"] or st["t_s"] > st["start_s"])
    expect(page.locator("#scene-note")).to_contain_text("boom rig A")
    # delete, after the confirmation
    open_tab(page, "logs")
    page.once("dialog", lambda d: d.accept())
    row.locator(".lg-delete").click()
    expect(page.locator("#lg-list tbody tr", has_text="boom rig A")).to_have_count(0)
    assert server.api.get(f"/api/measurements/{rec['id']}").status_code == 404


def test_the_same_file_again_is_refused_naming_the_stored_log(
    page: Any, server: Server, log_file: Path
) -> None:
    first = upload(server, log_file.read_bytes(), name="rig A, Monday", max_current_ma=800)
    open_tab(page, "logs")
    page.set_input_files("#lg-file", str(log_file))
    page.fill("#lg-name", "rig A, again")
    page.fill("#lg-max-current", "800")
    page.click("#lg-upload")
    detail = server.api.post(
        "/api/measurements", files={"file": ("x.csv", log_file.read_bytes(), "text/csv")}
    ).json()["detail"]
    expect(page.locator("#lg-error")).to_have_text(detail)
    assert first["id"] in detail
    expect(page.locator("#lg-name")).to_have_value("rig A, again")  # the form is kept
    assert [m["id"] for m in server.api.get("/api/measurements").json()] == [first["id"]]
    page.click("#lg-open-existing")
    expect(page.locator("#lg-title")).to_have_text("rig A, Monday")
    expect(page.locator("#lg-error")).to_be_hidden()
    # stored again on purpose: a second record of the same bytes
    page.click("#lg-upload")
    expect(page.locator("#lg-duplicate")).to_be_visible()
    page.click("#lg-store-again")
    expect(page.locator("#lg-file-name")).to_contain_text("stored", timeout=30_000)
    stored = server.api.get("/api/measurements").json()
    assert sorted(m["name"] for m in stored) == ["rig A, Monday", "rig A, again"]
    assert len({m["sha256"] for m in stored}) == 1


def test_a_refused_log_shows_the_line_and_column_and_keeps_the_form(
    page: Any, server: Server, tmp_path: Path
) -> None:
    before = server.api.get("/api/measurements").json()
    text = _text(_edit(_log(), 4, "p2_bar", "NaN"))
    bad = tmp_path / "bad-rig.csv"
    bad.write_text(text)
    refusal = server.api.post(
        "/api/measurements", files={"file": ("bad-rig.csv", text.encode(), "text/csv")}
    )
    assert refusal.status_code == 422
    item = refusal.json()["detail"][0]
    assert (item["line"], item["column"]) == (5, "p2_bar")
    open_tab(page, "logs")
    rows = page.locator("#lg-list tbody tr")
    expect(rows).to_have_count(len(before))
    page.set_input_files("#lg-file", str(bad))
    page.fill("#lg-name", "kept name")
    page.fill("#lg-max-current", "900")
    page.click("#lg-upload")
    box = page.locator("#lg-error")
    expect(box).to_be_visible()
    expect(box.locator(".error-head")).to_have_text(item["msg"])  # the server's words, as text
    assert item["msg"].startswith("line 5, column 'p2_bar'")
    expect(box.locator(".bad-line")).to_contain_text("NaN")
    # nothing stored, nothing lost from the form
    assert server.api.get("/api/measurements").json() == before
    expect(rows).to_have_count(len(before))
    expect(page.locator("#lg-name")).to_have_value("kept name")
    expect(page.locator("#lg-max-current")).to_have_value("900")
    expect(page.locator("#lg-file-name")).to_contain_text("bad-rig.csv")
    # a form field's refusal is shown next to it
    page.fill("#lg-max-current", "-1")
    page.click("#lg-upload")
    slot = page.locator('#tab-logs .field-error[data-for="max_current_ma"]')
    expect(slot).to_contain_text("greater than 0")
    assert server.api.get("/api/measurements").json() == before


def test_markup_in_a_log_name_stays_text(
    browser: Any, server: Server, request: pytest.FixtureRequest, rig_log: bytes
) -> None:
    """In the list, the detail, the run view and the real viser client of the 3D scene."""
    rec = upload(server, rig_log, name=CRAFTED, max_current_ma=800)
    with open_dashboard(browser, server, request, real_scene=True) as page:
        tab = page.evaluate("window.pv.scene.tabId")
        frame = page.frame_locator("#scene-frame")
        expect(frame.locator("body")).not_to_contain_text("Connecting", timeout=90_000)
        wait_tab(server.api, tab, lambda s: s["connected"])
        open_tab(page, "logs")
        row = page.locator("#lg-list tbody tr", has_text=rec["id"])
        expect(row.locator(".lg-open")).to_have_text(CRAFTED)
        row.locator(".lg-open").click()
        expect(page.locator("#lg-title")).to_have_text(CRAFTED)
        row.locator(".lg-3d").click()
        expect(page.locator("#rv-title")).to_contain_text(CRAFTED)
        wait_tab(server.api, tab, lambda s: s["measurement_id"] == rec["id"])
        expect(page.locator("#scene-note")).to_contain_text(CRAFTED)
        expect(frame.locator("body")).to_contain_text(CRAFTED, timeout=30_000)  # panel open
        for where in (page.locator("body"), frame.locator("body")):
            assert where.locator("img[src='x']").count() == 0
            assert where.locator("script", has_text="pvPwned").count() == 0
        assert page.evaluate("window.pvPwned") is None
    server.api.delete(f"/api/measurements/{rec['id']}")


def test_the_excitation_plan_downloads_with_what_to_do(
    page: Any, server: Server, tmp_path: Path
) -> None:
    open_tab(page, "logs")
    help_text = page.locator("#lg-exc-help").inner_text()
    for words in ("on your machine", "500 Hz", "upload", "calibrate"):
        assert words in help_text, words
    page.fill("#lg-exc-duration", "20")
    with page.expect_download() as dl:
        page.click("#lg-excitation")
    download = dl.value
    assert download.suggested_filename == "excitation.csv"
    path = tmp_path / "plan.csv"
    download.save_as(str(path))
    lines = path.read_text().strip().splitlines()
    assert lines[0] == "t_s,q_d_rad,qd_dot_rad_s,mode"
    assert math.isclose(float(lines[-1].split(",")[0]), 20.0, abs_tol=0.02)
    url = page.evaluate("window.pv.excitationUrl")
    assert url == "/api/excitation.csv?duration_s=20"
    r = server.api.get(url)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    assert r.text.strip().splitlines() == lines
    # out of range: the server's 422, naming the parameter
    page.fill("#lg-exc-duration", "500")
    page.click("#lg-excitation")
    expect(page.locator("#lg-exc-error")).to_contain_text("duration_s")
    assert server.api.get("/api/excitation.csv?duration_s=500").status_code == 422


def test_validation_shows_the_api_s_fits_and_draws_both_chambers(
    page: Any, server: Server, rig_log: bytes
) -> None:
    rec = upload(server, rig_log, name="validation log", max_current_ma=800)
    open_tab(page, "logs")
    page.click("#lg-refresh")
    page.locator("#lg-list tbody tr", has_text=rec["id"]).locator(".lg-open").click()
    expect(page.locator("#lg-title")).to_have_text("validation log")
    expect(page.locator("#lg-val-maps option")).not_to_have_count(0)
    page.select_option("#lg-val-maps", "")  # the log's catalogue map
    page.click("#lg-validate")
    expect(page.locator("#lg-fit-p1")).not_to_be_empty(timeout=60_000)
    body = page.evaluate("window.pv.validation.body")
    assert body == {"measurement_id": rec["id"]}
    api = server.api.post("/api/validations", json=body).json()
    for side in ("p1", "p2"):
        cell = page.locator(f"#lg-fit-{side}")
        assert float(cell.get_attribute("data-value") or "nan") == api[f"fit_{side}_pct"]
        assert cell.text_content() == f"{api[f'fit_{side}_pct']:.2f}"
    t, p1m, p1p, p2m, p2p = plot_data(page, "log.validation")
    c = api["columns"]
    assert close(t, c["t_s"])
    for drawn, name in ((p1m, "p1_meas_pa"), (p1p, "p1_pred_pa"), (p2m, "p2_meas_pa")):
        assert close(drawn, [v / 1e5 for v in c[name]]), name
    assert close(p2p, [v / 1e5 for v in c["p2_pred_pa"]])
    assert p1p != p1m  # the prediction is the model's, not the measurement
    expect(page.locator("#lg-val-plot .u-legend")).to_contain_text("P1 predicted (bar)")
    expect(page.locator("#lg-val-plant")).to_have_text("rig, nominal")
    # the ideal model instead: the request says so and the page shows the API's other fit
    page.select_option("#lg-val-profile", "ideal")
    page.click("#lg-validate")
    expect(page.locator("#lg-val-plant")).to_have_text("ideal, nominal")
    ideal_body = page.evaluate("window.pv.validation.body")
    assert ideal_body == {**body, "profile": "ideal"}
    ideal = server.api.post("/api/validations", json=ideal_body).json()
    assert ideal["fit_p1_pct"] != api["fit_p1_pct"]
    cell = page.locator("#lg-fit-p1")
    assert float(cell.get_attribute("data-value") or "nan") == ideal["fit_p1_pct"]
    # a 4xx: the server's own text (the log was deleted meanwhile)
    server.api.delete(f"/api/measurements/{rec['id']}")
    page.click("#lg-validate")
    detail = server.api.post("/api/validations", json=body).json()["detail"]
    expect(page.locator("#lg-val-error")).to_have_text(detail)


def test_calibration_from_a_stored_log(page: Any, server: Server, rig_log: bytes) -> None:
    rec = upload(server, rig_log, name="calibration log", max_current_ma=800)
    open_tab(page, "calibration")
    page.click("#cal-refresh")
    pick = page.locator("#cal-logs tbody tr", has_text=rec["id"]).locator("input")
    pick.check()
    expect(page.locator("#cal-lag-ms")).to_have_attribute("placeholder", "default 6")
    page.click("#cal-start")
    rows = page.locator("#cal-estimates tbody tr")
    expect(rows).to_have_count(5, timeout=240_000)
    cal = page.evaluate("window.pv.calibration")
    assert cal["status"] == "done" and cal["measurement_ids"] == [rec["id"]]
    assert cal["run_ids"] == [] and cal["true_valves"] is None
    expect(page.locator("#cal-title")).to_contain_text(f"log {rec['id']}")
    expect(page.locator("#cal-amp tbody tr")).to_have_count(5)
    # the plant fitted with the valves, in the page's units (β_e in bar, the delay in ms)
    expect(page.locator("#cal-plant-box")).to_be_visible()
    plant_rows = page.locator("#cal-plant tbody tr")
    expect(plant_rows).to_have_count(6)
    beta = plant_rows.nth(0).locator("td").nth(1).text_content() or ""
    assert float(beta) == pytest.approx(cal["plant"]["beta_e_pa"] / 1e5, rel=1e-3)
    delay = plant_rows.nth(3).locator("td").nth(1).text_content() or ""
    assert float(delay) == pytest.approx(1e3 * cal["plant"]["sensor_delay_s"], rel=1e-3, abs=1e-6)
    # a log and runs together: the server's refusal, in its words
    runs = server.api.get("/api/runs", params={"status": "done"}).json()
    page.click("#cal-refresh")
    page.locator("#cal-runs tbody tr", has_text=runs[0]["id"]).locator("input").check()
    page.click("#cal-start")
    expect(page.locator("#cal-error")).to_contain_text("not both")


@pytest.fixture(scope="module")
def small_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """A server that takes logs of at most 4000 bytes."""
    yield from serve_dashboard(tmp_path_factory, PROGVALVE_MAX_LOG_BYTES="4000")


def test_a_log_over_the_server_s_limit_is_refused_before_it_is_sent(
    browser: Any,
    small_server: Server,
    request: pytest.FixtureRequest,
    tmp_path: Path,
    rig_log: bytes,
) -> None:
    limit = small_server.api.get("/api/health").json()["limits"]["max_log_bytes"]
    assert limit == 4000
    just_over = rig_log[: limit + 1]  # one byte over: the server reads it and says so
    posts: list[str] = []
    for page in _open_dashboard(browser, small_server, request, real_scene=False):
        page.on("request", lambda r: posts.append(r.url) if r.method == "POST" else None)
        open_tab(page, "logs")
        expect(page.locator("#lg-limit")).to_contain_text("(4000 bytes)")
        big = tmp_path / "big.csv"
        big.write_bytes(just_over)
        page.set_input_files("#lg-file", str(big))
        page.click("#lg-upload")
        expect(page.locator("#lg-error")).to_have_text("the file is over the limit of 4000 bytes")
        assert not any("/api/measurements" in u for u in posts)  # refused before it was sent
        # the server says the same of the same file
        r = small_server.api.post("/api/measurements", files={"file": ("b.csv", just_over)})
        assert r.status_code == 413
        assert r.json()["detail"] == page.locator("#lg-error").text_content()
        assert small_server.api.get("/api/measurements").json() == []


@pytest.fixture(autouse=True)
def _no_left_over_logs(server: Server) -> Iterator[None]:
    yield
    for m in server.api.get("/api/measurements").json():
        server.api.delete(f"/api/measurements/{m['id']}")


def _parquet_log(rig_log: bytes, path: Path, crafted: bool = True) -> dict[str, str]:
    """The rig log as a Parquet file with a logger's own column names and their units (and a
    column named with markup); returns the map of those names that the upload needs."""
    from tests.logfiles import channel_map, log_columns, write_log

    cols = log_columns(rig_log.decode())
    if crafted:
        cols[f"{CRAFTED}_c"] = np.zeros(next(iter(cols.values())).size)
    write_log("parquet", cols, path, own_names=True, units=True)
    return {k: v for k, v in channel_map(cols, "parquet").items() if not k.startswith("<")}


def test_a_binary_logs_channels_are_mapped_and_the_mapping_remembered(
    page: Any, server: Server, rig_log: bytes, tmp_path: Path
) -> None:
    import pyarrow.parquet as pq

    first = tmp_path / "monday.parquet"
    expected = _parquet_log(rig_log, first)
    tbl = pq.read_table(first)  # the logger's own names, and a crafted one
    tbl = tbl.rename_columns([CRAFTED if c.startswith("<") else c for c in tbl.column_names])
    pq.write_table(tbl, first)
    open_tab(page, "logs")
    page.set_input_files("#lg-file", str(first))
    page.wait_for_function("() => window.pv.logChannels?.inspected?.format === 'parquet'")
    assert page.evaluate("window.pv.logChannels.remembered") is False
    expect(page.locator("#lg-format")).to_contain_text("Apache Parquet")
    # the guess from names and units, one row per quantity
    chan = page.locator('#lg-map .lg-map-channel[data-stem="p1"]')
    expect(chan).to_have_value("P_head")
    expect(page.locator('#lg-map .lg-map-unit[data-stem="p1"]')).to_have_value("psi")
    expect(page.locator('#lg-map .lg-map-channel[data-stem="t"]')).to_have_value("Zeit")
    expect(page.locator('#lg-map .lg-map-unit[data-stem="u3"]')).to_have_value("ma")
    expect(page.locator('#lg-map .lg-map-channel[data-stem="mode"]')).to_have_value("WorkMode")
    # the crafted channel name is shown as text, never run
    option = page.locator('#lg-map .lg-map-channel[data-stem="p1"] option', has_text="onerror")
    assert (option.text_content() or "").startswith(CRAFTED)
    assert page.evaluate("window.pvPwned") is None
    # the engineer leaves the supply pressure out (the boom's P_s stands in), then uploads
    page.select_option('#lg-map .lg-map-channel[data-stem="ps"]', "")
    page.fill("#lg-max-current", "800")
    page.fill("#lg-name", "rig A parquet")
    page.click("#lg-upload")
    expect(page.locator("#lg-file-name")).to_contain_text("stored", timeout=30_000)
    rec = next(
        m for m in server.api.get("/api/measurements").json() if m["name"] == "rig A parquet"
    )
    detail = server.api.get(f"/api/measurements/{rec['id']}").json()
    sent = {k: v for k, v in expected.items() if not k.startswith("ps_")}
    assert detail["format"] == "parquet" and detail["channel_map"] == sent
    assert detail["sources"]["ps_pa"] == "default"
    expect(page.locator("#lg-info")).to_contain_text("p1_psi ← P_head")
    # the next file with the same channels gets the same mapping, supply left out
    second = tmp_path / "tuesday.parquet"
    pq.write_table(tbl.slice(0, 2000), second)
    page.set_input_files("#lg-file", str(second))
    page.wait_for_function("() => window.pv.logChannels?.remembered === true")
    expect(page.locator('#lg-map .lg-map-channel[data-stem="ps"]')).to_have_value("")
    expect(page.locator('#lg-map .lg-map-channel[data-stem="p2"]')).to_have_value("P_rod")
    expect(page.locator("#lg-map-note")).to_contain_text("last file with these channels")


def test_calibration_from_several_logs(page: Any, server: Server, rig_log: bytes) -> None:
    names = [f"{CRAFTED} day {k}" for k in (1, 2)]
    half = rig_log.decode().splitlines(keepends=True)
    second = "".join(half[:2] + half[3:]).encode()  # the same log less its first sample
    recs = [
        upload(server, data, name=n, max_current_ma=800)
        for data, n in zip((rig_log, second), names, strict=True)
    ]
    open_tab(page, "calibration")
    page.click("#cal-refresh")
    for rec in recs:
        page.locator("#cal-logs tbody tr", has_text=rec["id"]).locator("input").check()
    page.click("#cal-start")
    expect(page.locator("#cal-estimates tbody tr")).to_have_count(5, timeout=240_000)
    cal = page.evaluate("window.pv.calibration")
    assert cal["status"] == "done"
    assert sorted(cal["measurement_ids"]) == sorted(r["id"] for r in recs)
    expect(page.locator("#cal-title")).to_contain_text("logs ")
    rows = page.locator("#cal-log-coverage tbody tr")
    expect(rows).to_have_count(2)
    for k, log in enumerate(cal["logs"]):
        cells = rows.nth(k).locator("td")
        assert cells.nth(0).text_content() == next(
            r["name"] for r in recs if r["id"] == log["measurement_id"]
        )
        marks = [cells.nth(2 + i).text_content() for i in range(5)]
        assert marks == ["✓" if v["identifiable"] else "—" for v in log["valves"]]
    assert page.evaluate("window.pvPwned") is None
    expect(page.locator("#cal-list tbody tr").first).to_contain_text("2 logs")
