"""Flow maps → "from a datasheet chart" in Chromium against a real server.

The test draws a vendor-style PDF chart (tests/chartmaker.py), and walks the panel as an
engineer would: show the page, pick two points on each axis and type their values, pick each
curve and type its Δp, read the curves (the points drawn over the page, the family beside it),
store the map. Where each point lies on the screen comes from the page positions matplotlib
gave it and the rendered page's size on the screen.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from playwright.sync_api import expect

from progvalve.flowmap import FlowMap
from tests.chartmaker import Chart, command_chart, command_errors_pct_fs
from tests.web.conftest import Server
from tests.web.test_dashboard import open_tab, plot_data


@pytest.fixture(scope="module")
def chart() -> Chart:
    return command_chart("pdf")


def show_chart(page: Any, chart: Chart, tmp_path: Path) -> None:
    path = tmp_path / "vendor-datasheet.pdf"
    path.write_bytes(chart.data)
    open_tab(page, "flowmaps")
    page.set_input_files("#fm-chart-file", str(path))
    expect(page.locator("#fm-chart")).to_be_visible()
    expect(page.locator("#fm-chart-what")).to_contain_text("page 1 of 1", timeout=30_000)
    page.wait_for_function("() => document.querySelector('#fm-chart-img').naturalWidth > 0")
    page.locator("#fm-chart-stage").scroll_into_view_if_needed()


def screen(page: Any, at: list[float]) -> tuple[float, float]:
    """Screen position of a page position (the overlay's viewBox is in page units)."""
    box = page.locator("#fm-chart-img").bounding_box()
    width = page.evaluate("document.querySelector('#fm-chart-overlay').viewBox.baseVal.width")
    k = box["width"] / width
    return box["x"] + at[0] * k, box["y"] + at[1] * k


def pick(page: Any, key: str, at: list[float], value: float | None) -> None:
    page.click(f'#fm-chart tr[data-key="{key}"] .pick')
    expect(page.locator(f'#fm-chart tr[data-key="{key}"] .pick')).to_have_attribute(
        "aria-pressed", "true"
    )
    page.mouse.click(*screen(page, at))
    expect(page.locator(f'#fm-chart tr[data-key="{key}"] input.at-x')).not_to_have_value("")
    if value is not None:
        page.fill(f'#fm-chart tr[data-key="{key}"] input.val', f"{value:g}")


def set_up(page: Any, chart: Chart) -> None:
    for axis in ("x", "y"):
        for i, ref in enumerate(chart.spec[axis]["ref"]):
            pick(page, f"{axis}{i}", ref["at"], ref["value"])
    for i, (curve, at) in enumerate(zip(chart.spec["curves"], chart.pick_points)):
        if i:
            page.click("#fm-chart-add")  # a new row, armed: the next click places it
            page.mouse.click(*screen(page, at))
            expect(page.locator(f'#fm-chart tr[data-key="c{i}"] input.at-x')).not_to_have_value("")
            page.fill(f'#fm-chart tr[data-key="c{i}"] input.val', f"{curve['fixed']['value']:g}")
        else:
            pick(page, "c0", at, curve["fixed"]["value"])


def test_a_pdf_chart_is_read_and_stored_from_the_dashboard(
    page: Any, server: Server, chart: Chart, tmp_path: Path
) -> None:
    show_chart(page, chart, tmp_path)
    set_up(page, chart)
    expect(page.locator("#fm-chart-overlay circle.ref")).to_have_count(4)
    expect(page.locator("#fm-chart-overlay rect.pick")).to_have_count(4)
    before = len(server.api.get("/api/flowmaps").json())
    page.click("#fm-chart-read")
    # the points read, over the page, one line per curve; the family they make beside it
    expect(page.locator("#fm-chart-overlay polyline.read")).to_have_count(4, timeout=30_000)
    expect(page.locator("#fm-chart-overlay circle.read-pt")).to_have_count(4 * 21)
    expect(page.locator("#fm-chart-hint")).to_contain_text("read 4 curve(s) as vector")
    data = plot_data(page, "flowmap.chart")
    commands = np.array(data[0], dtype=float)
    assert commands[0] == 0.0 and commands[-1] == 100.0 and commands.size == 41
    truth = chart.truth
    full = truth.q_m3_s.max() * 60_000.0
    for i in range(4):  # the page shows L/min (the default unit)
        drawn = np.array(data[1 + i], dtype=float)
        want = truth.flow(truth.dp_pa[i], commands) * 60_000.0
        assert np.abs(drawn - want).max() <= 0.02 * full, (i, np.abs(drawn - want).max())
    swatch = page.locator('#fm-chart tr[data-key="c1"] .swatch')
    assert swatch.evaluate("(e) => getComputedStyle(e).backgroundColor") == "rgb(214, 39, 40)"
    assert len(server.api.get("/api/flowmaps").json()) == before  # a reading stores nothing
    page.fill("#fm-chart-name", "Vendor X <b>datasheet</b>")
    page.click("#fm-chart-store")
    row = page.locator("#fm-list tbody tr", has_text="Vendor X <b>datasheet</b>")
    expect(row).to_have_count(1, timeout=15_000)
    assert page.locator("#fm-list b").count() == 0  # the name is text, never markup
    expect(page.locator("#fm-info .fm-chart-source")).to_contain_text("PDF page 1 of 1")
    expect(page.locator("#fm-chart-store")).to_be_disabled()
    stored = [m for m in server.api.get("/api/flowmaps").json() if m["source"] == "chart"]
    assert [m["name"] for m in stored] == ["Vendor X <b>datasheet</b>"]
    detail = server.api.get(f"/api/flowmaps/{stored[0]['id']}").json()
    g = detail["grid"]
    fm = FlowMap(
        name="read",
        command_pct=np.array(g["command_pct"]),
        dp_pa=np.array(g["dp_pa"]),
        q_m3_s=np.array(g["q_m3_s"]),
    )
    assert command_errors_pct_fs(chart, fm).max() <= 2.0
    assert [c["color"] for c in detail["provenance"]["curves"]] == list(chart.colors)
    assert [c["pick"] for c in detail["provenance"]["spec"]["curves"]] == [
        {"point": pytest.approx(p, abs=1.5)} for p in chart.pick_points
    ]


def test_a_refusal_is_drawn_on_the_chart(
    page: Any, server: Server, chart: Chart, tmp_path: Path
) -> None:
    show_chart(page, chart, tmp_path)
    set_up(page, chart)
    # curve 3's point typed (keyboard) into an empty corner of the plot, far from every line
    row = page.locator('#fm-chart tr[data-key="c2"]')
    empty = chart.to_page(np.array([90.0]), np.array([3.0]))[0]
    row.locator("input.at-x").fill(f"{empty[0]:.2f}")
    row.locator("input.at-y").fill(f"{empty[1]:.2f}")
    row.locator("input.at-y").press("Tab")
    before = len(server.api.get("/api/flowmaps").json())
    page.click("#fm-chart-read")
    box = page.locator("#fm-chart-error")
    expect(box).to_be_visible(timeout=30_000)
    expect(box.locator(".badge.bad")).to_have_text("curve 3")
    expect(box).to_contain_text("no curve within 10 pt of the point")
    expect(page.locator("#fm-chart-overlay rect.pick.bad")).to_have_count(1)
    expect(page.locator("#fm-chart-overlay rect.err-region")).to_have_count(1)
    expect(page.locator("#fm-chart-overlay text.err-text")).to_contain_text("curve 3")
    expect(page.locator("#fm-chart-store")).to_be_disabled()
    assert len(server.api.get("/api/flowmaps").json()) == before


def test_points_are_placed_with_the_keyboard(page: Any, chart: Chart, tmp_path: Path) -> None:
    show_chart(page, chart, tmp_path)
    button = page.locator('#fm-chart tr[data-key="x0"] .pick')
    button.focus()
    page.keyboard.press("Enter")  # arms x₁ and hands the keyboard to the page
    expect(button).to_have_attribute("aria-pressed", "true")
    expect(page.locator("#fm-chart-stage")).to_be_focused()
    expect(page.locator("#fm-chart-overlay path.cross")).to_have_count(1)
    for _ in range(3):
        page.keyboard.press("Shift+ArrowRight")
    page.keyboard.press("ArrowDown")
    page.keyboard.press("Enter")
    row = page.locator('#fm-chart tr[data-key="x0"]')
    x = float(row.locator("input.at-x").input_value())
    y = float(row.locator("input.at-y").input_value())
    w, h = chart.page_size
    step = page.evaluate(
        "() => { const i = document.querySelector('#fm-chart-img');"
        " return i.naturalWidth / i.getBoundingClientRect().width"
        " / (i.naturalWidth / document.querySelector('#fm-chart-overlay').viewBox.baseVal.width); }"
    )
    assert x == pytest.approx(w / 2 + 30 * step, rel=1e-3)
    assert y == pytest.approx(h / 2 + step, rel=1e-3)
    expect(row.locator("input.val")).to_be_focused()  # next: type its value
    expect(button).to_have_attribute("aria-pressed", "false")
    # the panel fits a small screen: nothing wider than the window (reading the width lays
    # the page out first)
    for width in (1000, 1366):
        page.set_viewport_size({"width": width, "height": 800})
        assert page.evaluate("document.documentElement.scrollWidth <= innerWidth"), width
