"""The dashboard as a first-time user meets it, in real Chromium against a real
``progvalve serve`` (fixtures in conftest.py): 3D replay from every entry point, upload with
the keyboard alone, validation explained (catalogue and calibrated side by side), the
deployable parameter set of a calibration and of a tuning, before and after a calibration in
Compare, and the smaller things a newcomer trips over (units, labels, refusals, names,
accessibility).

Assertions read the tab's scene state on the server (``GET /api/scene/tabs/<id>``), what uPlot
draws (``window.pv.plots[key].data``), the requests the page sent, the downloads, and the API's
own answers.
"""

from __future__ import annotations

import io
import json
import math
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import scipy.io
from playwright.sync_api import expect

from progvalve.vocabulary import fig3_valve_errors
from tests.progvalve.test_measured_log import _log, _text
from tests.waiting import eventually, wait_status
from tests.web.conftest import Server, next_frames, open_dashboard, wait_tab
from tests.web.test_dashboard import DEFAULT_CSV, open_tab, plot_data
from tests.web.test_logs_panel import rig_log  # noqa: F401 (a fixture of this module too)

pytestmark = pytest.mark.slow  # Chromium

FIG3 = fig3_valve_errors()
TABS = ("run", "flowmaps", "logs", "compare", "batches", "calibration", "tuning")


def upload_log(server: Server, data: bytes, name: str) -> dict[str, Any]:
    r = server.api.post(
        "/api/measurements",
        files={"file": ("rig.csv", data, "text/csv")},
        data={"name": name, "max_current_ma": "800"},  # the rig log's coil
    )
    assert r.status_code == 201, r.text
    rec: dict[str, Any] = r.json()
    return rec


@pytest.fixture(scope="module")
def replay_run(server: Server) -> dict[str, Any]:
    """A finished 6 s run with a payload: long enough to watch its replay advance."""
    run = server.run({"payload_kg": 25, "duration_s": 6, "valves": FIG3})
    assert run["status"] == "done", run.get("error")
    return run


@pytest.fixture(scope="module")
def stored_log(server: Server, rig_log: bytes) -> dict[str, Any]:  # noqa: F811
    return upload_log(server, rig_log, "rig log for the first hour")


def load_requests(page: Any) -> list[dict[str, Any]]:
    """The bodies of the loads this page sent to its tab's scene, in order (kept by
    :func:`record_scene_requests`)."""
    out: list[dict[str, Any]] = page.scene_requests
    return out


def record_scene_requests(page: Any) -> None:
    page.scene_requests = []

    def note(request: Any) -> None:
        if request.method == "POST" and "/api/scene/tabs/" in request.url:
            kind = request.url.rsplit("/", 1)[-1]
            page.scene_requests.append({"kind": kind, **json.loads(request.post_data or "{}")})

    page.on("request", note)


def assert_replays(server: Server, tab: str, **source: str) -> None:
    """The tab's scene shows ``source`` (run_id or measurement_id), plays, and its clock
    advances."""
    ((key, value),) = source.items()
    first = wait_tab(server.api, tab, lambda s: s[key] == value and s["playing"], timeout_s=60)
    wait_tab(server.api, tab, lambda s: s[key] == value and s["t_s"] > first["t_s"] + 0.05)


# ------------------------------------------------------------------------------ 3D replay


