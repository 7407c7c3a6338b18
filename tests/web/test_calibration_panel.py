"""The Calibration and Tuning panels in a real browser (fixtures in conftest.py)."""

from __future__ import annotations

from typing import Any

import pytest
from playwright.sync_api import expect

from tests.web.conftest import ARTIFACTS
from tests.web.test_dashboard import open_tab, plot_data

pytestmark = pytest.mark.slow  # Chromium


def test_calibration_preset_estimates_and_curves(page: Any) -> None:
    page.select_option("#rf-preset", "fig3_25")
    open_tab(page, "calibration")
    page.click("#cal-preset")
    rows = page.locator("#cal-estimates tbody tr")
    expect(rows).to_have_count(5, timeout=90_000)
    expect(page.locator("#cal-amp tbody tr")).to_have_count(5)
    expect(page.locator("#cal-plant-box")).to_be_hidden()  # runs are read exactly: no plant fit
    cal = page.evaluate("window.pv.calibration")
    assert cal["status"] == "done" and all(cal["flowmap_ids"])
    expect(page.locator("#cal-plot canvas")).to_have_count(1)
    data = plot_data(page, "cal-curves")
    assert len(data) == 3 and len(data[0]) > 5
    href = page.get_attribute("#cal-amp-csv", "href")
    assert href and href.endswith("/amplifier.csv")
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "calibration-panel.png"), full_page=True)
    # gain errors in %: the Fig. 3 valve 1 is +12 %, its estimate near it, not 0.12
    first = page.locator("#cal-estimates tbody tr").first.locator("td")
    assert first.nth(3).text_content() == "12"
    assert abs(float((first.nth(2).text_content() or "").split("±")[0]) - 12.0) < 3.0
    # before and after: the two runs side by side in Compare
    page.click("#cal-use")
    expect(page.locator("#cal-status")).to_contain_text("(calibrated maps)", timeout=15_000)
    expect(page.locator("#cmp-note")).to_contain_text("Before and after", timeout=120_000)
    expect(page.locator("#cmp-table tbody tr")).to_have_count(2, timeout=120_000)
    # the calibrated maps are kept apart from the catalogue maps
    open_tab(page, "flowmaps")
    expect(page.locator("#fm-cal-list tbody tr")).to_have_count(5)
    expect(page.locator("#fm-list tbody tr", has_text="calibrated")).to_have_count(0)
    options = page.eval_on_selector_all(
        '[data-field="flowmap_id"] option', "os => os.map((o) => o.textContent)"
    )
    assert not any("calibrated" in o for o in options)


def test_tuning_panel_plots_history_and_applies_gains(page: Any) -> None:
    page.fill('[data-field="duration_s"]', "3")
    open_tab(page, "tuning")
    page.fill("#tn-max-evals", "6")
    page.fill("#tn-validate-payload", "0")
    page.click("#tn-start")
    expect(page.locator("#tn-title")).to_contain_text("done", timeout=90_000)
    tuning = page.evaluate("window.pv.tuning")
    assert tuning["cost"] <= tuning["default_cost"]
    data = plot_data(page, "tune-history")
    assert len(data[0]) == len(tuning["history"]) >= 1
    expect(page.locator("#tn-gains tbody tr")).not_to_have_count(0)
    page.click("#tn-apply")
    expect(page.locator("#tn-status")).to_contain_text("applied")
    k1 = page.input_value('[data-field="gains.k1"]')
    assert abs(float(k1) - tuning["gains"]["k1"]) <= 1e-3 * abs(tuning["gains"]["k1"]) + 1e-9
