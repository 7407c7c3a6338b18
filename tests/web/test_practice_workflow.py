"""The Logs tab's practice without a machine, in a real browser against a real ``progvalve
serve``: the "Practise on the simulated rig" button stores a log of the simulated rig, the
log is calibrated, the model validated with the calibration, and the deployable C header
downloaded; every figure on the page is the API's, and the log is the library's."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
from playwright.sync_api import expect

from progvalve.excitation import practice_log
from tests.web.conftest import Server
from tests.web.test_dashboard import open_tab, plot_data

pytestmark = pytest.mark.slow  # Chromium, a 40 s simulated log and its calibration


def test_practice_button_to_calibration_validation_and_controller_h(
    page: Any, server: Server, tmp_path: Path
) -> None:
    before = server.api.get("/api/measurements").json()
    open_tab(page, "logs")
    help_text = page.locator("#lg-pr-help").inner_text()
    for words in ("simulated rig", "calibrate", "true valves"):
        assert words in help_text, words
    # a refused setting is named next to its field, and nothing is stored
    page.fill("#lg-pr-payload", "400")
    page.click("#lg-practice")
    slot = page.locator('#lg-pr-form .field-error[data-pr="payload_kg"]')
    expect(slot).to_contain_text("45", timeout=120_000)
    assert server.api.get("/api/measurements").json() == before
    # the practice log: machine 3, noise 2, 5 kg
    page.fill("#lg-pr-payload", "5")
    page.fill("#lg-pr-valve-seed", "3")
    page.fill("#lg-pr-seed", "2")
    page.click("#lg-practice")
    expect(page.locator("#lg-pr-status")).to_contain_text("stored", timeout=300_000)
    expect(slot).to_be_empty()
    sent = page.evaluate("window.pv.practice")
    assert sent["body"] == {
        "duration_s": 40,
        "payload_kg": 5,
        "valve_seed": 3,
        "seed": 2,
        "valves": None,
    }
    rec = server.api.get(f"/api/measurements/{sent['log']['id']}").json()
    expect(page.locator("#lg-title")).to_have_text(rec["name"])
    expect(page.locator("#lg-list tbody tr", has_text=rec["id"])).to_have_count(1)
    # the stored log is the library's practice log of the same settings, byte for byte
    lib = practice_log(duration_s=40.0, payload_kg=5.0, valve_seed=3, seed=2)
    assert server.api.get(f"/api/measurements/{rec['id']}/file").text == lib.text
    truth = rec["practice"]["valves"]
    assert truth == lib.truth()["valves"]
    expect(page.locator("#lg-info")).to_contain_text("random valves of seed 3")
    rows = page.locator("#lg-truth-table tbody tr")
    expect(rows).to_have_count(5)
    for i, v in enumerate(truth):
        cells = rows.nth(i).locator("td")
        assert cells.nth(1).text_content() == f"{100 * v['gain_error']:.2f}"
        assert cells.nth(3).text_content() == f"{v['deadband_shift_pct']:.2f}"
    # calibrate from this log
    page.click("#lg-calibrate")
    expect(page.locator("#lg-cal-status")).to_contain_text("done", timeout=300_000)
    cal = page.evaluate("window.pv.logCalibration")
    assert cal["measurement_ids"] == [rec["id"]]
    assert cal["true_valves"] == truth  # the Calibration tab shows them beside its estimates
    for est, v in zip(cal["valves"], truth, strict=True):
        assert est["identified"], est["reason"]
        if est["valve"] != 4:  # the least excited valve on this boom (docs/calibration.md)
            assert abs(est["gain_error"] - v["gain_error"]) <= 0.03, est
            assert abs(est["deadband_shift_pct"] - v["deadband_shift_pct"]) <= 1.0, est
    for i, est in enumerate(cal["valves"]):
        got = rows.nth(i).locator(".lg-est-gain").text_content()
        assert got == f"{100 * est['gain_error']:.2f}"
    expect(page.locator("#lg-val-maps")).to_have_value(f"cal:{cal['id']}")
    # validate with the calibration: the API's fits, drawn
    page.click("#lg-validate")
    expect(page.locator("#lg-val-plant")).to_have_text("rig, calibration", timeout=120_000)
    body = page.evaluate("window.pv.validation.body")
    assert body["calibration_id"] == cal["id"] and body["measurement_id"] == rec["id"]
    api = server.api.post("/api/validations", json=body).json()
    fit = float(page.locator("#lg-fit-p1").get_attribute("data-value") or "nan")
    # far better than the catalogue maps on the same log; the absolute figure is modest on a
    # slow, light practice run, whose joined chambers (HSRE, LSRR) float on small flows near
    # the cracking points, where an open-loop replay integrates what error the maps have left
    catalogue = server.api.post(
        "/api/validations", json={"measurement_id": rec["id"], "profile": "rig"}
    ).json()
    assert fit == api["fit_p1_pct"] and fit >= catalogue["fit_p1_pct"] + 20.0, (fit, catalogue)
    assert api["fit_p2_pct"] >= catalogue["fit_p2_pct"] + 20.0
    expect(page.locator("#lg-val-explain")).to_contain_text("worse than the mean")
    t, *_ = plot_data(page, "log.validation")
    assert t[-1] is not None and math.isclose(t[-1], api["columns"]["t_s"][-1])
    # the deployable set of this calibration, downloaded as the engineer would
    expect(page.locator("#lg-export")).to_be_visible()
    with page.expect_download() as dl:
        page.click("#lg-export-h")
    download = dl.value
    assert download.suggested_filename == f"{cal['id']}-controller.h"
    path = tmp_path / "controller.h"
    download.save_as(str(path))
    header = path.read_text()
    assert header == server.api.get(f"/api/calibrations/{cal['id']}/controller.h").text
    assert "#define PV_N_VALVES 5" in header and "calibrated map" in header
    assert f"calibration_id: {cal['id']}" in header
    # the same options again: the stored log is shown, not stored twice
    page.click("#lg-practice")
    expect(page.locator("#lg-pr-status")).to_contain_text("already stored", timeout=300_000)
    assert len(server.api.get("/api/measurements").json()) == len(before) + 1
    # shown again, the log keeps its calibration's estimates beside the truth
    first = cal["valves"][0]
    expect(rows.nth(0).locator(".lg-est-gain")).to_have_text(f"{100 * first['gain_error']:.2f}")
    assert page.evaluate("window.pvPwned") is None