def test_3d_replay_plays_from_every_entry_point(
    page: Any, server: Server, replay_run: dict[str, Any], stored_log: dict[str, Any]
) -> None:
    tab = page.evaluate("window.pv.scene.tabId")
    record_scene_requests(page)
    rid, mid = replay_run["id"], stored_log["id"]
    # Recent runs: the run is not shown yet, so showing it loads it too; the replay must win
    page.locator("#run-list tbody tr", has_text=rid).locator(".rl-3d").click()
    expect(page.locator("#rv-title")).to_contain_text(rid)
    page.wait_for_function("() => (window.pv.plots['run.q']?.data[0]?.length || 0) > 100")
    assert_replays(server, tab, run_id=rid)
    loads = [r for r in load_requests(page) if r["kind"] == "load"]
    assert loads and all(r.get("play") is True for r in loads), loads  # no paused second load
    # the run bar's 3D button: from the start again
    server.api.post(f"/api/scene/tabs/{tab}/playback", json={"playing": False, "t_s": 4.0})
    page.click("#rv-3d")
    wait_tab(server.api, tab, lambda s: s["playing"] and s["t_s"] < 4.0)
    assert_replays(server, tab, run_id=rid)
    # the Logs list's 3D button, then the log detail's
    open_tab(page, "logs")
    page.locator("#lg-list tbody tr", has_text=mid).locator(".lg-3d").click()
    expect(page.locator("#rv-title")).to_contain_text(stored_log["name"])
    assert_replays(server, tab, measurement_id=mid)
    open_tab(page, "logs")
    page.locator("#lg-list tbody tr", has_text=mid).locator(".lg-open").click()
    server.api.post(f"/api/scene/tabs/{tab}/load", json={"run_id": rid, "play": False})
    page.click("#lg-3d")
    assert_replays(server, tab, measurement_id=mid)
    loads = [r for r in load_requests(page) if r["kind"] == "load"]
    assert all(r.get("play") is True for r in loads), loads
    # "follow in 3D": a run started from the form is followed, then replayed once finished
    open_tab(page, "run")
    expect(page.locator("#rf-follow-3d")).to_be_checked()
    page.fill('[data-field="duration_s"]', "3")
    page.click("#rf-start")
    expect(page.locator("#rv-status")).to_have_text("done", timeout=120_000)
    started = page.evaluate("location.hash").removeprefix("#run=")
    assert started != rid
    wait_tab(server.api, tab, lambda s: s["run_id"] == started and not s["following"])
    assert_replays(server, tab, run_id=started)
    # unticked: the Run view no longer drives the scene, and the tick is kept
    page.uncheck("#rf-follow-3d")
    sent = len(load_requests(page))
    page.evaluate(
        "window.pv.cursorMoves = 0;"
        "window.addEventListener('progvalve:cursor', () => { window.pv.cursorMoves += 1; })"
    )
    page.click("#rf-start")
    page.wait_for_function("(id) => location.hash !== '#run=' + id", arg=started, timeout=30_000)
    expect(page.locator("#rv-status")).to_have_text("done", timeout=120_000)
    second = page.evaluate("location.hash").removeprefix("#run=")
    page.wait_for_function("() => (window.pv.plots['run.q']?.data[0]?.length || 0) > 100")
    box = page.locator("#pl-q .u-over").bounding_box()
    page.mouse.move(box["x"] + 0.4 * box["width"], box["y"] + 0.5 * box["height"])
    page.wait_for_function("() => window.pv.cursorMoves > 0")  # the plots told the scene
    state = server.api.get(f"/api/scene/tabs/{tab}").json()
    assert state["run_id"] == started != second
    assert load_requests(page)[sent:] == []  # nothing was sent to the scene
    page.reload()
    page.wait_for_function("() => window.pv && window.pv.ready === true")
    expect(page.locator("#rf-follow-3d")).not_to_be_checked()


# ------------------------------------------------------------------------------ keyboard


def focus(page: Any, selector: str, *, back: bool = False, presses: int = 80) -> None:
    """Press Tab (Shift+Tab: ``back``) until ``selector`` has the focus."""
    for _ in range(presses):
        if page.evaluate("(s) => document.activeElement?.matches(s) || false", selector):
            return
        page.keyboard.press("Shift+Tab" if back else "Tab")
    raise AssertionError(f"Tab never reached {selector}")


def test_a_flow_map_is_uploaded_with_the_keyboard_alone(
    page: Any, server: Server, tmp_path: Path
) -> None:
    csv = tmp_path / "keyboard-map.csv"
    csv.write_text(DEFAULT_CSV.read_text().replace("# Oil", "# typed in\n# Oil", 1))
    # a listener from the start: playwright then intercepts file choosers before any opens
    # (enabled only by expect_file_chooser, the first one may open before it is)
    page.on("filechooser", lambda chooser: None)
    # to the tab list, then along it with the arrow keys
    focus(page, 'nav.tabs [role="tab"][aria-selected="true"]')
    page.keyboard.press("ArrowRight")
    expect(page.locator("#tab-flowmaps")).to_be_visible()
    assert page.evaluate("document.activeElement.dataset.tab") == "flowmaps"
    # the drop zone takes the focus, and Enter opens the file chooser
    focus(page, "#fm-drop")
    with page.expect_file_chooser() as chooser:
        page.keyboard.press("Enter")
    chooser.value.set_files(str(csv))
    expect(page.locator("#fm-file-name")).to_contain_text("press Upload")
    focus(page, "#fm-name")
    page.keyboard.press("Control+A")
    page.keyboard.type("typed map")
    focus(page, "#fm-upload")
    page.keyboard.press("Enter")
    expect(page.locator("#fm-file-name")).to_contain_text("stored", timeout=15_000)
    names = [m["name"] for m in server.api.get("/api/flowmaps").json()]
    assert "typed map" in names
    # the Logs tab's drop zone opens its chooser the same way (Space, this time)
    focus(page, 'nav.tabs [role="tab"][aria-selected="true"]', back=True)
    page.keyboard.press("ArrowRight")
    expect(page.locator("#tab-logs")).to_be_visible()
    focus(page, "#lg-drop")
    with page.expect_file_chooser() as chooser:
        page.keyboard.press(" ")
    assert chooser.value.element.get_attribute("id") == "lg-file"


