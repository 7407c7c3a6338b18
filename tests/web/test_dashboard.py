"""The dashboard in a real browser against a real ``progvalve serve`` (see conftest.py).

Assertions read what uPlot draws (``window.pv.plots[key].data``) and what the 3D scene's
handles hold on the server (``GET /api/scene``), not pixels; the screenshots in
``tests/web/artifacts/`` are for people.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
from playwright.sync_api import expect

from progvalve.vocabulary import fig3_valve_errors
from tests.web.conftest import REPO, Server

pytestmark = pytest.mark.slow  # Chromium

DEFAULT_CSV = REPO / "data" / "flowmaps" / "generic-poppet-30lpm.csv"
FIG3_VALVES = fig3_valve_errors()
J_C, L_E = 45.0, 1.6
"""Reference boom (docs/model/boom.md, §The reference boom): θ1 = J_c / (J_c + m_L l_e²)."""


def plot_data(page: Any, key: str) -> list[list[float | None]]:
    data: list[list[float | None]] = page.evaluate(
        "(key) => window.pv.plots[key].data.map((a) => Array.from(a))", key
    )
    return data


def open_tab(page: Any, name: str) -> None:
    page.click(f'nav.tabs button[data-tab="{name}"]')
    expect(page.locator(f"#tab-{name}")).to_be_visible()


def test_upload_csv_draws_the_family_of_curves(page: Any, tmp_path: Path) -> None:
    text = DEFAULT_CSV.read_text().replace("# Oil", "# uploaded from the browser test\n# Oil", 1)
    csv = tmp_path / "vendor-x-30lpm.csv"
    csv.write_text(text)
    open_tab(page, "flowmaps")
    page.set_input_files("#fm-file", str(csv))
    expect(page.locator("#fm-file-name")).to_contain_text("press Upload")  # not stored yet
    expect(page.locator("#fm-list tbody tr", has_text="vendor-x-30lpm")).to_have_count(0)
    expect(page.locator("#fm-name")).to_have_value("vendor-x-30lpm")
    page.click("#fm-upload")
    expect(page.locator("#fm-file-name")).to_contain_text("stored", timeout=15_000)
    expect(page.locator("#fm-list tbody tr", has_text="vendor-x-30lpm")).to_have_count(1)
    legend = page.locator("#fm-plot .u-legend")
    for dp in ("3.5", "7", "14", "28", "42", "56", "69"):
        expect(legend).to_contain_text(f"ΔP {dp} bar")
    expect(legend).to_contain_text("cracking point")
    expect(page.locator("#fm-plot canvas")).to_have_count(1)
    data = plot_data(page, "flowmap.family")
    assert len(data) == 1 + 7 + 1  # commands, seven ΔP curves, the cracking points
    commands = data[0]
    assert commands[0] == 0 and commands[-1] == 100
    top = [q for q in data[7] if q is not None]
    assert 55.0 < top[-1] < 60.0  # Q at 100 % and 69 bar, L/min
    cracking = [c for c, q in zip(commands, data[8], strict=True) if q is not None]
    assert cracking == [30.0]
    expect(page.locator("#fm-info")).to_contain_text("uploaded from the browser test")


def test_invalid_upload_shows_the_line_and_stores_nothing(
    page: Any, server: Server, tmp_path: Path
) -> None:
    before = len(server.api.get("/api/flowmaps").json())
    bad = tmp_path / "broken.csv"
    bad.write_text("# a catalogue page\ncommand_pct,dp_bar,q_lpm\n0,3.5,0\n50,3.5,abc\n")
    open_tab(page, "flowmaps")
    page.set_input_files("#fm-file", str(bad))
    page.click("#fm-upload")
    box = page.locator("#fm-error")
    expect(box).to_be_visible()
    expect(box).to_contain_text("line 4")
    expect(box).to_contain_text("not a number: 'abc'")  # the server's own message
    assert box.inner_text().count("line 4") == 1  # said once, in the badge
    expect(box.locator(".bad-line")).to_contain_text("50,3.5,abc")
    assert len(server.api.get("/api/flowmaps").json()) == before


def test_bad_field_shows_the_server_message_next_to_it(page: Any, server: Server) -> None:
    n_runs = len(server.api.get("/api/runs").json())
    page.fill('[data-field="payload_kg"]', "99")
    page.click("#rf-start")
    slot = page.locator('.field-error[data-for="payload_kg"]')
    expect(slot).to_contain_text("must be within 0 … 45 kg, got 99")
    expect(page.locator('[data-field="payload_kg"]')).to_have_class("num invalid")
    assert len(server.api.get("/api/runs").json()) == n_runs


def test_arc_run_from_the_form_finishes_with_estimates_plotted(page: Any) -> None:
    page.select_option("#rf-preset", "fig3_25")
    page.select_option('[data-field="controller"]', "arc")
    page.select_option('[data-field="profile"]', "ideal")  # the ideal model's θ1 and adaptation
    page.fill('[data-field="duration_s"]', "3")
    page.uncheck("#rf-follow-3d")
    page.evaluate(
        "window.pv.runEvents = [];"
        "window.addEventListener('progvalve:run', (e) => window.pv.runEvents.push(e.detail))"
    )
    page.click("#rf-start")
    expect(page.locator("#rv-status")).to_have_text("done", timeout=60_000)
    shown = page.evaluate("location.hash").removeprefix("#run=")
    assert page.evaluate("window.pv.runEvents") == [{"runId": shown}]  # for the 3D scene
    expect(page.locator("#rv-cards")).to_contain_text("supply energy")
    expect(page.locator("#rv-cards")).to_contain_text("kJ")
    # "done" shows before the stored series are read and drawn
    page.wait_for_function("() => (window.pv.plots['run.theta1']?.data[0]?.length || 0) > 1000")
    t, theta1, lo, hi, true = plot_data(page, "run.theta1")
    assert len(t) > 1000 and math.isclose(t[-1] or 0.0, 3.0, abs_tol=0.01)
    expected = J_C / (J_C + 25.0 * L_E**2)
    assert true[0] is not None and math.isclose(true[0], expected, rel_tol=1e-9)
    assert lo[0] is not None and hi[0] is not None
    finals = [v for v in theta1 if v is not None]
    assert all(lo[0] - 1e-12 <= v <= hi[0] + 1e-12 for v in finals)  # projection keeps bounds
    assert abs(finals[-1] - expected) < 0.5 * abs(1.0 - expected)  # adapted toward the truth
    # every other plot of the run view has the stored series too
    for key in ("run.q", "run.e", "run.p", "run.u", "run.mode", "run.theta3", "run.theta4"):
        assert len(plot_data(page, key)[1]) == len(t), key
    # the plot cursor tells the 3D scene which instant of which run it is at
    page.evaluate(
        "window.pv.cursorEvents = [];"
        "window.addEventListener('progvalve:cursor', (e) => window.pv.cursorEvents.push(e.detail))"
    )
    box = page.locator("#pl-e .u-over").bounding_box()
    page.mouse.move(box["x"] + 0.5 * box["width"], box["y"] + 0.5 * box["height"])
    page.wait_for_function("() => window.pv.cursorEvents.length > 0")
    ev = page.evaluate("window.pv.cursorEvents.at(-1)")
    assert ev["runId"] == page.evaluate("location.hash").removeprefix("#run=")
    assert 0.5 < ev["tS"] < 2.5
    # whether rows were plotted live depends on whether the warm worker finished the run before
    # the page asked for it; test_sessions follows a run slowed to be sure it is still running


def test_compare_overlays_two_runs_with_a_shared_cursor(page: Any, server: Server) -> None:
    a = server.run({"controller": "arc", "duration_s": 2, "valves": FIG3_VALVES})
    b = server.run({"controller": "drc", "duration_s": 2, "valves": FIG3_VALVES})
    assert a["status"] == b["status"] == "done"
    open_tab(page, "compare")
    for rid in (a["id"], b["id"]):
        page.locator(f'#cmp-list input[value="{rid}"]').check()
    page.click("#cmp-overlay")
    expect(page.locator("#cmp-table tbody tr")).to_have_count(2)
    page.wait_for_function("() => window.pv.plots['compare.e']?.data.length === 3")
    t, e_arc, e_drc = plot_data(page, "compare.e")
    assert len(t) > 500 and all(v is not None for v in e_arc[:50] + e_drc[:50])
    # one cursor for all overlay plots: hovering the error plot moves the angle plot's cursor
    over = page.locator("#cmp-e .u-over")
    box = over.bounding_box()
    page.mouse.move(box["x"] + 0.6 * box["width"], box["y"] + 0.5 * box["height"])
    page.wait_for_function(
        "() => Math.abs(pv.plots['compare.q'].cursor.idx - pv.plots['compare.e'].cursor.idx) <= 1"
        " && pv.plots['compare.e'].cursor.idx != null"
    )
    assert page.evaluate("pv.plots['compare.q'].cursor.sync.key") == "compare"


def test_reproduce_fig3_in_one_click(page: Any) -> None:
    open_tab(page, "compare")
    page.fill("#cmp-fig3-duration", "1")
    page.click("#cmp-fig3")
    expect(page.locator("#cmp-note")).to_contain_text("final |e| ARC", timeout=90_000)
    legend = page.locator("#cmp-e .u-legend")
    for label in ("ARC 0 kg", "DRC 0 kg", "ARC 25 kg", "DRC 25 kg"):
        expect(legend).to_contain_text(label)
    assert len(plot_data(page, "compare.e")) == 5


def test_batch_sweep_table_sorts_and_plots(page: Any) -> None:
    open_tab(page, "batches")
    page.fill("#bt-duration", "1")
    page.click("#bt-create")  # payload 0, 25 × controller arc, drc (the default rows)
    expect(page.locator("#bt-title")).to_contain_text("4 runs, done", timeout=90_000)
    rows = page.locator("#bt-table tbody tr")
    expect(rows).to_have_count(4)
    header = page.locator("#bt-table th", has_text="final |e|")
    header.click()
    col = page.evaluate(
        "(() => { const ths = [...document.querySelectorAll('#bt-table th')];"
        " const i = ths.findIndex((th) => th.textContent.includes('final |e|'));"
        " return [...document.querySelectorAll('#bt-table tbody tr')]"
        ".map((tr) => Number(tr.children[i].textContent)); })()"
    )
    assert col == sorted(col)
    with page.expect_download() as dl:
        page.click("#bt-csv")
    lines = Path(dl.value.path()).read_text().splitlines()
    assert len(lines) == 5 and "final |e|" in lines[0]
    # batch rows link to their runs
    run_id = page.locator("#bt-table a.bt-run").first.text_content()
    page.locator("#bt-table a.bt-run").first.click()
    expect(page.locator("#rv-title")).to_contain_text(run_id or "?", timeout=10_000)
    open_tab(page, "batches")
    data = plot_data(page, "batch.plot")
    assert data[0] == [0, 25] and len(data) == 3  # one line per controller
