"""The dashboard's layout at 1000×800, 1366×768 and 1920×1080: no panel overflows sideways,
plots follow their container without growing, the top menu stays on one line, Start run is in
view at 1366×768. Screenshots of every panel at every size go to ``tests/web/artifacts/``."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
from playwright.sync_api import expect

from progvalve.vocabulary import fig3_valve_errors
from tests.progvalve.test_measured_log import _log, _text
from tests.web.conftest import ARTIFACTS, Server, next_frames, open_dashboard

pytestmark = pytest.mark.slow  # Chromium

SIZES = [(1000, 800), (1366, 768), (1920, 1080)]
TABS = ["run", "flowmaps", "logs", "compare", "batches", "calibration", "tuning"]
PANELS = (
    "header.top, nav.tabs, section.tab:not([hidden]) :is(aside.side, .content, .plot, "
    ".scene-col, .runbar, .info, .cards, .conv, .plot-grid, .top-grid)"
)

OVERFLOWING = """(sel) => [...document.querySelectorAll(sel)]
  .filter((el) => el.offsetParent !== null && el.scrollWidth > el.clientWidth)
  .map((el) => `${el.tagName}#${el.id}.${el.className}: ${el.scrollWidth} > ${el.clientWidth}`)"""


@pytest.fixture(scope="module")
def data(server: Server) -> Iterator[dict[str, Any]]:
    """A finished run with the Fig. 3 errors, a second one, and a finished batch of two runs."""
    a = server.run({"payload_kg": 25, "duration_s": 2, "valves": fig3_valve_errors()})
    b = server.run({"controller": "drc", "payload_kg": 25, "duration_s": 2})
    batch = server.api.post(
        "/api/batches",
        json={"name": "layout", "base": {"duration_s": 0.5}, "sweep": {"payload_kg": [0, 25]}},
    ).json()
    for rid in batch["run_ids"]:
        server.wait(rid)
    log = server.api.post(
        "/api/measurements",
        files={"file": ("layout-rig.csv", _text(_log(mode=True)).encode(), "text/csv")},
        data={"name": "a measured log with a rather long name from the rig in hall B"},
    ).json()
    yield {"runs": [a["id"], b["id"]], "batch": batch["id"], "log": log["id"]}


def plot_widths(page: Any) -> dict[str, int]:
    widths: dict[str, int] = page.evaluate(
        "() => Object.fromEntries(Object.entries(window.pv.plots)"
        ".filter(([, u]) => u.root.offsetParent !== null).map(([k, u]) => [k, u.width]))"
    )
    return widths


def show_tab(page: Any, tab: str, data: dict[str, Any]) -> None:
    page.click(f'nav.tabs button[data-tab="{tab}"]')
    expect(page.locator(f"#tab-{tab}")).to_be_visible()
    if tab == "compare":
        for rid in data["runs"]:
            page.locator(f'#cmp-list input[value="{rid}"]').check()
        page.click("#cmp-overlay")
        page.wait_for_function("() => window.pv.plots['compare.e']?.data.length === 3")
    elif tab == "batches":
        page.locator("#bt-list a", has_text="layout").first.click()
        page.wait_for_function("() => window.pv.plots['batch.plot'] !== undefined")
    elif tab == "flowmaps":
        page.wait_for_function("() => window.pv.plots['flowmap.family'] !== undefined")
    elif tab == "logs":
        page.locator("#lg-list tbody tr", has_text=data["log"]).locator(".lg-open").click()
        page.click("#lg-validate")
        page.wait_for_function("() => window.pv.plots['log.validation'] !== undefined")


@pytest.mark.parametrize(("width", "height"), SIZES, ids=[f"{w}x{h}" for w, h in SIZES])
def test_every_panel_fits_at_each_size(
    browser: Any,
    server: Server,
    request: pytest.FixtureRequest,
    data: dict[str, Any],
    width: int,
    height: int,
) -> None:
    size = {"width": width, "height": height}
    with open_dashboard(
        browser, server, request, real_scene=False, viewport=size, shot=f"{width}x{height}-end"
    ) as page:
        page.evaluate("(id) => { location.hash = '#run=' + id; }", data["runs"][0])
        page.reload()
        page.wait_for_function("() => window.pv && window.pv.ready === true")
        page.wait_for_function("() => window.pv.plots['run.theta1']?.data[0].length > 100")
        # the top menu stays on one line and inside the header
        tops = page.eval_on_selector_all("nav.tabs button", "bs => bs.map((b) => b.offsetTop)")
        assert len(set(tops)) == 1, tops
        assert page.evaluate("document.documentElement.scrollWidth <= innerWidth")
        if (width, height) == (1366, 768):
            box = page.locator("#rf-start").bounding_box()
            assert box is not None and box["y"] + box["height"] <= height, box
            expect(page.locator("#rf-start")).to_be_in_viewport()
        for tab in TABS:
            show_tab(page, tab, data)
            next_frames(page)  # the panel laid out, its plots sized by their ResizeObservers
            assert page.evaluate(OVERFLOWING, PANELS) == [], f"{tab} at {width}x{height}"
            ARTIFACTS.mkdir(exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / f"{width}x{height}-{tab}.png"), full_page=True)
        # plots follow their container: wider, then back, and no growth in between
        show_tab(page, "run", data)
        next_frames(page)
        before = plot_widths(page)
        assert before and all(w <= width for w in before.values()), before
        page.set_viewport_size({"width": width + 150, "height": height})
        next_frames(page)
        wider = plot_widths(page)
        assert all(wider[k] >= before[k] for k in before), (before, wider)
        page.set_viewport_size(size)
        next_frames(page)
        assert plot_widths(page) == before
        # the 3D pane folds away and the plots take its room
        page.click("#scene-toggle")
        next_frames(page)
        folded = plot_widths(page)
        assert folded["run.q"] >= before["run.q"]
        if width > 1200:  # side by side: the plots take the scene's room
            assert folded["run.q"] > before["run.q"]
        assert page.evaluate(OVERFLOWING, PANELS) == []
        page.click("#scene-toggle")