# ------------------------------------------------------------------------------ validation


def test_validation_explains_the_fit_and_shows_catalogue_beside_calibrated(
    page: Any, server: Server, stored_log: dict[str, Any]
) -> None:
    mid = stored_log["id"]
    cal = server.api.post("/api/calibrations", json={"measurement_ids": [mid]}).json()
    cal = wait_status(server.api, f"/api/calibrations/{cal['id']}", 300)
    assert cal["status"] == "done", cal.get("error")
    open_tab(page, "logs")
    page.locator("#lg-list tbody tr", has_text=mid).locator(".lg-open").click()
    # the calibration of this log is the first choice once it exists
    expect(page.locator("#lg-val-maps")).to_have_value(f"cal:{cal['id']}")
    page.click("#lg-validate")
    expect(page.locator("#lg-val-compare")).to_be_visible(timeout=120_000)
    v = page.evaluate("window.pv.validation")
    assert v["body"] == {"measurement_id": mid, "calibration_id": cal["id"]}
    calibrated = server.api.post("/api/validations", json=v["body"]).json()
    catalogue = server.api.post("/api/validations", json={"measurement_id": mid}).json()
    assert calibrated["plant"]["source"] == "calibration"
    assert catalogue["plant"]["source"] == "nominal"
    rows = page.locator("#lg-val-compare tbody tr")
    for k, side in enumerate(("p1", "p2")):
        cells = rows.nth(k).locator("td")
        assert cells.nth(0).text_content() == f"{catalogue[f'fit_{side}_pct']:.2f}"
        assert cells.nth(1).text_content() == f"{calibrated[f'fit_{side}_pct']:.2f}"
    assert calibrated["fit_p1_pct"] > catalogue["fit_p1_pct"]  # the calibration is worth it
    # both predictions drawn over the measurement
    data = plot_data(page, "log.validation")
    assert len(data) == 7
    c = catalogue["columns"]
    assert data[5] == pytest.approx([x / 1e5 for x in c["p1_pred_pa"]], rel=1e-12)
    legend = page.locator("#lg-val-plot .u-legend")
    expect(legend).to_contain_text("P1 predicted, catalogue (bar)")
    expect(legend).to_contain_text("P1 predicted, calibrated (bar)")
    # what the fit means, what is judged, where the replay started
    explain = page.locator("#lg-val-explain")
    expect(explain).to_contain_text("100 · (1 − ‖y − ŷ‖ / ‖y − ȳ‖)")
    expect(explain).to_contain_text("negative is worse than the mean")
    expect(page.locator("#lg-val-judged")).to_contain_text("not the valves alone")
    start = calibrated["initial_state"]
    assert start["t_s"] == c["t_s"][0]
    assert start["p1_pa"] == calibrated["columns"]["p1_pred_pa"][0]
    initial = page.locator("#lg-val-initial")
    expect(initial).to_contain_text(f"P1 = {start['p1_pa'] / 1e5:.4g} bar")
    expect(initial).to_contain_text("the valves open as their first commands say")
    # the catalogue alone, on the nominal plant: said so, and why a fit may be negative
    page.select_option("#lg-val-maps", "")
    page.click("#lg-validate")
    expect(page.locator("#lg-val-plant")).to_have_text("rig, nominal", timeout=60_000)
    expect(page.locator("#lg-val-compare")).to_have_count(0)
    expect(page.locator("#lg-val-judged")).to_contain_text("nominal plant")
    if min(catalogue["fit_p1_pct"], catalogue["fit_p2_pct"]) < 0:
        expect(page.locator("#lg-val-negative")).to_be_visible()
    else:
        expect(page.locator("#lg-val-negative")).to_be_hidden()


