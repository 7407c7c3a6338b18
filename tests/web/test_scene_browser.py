"""The 3D scene in real Chromium, with the real viser client in the dashboard's iframe.

Each page gets a scene of its own (its tab id is in ``window.pv.scene``); the assertions read
that tab's state from ``GET /api/scene/tabs/<id>`` (the handle state the server sent to that
page), the iframe's DOM, and the screenshots left in ``tests/web/artifacts/``. The viser
client is heavy under software WebGL, so only these tests load it.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Iterator
from typing import Any

import msgspec
import pytest
import zstandard
from playwright.sync_api import expect

from progvalve.boom import BoomParams
from server.viser_scene import geometry as g
from server.viser_scene.panel import NOT_LISTED
from server.viser_scene.text import plain
from tests.web import viser_wire
from tests.web.conftest import ARTIFACTS, RequestLog, Server
from tests.web.test_scene import project

MIN_FRAME_PX = 640
"""The width ``web/js/scene.js`` lays a narrow iframe out at."""
CRAFTED = '<iframe id="pv-injected" srcdoc="<script>parent.parent.pvPwned = 1</script>"></iframe>'


def open_page(
    browser: Any, server: Server, viewport: dict[str, int]
) -> tuple[Any, Any, RequestLog]:
    context = browser.new_context(viewport=viewport, base_url=server.url)
    page = context.new_page()
    log = RequestLog()
    page.on("request", lambda r: log.urls.append(r.url))
    page.on("websocket", lambda ws: log.urls.append(ws.url))
    page.on("pageerror", lambda e: log.page_errors.append(str(e)))
    return context, page, log


def start(page: Any) -> str:
    """Open the dashboard and wait for its scene's viser client; the tab id."""
    page.goto("/")
    page.wait_for_function("window.pv && window.pv.ready === true", timeout=30_000)
    tab: str = page.evaluate("window.pv.scene.tabId")
    expect(page.frame_locator("#scene-frame").locator("body")).not_to_contain_text(
        "Connecting", timeout=60_000
    )
    return tab


def tab_state(server: Server, tab: str) -> dict[str, Any]:
    state: dict[str, Any] = server.api.get(f"/api/scene/tabs/{tab}").json()
    return state


def wait_tab(server: Server, tab: str, predicate: Any, timeout_s: float = 60.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        state = tab_state(server, tab)
        if predicate(state):
            return state
        assert time.monotonic() < deadline, f"tab state never matched: {state}"
        time.sleep(0.1)


def cursor(page: Any, run_id: str, t_s: float) -> None:
    """What the dashboard's plots dispatch when their cursor moves."""
    page.evaluate(
        "([runId, tS]) => window.dispatchEvent("
        "new CustomEvent('progvalve:cursor', {detail: {runId, tS}}))",
        [run_id, t_s],
    )


def finish(context: Any, page: Any, log: RequestLog, name: str) -> None:
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / f"{name}.png"))
    context.close()
    assert log.external() == [], f"requests left 127.0.0.1: {log.external()}"
    assert log.page_errors == [], f"errors in the page: {log.page_errors}"


@pytest.fixture(scope="module")
def done_run(server: Server) -> dict[str, Any]:
    run = server.run({"controller": "arc", "payload_kg": 25, "duration_s": 3})
    assert run["status"] == "done"
    return run


def test_at_1366x768_the_boom_is_framed_clear_of_the_panel(
    browser: Any, server: Server, done_run: dict[str, Any]
) -> None:
    context, page, log = open_page(browser, server, {"width": 1366, "height": 768})
    tab = start(page)
    cursor(page, done_run["id"], 1.2)
    state = wait_tab(server, tab, lambda s: s["camera"] is not None and s["t_s"] == 1.2)
    camera = state["camera"]
    width, height = camera["canvas_px"]
    frame = page.locator("#scene-frame")
    box, scale = frame.bounding_box(), float(frame.get_attribute("data-scale"))
    # the iframe is laid out wide enough for viser's side panel (its phone layout puts the
    # panel over the view), and scaled into the column without overflowing it
    assert scale * MIN_FRAME_PX == pytest.approx(box["width"], abs=1.0)
    pane = page.locator("#scene-pane").bounding_box()
    assert box["x"] + box["width"] <= pane["x"] + pane["width"] + 0.5
    # the canvas the client reported is the iframe less the minimized panel's rail
    assert camera["panel_minimized"] is True
    assert MIN_FRAME_PX - 60 < width <= MIN_FRAME_PX and 0 < height <= box["height"] / scale + 1
    extent = g.scene_extent(BoomParams())
    for x in (extent.x_min, extent.x_max):
        for z in (extent.z_min, extent.z_max):
            u, v = project(
                (x, 0.0, z),
                camera["position"],
                camera["look_at"],
                camera["fov_rad"],
                width / height,
            )
            assert abs(u) < 1.0 and abs(v) < 1.0, (x, z, u, v)
    time.sleep(1.5)  # a few frames of the software renderer for the screenshot
    ARTIFACTS.mkdir(exist_ok=True)
    page.locator("#scene-pane").screenshot(path=str(ARTIFACTS / "scene-1366x768.png"))
    finish(context, page, log, "scene-1366x768-page")