def test_the_service_warms_the_validation_replay_at_start(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """The lifespan starts compiling (or loading) the replay's kernel in the background."""
    import threading

    from fastapi.testclient import TestClient

    from progvalve_server.config import Settings
    from progvalve_server.main import create_app
    from progvalve_server.routers import validations

    warmed = threading.Event()
    monkeypatch.setattr(validations, "warm_up", warmed.set)
    settings = Settings(data_dir=tmp_path, scene=False, workers=1, prestart_workers=True)
    with TestClient(create_app(settings)):
        eventually(warmed.is_set, 30, what="the warm-up to be called")
    # and what it calls replays through both profiles
    monkeypatch.undo()
    validations.warm_up()


# ------------------------------------------------------------------------------ deploy


@pytest.fixture(scope="module")
def run_calibration(server: Server) -> dict[str, Any]:
    """A calibration from the four excitation runs with the paper's Fig. 3 valve errors."""
    ids = []
    for modes in ("auto", "standard"):
        for v in (0.4, 1.0):
            cfg = {
                "controller": "drc",
                "profile": "ideal",
                "payload_kg": 25,
                "modes": modes,
                "valves": FIG3,
                "log_every": 1,
                "trajectory": {"v_max_rad_s": v, "q_start_rad": -0.4, "q_end_rad": 0.65},
            }
            ids.append(server.api.post("/api/runs", json=cfg).json()["id"])
    for rid in ids:
        assert server.wait(rid)["status"] == "done"
    cal = server.api.post("/api/calibrations", json={"run_ids": ids}).json()
    done = wait_status(server.api, f"/api/calibrations/{cal['id']}", 300)
    assert done["status"] == "done", done.get("error")
    return done


def show_calibration(page: Any, cal_id: str) -> None:
    open_tab(page, "calibration")
    row = page.locator("#cal-list tbody tr", has_text=cal_id)
    row.locator("button").click()
    expect(page.locator("#cal-estimates tbody tr")).to_have_count(5, timeout=30_000)


def test_the_deployable_set_of_a_calibration_and_of_a_tuning_downloads(
    page: Any, server: Server, run_calibration: dict[str, Any]
) -> None:
    cal = run_calibration
    show_calibration(page, cal["id"])
    deploy = page.locator("#cal-deploy")
    expect(deploy).to_contain_text("controller.json holds per valve its flow map")
    expect(deploy).to_contain_text("Amplifier settings")
    with page.expect_download() as dl:
        deploy.locator('a[data-file="controller.json"]').click()
    assert dl.value.suggested_filename == f"{cal['id']}-controller.json"
    doc = json.loads(Path(dl.value.path()).read_text())
    assert doc == server.api.get(f"/api/calibrations/{cal['id']}/controller.json").json()
    assert doc["provenance"]["calibration_id"] == cal["id"]
    with page.expect_download() as dl:
        deploy.locator('a[data-file="controller.h"]').click()
    header = Path(dl.value.path()).read_text()
    assert "PV_GAIN_K1" in header and cal["id"] in header
    # a tuning: its gains listed by name in the Run setup's units, applied, and its set
    open_tab(page, "run")
    page.fill('[data-field="duration_s"]', "1")
    open_tab(page, "tuning")
    expect(page.locator("#tn-none")).to_be_visible()
    page.fill("#tn-max-evals", "2")
    page.click("#tn-start")
    expect(page.locator("#tn-title")).to_contain_text("done", timeout=180_000)
    tuning = page.evaluate("window.pv.tuning")
    names = page.locator("#tn-gains tbody tr th, #tn-gains tbody tr td:first-child")
    texts = names.all_text_contents()
    assert "ε_p, robust pressure (MPa²/s)" in texts and not any("gains." in t for t in texts)
    eps = page.locator('#tn-gains tbody tr[data-path="gains.eps_p"] td')
    assert float(eps.nth(2).text_content() or "nan") == pytest.approx(
        tuning["gains"]["eps_p"] * 1e-12, rel=1e-3
    )
    title = eps.nth(2).get_attribute("title") or ""
    assert title.startswith("SI: ") and title.endswith(" Pa²/s")
    assert float(title.split()[1]) == pytest.approx(tuning["gains"]["eps_p"], rel=1e-9)
    tn = page.locator("#tn-deploy")
    expect(tn).to_contain_text("the tuned gains and adaptation rates")
    with page.expect_download() as dl:
        tn.locator('a[data-file="controller.h"]').click()
    assert dl.value.suggested_filename == f"{tuning['id']}-controller.h"
    assert (
        Path(dl.value.path()).read_text()
        == server.api.get(f"/api/tunings/{tuning['id']}/controller.h").text
    )
    # applied to the Run setup: the preset no longer claims to be what the form holds
    open_tab(page, "run")
    page.select_option("#rf-preset", "fig3_25")
    open_tab(page, "tuning")
    page.click("#tn-apply")
    expect(page.locator("#rf-preset")).to_have_value("custom")


def test_before_and_after_a_calibration_side_by_side_in_compare(
    page: Any, server: Server, run_calibration: dict[str, Any]
) -> None:
    cal = run_calibration
    assert cal["true_valves"] is not None
    page.fill('[data-field="duration_s"]', "4")
    page.fill('[data-field="payload_kg"]', "10")
    show_calibration(page, cal["id"])
    page.click("#cal-use")
    expect(page.locator("#tab-compare")).to_be_visible()
    note = page.locator("#cmp-note")
    expect(note).to_contain_text(f"Before and after calibration {cal['id']}", timeout=120_000)
    expect(note).not_to_contain_text("runs finished", timeout=120_000)
    expect(note).to_contain_text("the true valves of its runs")
    expect(page.locator("#cmp-table tbody tr")).to_have_count(2)
    runs = [
        r for r in server.api.get("/api/runs").json() if (r["name"] or "").startswith(cal["id"])
    ]
    by_name = {r["name"]: server.api.get(f"/api/runs/{r['id']}").json() for r in runs}
    before = by_name[f"{cal['id']} before: catalogue maps"]
    after = by_name[f"{cal['id']} after: calibrated maps"]
    for run in (before, after):
        cfg = run["config"]
        assert cfg["duration_s"] == 4 and cfg["payload_kg"] == 10  # the Run setup's scenario
        got = [(v["gain_error"], v["deadband_shift_pct"]) for v in cfg["valves"]]
        assert got == [(v["gain_error"], v["deadband_shift_pct"]) for v in cal["true_valves"]]
    assert before["valve_flowmap_ids"] is None
    assert after["valve_flowmap_ids"] == cal["flowmap_ids"]
    legend = page.locator("#cmp-e .u-legend")
    expect(legend).to_contain_text("before: catalogue maps")
    expect(legend).to_contain_text("after: calibrated maps")
    expect(page.locator("#cmp-table .best-mark").first).to_be_visible()


# ------------------------------------------------------------------------------ the rest


def test_fig3_refuses_a_bad_duration_and_does_not_repeat_itself(page: Any, server: Server) -> None:
    def count() -> int:
        return len(server.api.get("/api/runs", params={"limit": 1000}).json())

    n = count()
    open_tab(page, "compare")
    expect(page.locator("#cmp-none")).to_be_visible()  # a hint, not a blank area
    for bad, words in (("abc", 'must be a number of seconds, got "abc"'), ("0", "must be > 0 s")):
        page.fill("#cmp-fig3-duration", bad)
        page.click("#cmp-fig3")
        expect(page.locator("#cmp-fig3-error")).to_contain_text(words)
        expect(page.locator("#cmp-fig3")).to_be_enabled()
        assert count() == n  # nothing started
    page.fill("#cmp-fig3-duration", "1")
    page.click("#cmp-fig3")
    note = page.locator("#cmp-note")
    expect(note).to_contain_text("final |e| ARC", timeout=120_000)
    expect(page.locator("#cmp-fig3-error")).to_be_empty()
    assert count() == n + 4
    # what the table shows, said with its numbers, and the better value of each column marked
    rows = page.locator("#cmp-table tbody tr")
    expect(rows).to_have_count(4)
    marked = page.locator("#cmp-table td.best")
    assert marked.count() >= 3  # errors, energy, volume: one per column with a better value
    shown = page.evaluate(
        "() => [...document.querySelectorAll('#cmp-table tbody tr')].map((tr) =>"
        " [...tr.querySelectorAll('td')].slice(1).map((td) => parseFloat(td.textContent)))"
    )
    heads = page.locator("#cmp-table thead th").all_text_contents()[1:]
    for j, head in enumerate(heads):
        if head.startswith("duration"):
            continue
        col = [row[j] for row in shown]
        best = [
            i
            for i in range(4)
            if "best" in (rows.nth(i).locator("td").nth(j + 1).get_attribute("class") or "")
        ]
        if len(set(col)) == len(col):
            assert best == [col.index(min(col))], (head, col, best)
    # again: the four stored runs are shown, nothing new is started
    page.click("#cmp-fig3")
    expect(note).to_contain_text("nothing new was started", timeout=60_000)
    assert count() == n + 4
    # the pump flow is drawn as its 0.1 s running mean, which is readable
    expect(page.locator("#cmp-pump .u-title")).to_contain_text("0.1 s running mean")
    first = server.api.get("/api/runs", params={"limit": 4}).json()[-1]
    s = server.api.get(
        f"/api/runs/{first['id']}/series", params={"fields": "t_s,pump_flow_m3_s"}
    ).json()["columns"]
    t, q = np.asarray(s["t_s"]), np.asarray(s["pump_flow_m3_s"])
    mean = [q[(ti - t <= 0.1) & (t <= ti)].mean() * 6e4 for ti in t]  # the last 0.1 s
    drawn = plot_data(page, "compare.pump")
    ids = page.evaluate("pv.plots['compare.pump'].series.slice(1).map((s) => s.label)")
    k = 1 + next(i for i, label in enumerate(ids) if first["name"] in label)
    pairs = [(a, b) for a, b in zip(drawn[k], mean, strict=True) if a is not None]
    assert len(pairs) > 500
    assert max(abs(a - b) for a, b in pairs) < 1e-6 * (1 + max(abs(b) for _, b in pairs))


def test_units_labels_gains_and_refusals_in_the_run_setup(page: Any, server: Server) -> None:
    page.click("summary:has-text('Trajectory')")
    # each trajectory label on one line, the converted default rounded
    lines = page.evaluate(
        "() => [...document.querySelectorAll("
        "'#rf-form details:first-of-type label.field > span:first-child')]"
        ".map((s) => s.getClientRects().length)"
    )
    assert lines and set(lines) == {1}, lines
    expect(page.locator('[data-field="trajectory.q_start_rad"]')).to_have_value("-17.19")
    # gains in engineering units, the SI value in the title; what is sent is SI
    page.click("summary:has-text('Gains')")
    eps = page.locator('[data-field="gains.eps_p"]')
    expect(eps).to_have_value("2000")
    expect(eps).to_have_attribute("title", "SI: 2e+15 Pa²/s")
    expect(page.locator("#rf-gains")).to_contain_text("ε_p, robust pressure (MPa²/s)")
    page.click("summary:has-text('Adaptation rates')")
    expect(page.locator('[data-field="adaptation.gamma[2]"]')).to_have_value("360")
    eps.fill("3000")
    expect(eps).to_have_attribute("title", "SI: 3e+15 Pa²/s")
    expect(page.locator("#rf-preset")).to_have_value("custom")  # edited: no longer the preset
    sent = page.evaluate("async () => (await import('/ui/js/runform.js')).collect()")
    assert sent["gains"]["eps_p"] == pytest.approx(3e15, rel=1e-12)
    assert sent["adaptation"]["gamma"][2] == 1e-7  # untouched: the exact default
    # every bad field is reported, each next to its field
    page.fill('[data-field="payload_kg"]', "-5")
    page.fill('[data-field="gains.k1"]', "-1")
    page.click("summary:has-text('True valves')")
    page.fill('[data-field="valves[2].gain_error"]', "500")
    n = len(server.api.get("/api/runs").json())
    page.click("#rf-start")
    for field, words in (
        ("payload_kg", "must be within 0"),
        ("gains.k1", "must be > 0"),
        ("valves[2].gain_error", "%"),
    ):
        expect(page.locator(f'.field-error[data-for="{field}"]')).to_contain_text(words)
    assert len(server.api.get("/api/runs").json()) == n
    body = {"payload_kg": -5, "gains": {"k1": -1}, "valves": [{}, {}, {"gain_error": 5}, {}, {}]}
    detail = server.api.post("/api/runs", json=body).json()["detail"]
    assert {d["field"] for d in detail} == {"payload_kg", "gains.k1", "valves[2].gain_error"}


def test_tracking_errors_follow_the_angle_unit_or_mrad(
    page: Any, server: Server, replay_run: dict[str, Any]
) -> None:
    m = replay_run["metrics"]
    page.evaluate("(id) => { location.hash = '#run=' + id; }", replay_run["id"])
    page.reload()
    page.wait_for_function("() => window.pv && window.pv.ready === true")
    page.wait_for_function("() => (window.pv.plots['run.e']?.data[0]?.length || 0) > 100")
    cards = page.locator("#rv-cards")
    for angle, error, unit, factor in (
        ("deg", "angle", "°", 180 / math.pi),
        ("rad", "angle", "rad", 1.0),
        ("rad", "mrad", "mrad", 1e3),
        ("deg", "mrad", "mrad", 1e3),
    ):
        page.select_option("#unit-angle", angle)
        page.select_option("#unit-error", error)
        expect(cards).to_contain_text(f"max |e|{js_number(m['e_max_rad'] * factor)} {unit}")
        assert page.evaluate("pv.plots['run.e'].axes[1].label") == f"e ({unit})"
        assert plot_data(page, "run.e")[1][-1] == pytest.approx(
            server_e_last(server, replay_run["id"]) * factor, rel=1e-9
        )


def js_number(v: float, digits: int = 4) -> str:
    """A number as the page's ``fmt`` writes it (``digits`` significant digits)."""
    text = repr(float(f"{v:.{digits}g}"))
    return text.removesuffix(".0")


def server_e_last(server: Server, run_id: str) -> float:
    s = server.api.get(f"/api/runs/{run_id}/series", params={"fields": "e_rad", "every": 2})
    value: float = s.json()["columns"]["e_rad"][-1]
    return value


def test_exports_are_named_after_the_run_and_keep_their_units(
    page: Any, server: Server, replay_run: dict[str, Any]
) -> None:
    rid = replay_run["id"]
    page.evaluate("(id) => { location.hash = '#run=' + id; }", rid)
    page.reload()
    page.wait_for_function("() => window.pv && window.pv.ready === true")
    page.wait_for_function("() => (window.pv.plots['run.e']?.data[0]?.length || 0) > 100")
    with page.expect_download() as dl:
        page.locator("#pl-e .plot-png").click()
    assert dl.value.suggested_filename == f"{rid}-tracking-error.png"
    png = Path(dl.value.path()).read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = struct.unpack(">II", png[16:24])
    assert width >= 1600 and height >= 600, (width, height)
    with page.expect_download() as dl:
        page.click("#rv-mat")
    mat = scipy.io.loadmat(io.BytesIO(Path(dl.value.path()).read_bytes()))
    for name in ("p1_pa", "q_rad", "theta3_hat_m3_s", "theta2_hat_rad_s2", "z1_rad", "theta1_hat"):
        assert name in mat, name
    assert "theta3_hat" not in mat  # every series with its unit where it has one


def test_flow_map_tables_follow_the_units_and_the_default_map_s_warning_is_explained(
    page: Any,
) -> None:
    open_tab(page, "flowmaps")
    page.locator("#fm-list tbody tr", has_text="generic-poppet-30lpm").locator(".fm-plot").click()
    info = page.locator("#fm-info")
    expect(info.locator("thead")).to_contain_text("ΔP (bar)")
    expect(info.locator("tbody tr").first).to_contain_text("3.5")
    page.select_option("#unit-pressure", "psi")
    page.select_option("#unit-flow", "gpm")
    expect(info.locator("thead")).to_contain_text("ΔP (psi)")
    expect(info.locator("thead")).to_contain_text("(gpm)")
    expect(info.locator("tbody tr").first.locator("td").first).to_have_text(
        f"{3.5e5 / 6894.757293168:.4g}"
    )
    help_text = info.locator(".warning-help").first
    expect(help_text).to_contain_text("What it means")
    expect(help_text).to_contain_text("correct the lines named above")
    badge = page.locator("#fm-list tbody tr", has_text="generic-poppet-30lpm").locator(".badge")
    assert "What it means" in (badge.get_attribute("title") or "")


def test_the_calibration_preset_says_it_uses_the_ideal_plant_in_the_page_s_units(
    page: Any,
) -> None:
    open_tab(page, "calibration")
    expect(page.locator("#cal-none")).to_be_visible()
    help_text = page.locator("#cal-preset-help")
    expect(help_text).to_contain_text("on the ideal plant")
    expect(help_text).to_contain_text("22.9 and 57.3 °/s over -22.9…37.2 °")
    page.select_option("#unit-angle", "rad")
    expect(help_text).to_contain_text("0.4 and 1 rad/s over -0.4…0.65 rad")


NAMELESS = """() => {
  const text = (el) => (el?.textContent || "").replace(/\\s+/g, " ").trim();
  const byText = (el) => {
    const kind = el.tagName.toLowerCase();
    const role = el.getAttribute("role");
    return kind === "button" || kind === "a" || ["button", "tab", "link"].includes(role);
  };
  const named = (el) => {
    const by = el.getAttribute("aria-labelledby");
    if (by && by.split(/\\s+/).some((id) => text(document.getElementById(id)))) return true;
    if ((el.getAttribute("aria-label") || "").trim()) return true;
    if (el.labels && [...el.labels].some((l) => text(l))) return true;
    if (byText(el) && text(el)) return true;
    const button = ["button", "submit", "reset"].includes(el.type);
    if (el.tagName === "INPUT" && button && el.value) return true;
    return Boolean((el.getAttribute("title") || "").trim());
  };
  const sel = ["input:not([type=hidden])", "select", "textarea", "button", "a[href]",
    "[role=button]", "[role=tab]", "[tabindex]:not([tabindex='-1'])"].join(", ");
  return [...document.querySelectorAll(sel)].filter((el) => !named(el))
    .map((el) => `${el.tagName.toLowerCase()}#${el.id}.${el.className}`);
}"""


def nameless_controls(page: Any) -> list[str]:
    """Controls without an accessible name, as an accessibility checker finds them: every
    input, select, textarea, button, link and ARIA widget in the page (shown or not), named
    by aria-labelledby, aria-label, a label, its text (buttons, links, tabs) or its title."""
    found: list[str] = page.evaluate(NAMELESS)
    return found


def test_accessibility_tabs_names_landmarks(
    page: Any,
    server: Server,
    replay_run: dict[str, Any],
    stored_log: dict[str, Any],
    tmp_path: Path,
) -> None:
    # one heading of the page and one main region
    assert page.evaluate("document.querySelectorAll('h1').length") == 1
    assert page.evaluate("document.querySelectorAll('main, [role=main]').length") == 1
    # the tabs are a tab list: roles, selection, panels, and the arrow keys
    tabs = page.locator('nav.tabs[role="tablist"] [role="tab"]')
    expect(tabs).to_have_count(len(TABS))
    for k, name in enumerate(TABS):
        tab = tabs.nth(k)
        assert tab.get_attribute("aria-controls") == f"tab-{name}"
        panel = page.locator(f"#tab-{name}")
        assert panel.get_attribute("role") == "tabpanel"
        assert panel.get_attribute("aria-labelledby") == tab.get_attribute("id")
    tabs.nth(0).focus()
    for key, expected in (
        ("ArrowRight", "flowmaps"),
        ("End", "tuning"),
        ("ArrowRight", "run"),
        ("ArrowLeft", "tuning"),
        ("Home", "run"),
    ):
        page.keyboard.press(key)
        expect(page.locator(f"#tab-{expected}")).to_be_visible()
        selected = page.locator('[role="tab"][aria-selected="true"]')
        expect(selected).to_have_count(1)
        assert selected.get_attribute("data-tab") == expected
        assert page.evaluate("document.activeElement.dataset.tab") == expected
        assert (
            page.evaluate("[...document.querySelectorAll('[role=tab][tabindex=\"0\"]')].length")
            == 1
        )
    # every control has a name, with every table filled: runs, logs, a log's channel map,
    # a validation, a comparison
    open_tab(page, "logs")
    log_csv = tmp_path / "names.csv"
    log_csv.write_text(_text(_log(mode=True)))
    page.set_input_files("#lg-file", str(log_csv))
    expect(page.locator("#lg-map tbody tr").first).to_be_visible(timeout=30_000)
    page.locator("#lg-list tbody tr", has_text=stored_log["id"]).locator(".lg-open").click()
    open_tab(page, "calibration")
    page.click("#cal-refresh")
    expect(page.locator("#cal-runs tbody tr").first).to_be_visible()
    expect(page.locator("#cal-logs tbody tr").first).to_be_visible()
    open_tab(page, "compare")
    expect(page.locator("#cmp-list tbody tr").first).to_be_visible()
    assert nameless_controls(page) == []
    assert page.locator('#cal-runs input[type="checkbox"]').first.get_attribute("aria-label")


WORDS_BROKEN = """() => {
  const broken = [];
  for (const cell of document.querySelectorAll("table td, table th")) {
    if (cell.offsetParent === null) continue;
    const walker = document.createTreeWalker(cell, NodeFilter.SHOW_TEXT);
    for (let n = walker.nextNode(); n; n = walker.nextNode()) {
      if (n.parentElement.closest(".muted.small, code")) continue;  // ids may break anywhere
      const re = /[A-Za-z]{3,}/g;
      let m;
      while ((m = re.exec(n.data))) {
        const r = document.createRange();
        r.setStart(n, m.index);
        r.setEnd(n, m.index + m[0].length);
        const tops = new Set([...r.getClientRects()].map((x) => Math.round(x.top)));
        if (tops.size > 1) broken.push(m[0]);
      }
    }
  }
  return broken;
}"""


@pytest.mark.parametrize("size", [(1000, 800), (1366, 768)], ids=["1000x800", "1366x768"])
def test_narrow_tables_do_not_break_words_and_blank_tabs_have_a_hint(
    browser: Any,
    server: Server,
    request: pytest.FixtureRequest,
    replay_run: dict[str, Any],
    stored_log: dict[str, Any],
    size: tuple[int, int],
) -> None:
    long = server.api.post("/api/runs", json={"duration_s": 600}).json()  # "running" in the list
    viewport = {"width": size[0], "height": size[1]}
    try:
        with open_dashboard(browser, server, request, real_scene=False, viewport=viewport) as page:
            expect(
                page.locator("#run-list tbody tr", has_text=long["id"]).locator(".badge")
            ).to_contain_text("running", timeout=120_000)
            for tab, hint in (
                ("compare", "#cmp-none"),
                ("batches", "#bt-none"),
                ("calibration", "#cal-none"),
                ("tuning", "#tn-none"),
            ):
                open_tab(page, tab)
                expect(page.locator(hint)).to_be_visible()
                assert len(page.locator(hint).inner_text()) > 40
            for tab in TABS:
                open_tab(page, tab)
                next_frames(page)
                assert page.evaluate(WORDS_BROKEN) == [], tab
    finally:
        server.api.post(f"/api/runs/{long['id']}/cancel")
        wait_status(server.api, f"/api/runs/{long['id']}", 60)
