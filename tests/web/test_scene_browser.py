"""The 3D scene in real Chromium, with the real viser client in the dashboard's iframe.

Each page gets a scene of its own (its tab id is in ``window.pv.scene``); the assertions read
that tab's state from ``GET /api/scene/tabs/<id>`` (the handle state the server sent to that
page), the iframe's DOM, and the screenshots left in ``tests/web/artifacts/``. The viser
client is heavy under software WebGL, so only these tests load it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import httpx
import pytest
from playwright.sync_api import expect

from progvalve.boom import BoomParams
from progvalve_server.viser_scene import geometry as g
from progvalve_server.viser_scene.panel import NOT_LISTED, PANEL_WIDTH_PX
from progvalve_server.viser_scene.text import plain
from tests.server.serverproc import running_server, server_env
from tests.web import viser_wire
from tests.web.conftest import ARTIFACTS, RequestLog, Server, next_frames, wait_tab
from tests.web.test_scene import assert_in_view
from tests.web.viser_mitm import ViserMitm

pytestmark = pytest.mark.slow  # Chromium and the real viser client

MIN_FRAME_PX = 640
"""The width ``web/js/scene.js`` lays a narrow iframe out at."""
CRAFTED = '<iframe id="pv-injected" srcdoc="<script>parent.parent.pvPwned = 1</script>"></iframe>'


def open_page(
    browser: Any, server: Server, viewport: dict[str, int], *, bypass_csp: bool = False
) -> tuple[Any, Any, RequestLog]:
    context = browser.new_context(viewport=viewport, base_url=server.url, bypass_csp=bypass_csp)
    page = context.new_page()
    log = RequestLog()
    page.on("request", lambda r: log.urls.append(r.url))
    page.on("websocket", lambda ws: log.urls.append(ws.url))
    page.on("pageerror", lambda e: log.page_errors.append(str(e)))
    return context, page, log


def start(page: Any) -> str:
    """Open the dashboard and wait for its scene's viser client; the tab id."""
    page.goto("/")
    page.wait_for_function("() => window.pv && window.pv.ready === true", timeout=30_000)
    tab: str = page.evaluate("window.pv.scene.tabId")
    expect(page.frame_locator("#scene-frame").locator("body")).not_to_contain_text(
        "Connecting", timeout=60_000
    )
    return tab


def tab_state(server: Server, tab: str) -> dict[str, Any]:
    state: dict[str, Any] = server.api.get(f"/api/scene/tabs/{tab}").json()
    return state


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
    state = wait_tab(server.api, tab, lambda s: s["camera"] is not None and s["t_s"] == 1.2)
    camera = state["camera"]
    width, height = camera["canvas_px"]
    frame = page.locator("#scene-frame")
    box, scale = frame.bounding_box(), float(frame.get_attribute("data-scale"))
    # the iframe is laid out wide enough for viser's side panel (its phone layout puts the
    # panel over the view), and scaled into the column without overflowing it
    assert scale * MIN_FRAME_PX == pytest.approx(box["width"], abs=1.0)
    pane = page.locator("#scene-pane").bounding_box()
    assert box["x"] + box["width"] <= pane["x"] + pane["width"] + 0.5
    # the panel starts open, its playback controls in view; the canvas the client reported is
    # the iframe less the docked panel
    assert camera["panel_minimized"] is False
    expect(page.frame_locator("#scene-frame").get_by_role("button", name="Play")).to_be_visible()
    assert MIN_FRAME_PX - PANEL_WIDTH_PX - 60 < width <= MIN_FRAME_PX - PANEL_WIDTH_PX + 20
    assert 0 < height <= box["height"] / scale + 1
    assert_in_view(g.scene_extent(BoomParams()), camera, width / height)
    next_frames(page.locator("#scene-frame").element_handle().content_frame(), 30)
    ARTIFACTS.mkdir(exist_ok=True)
    page.locator("#scene-pane").screenshot(path=str(ARTIFACTS / "scene-1366x768.png"))
    finish(context, page, log, "scene-1366x768-page")


def test_two_pages_each_have_their_own_scene(
    browser: Any, server: Server, done_run: dict[str, Any]
) -> None:
    rid = done_run["id"]
    pages = [open_page(browser, server, {"width": 1600, "height": 1000}) for _ in range(2)]
    try:
        (_, page_a, _), (_, page_b, _) = pages
        tab_a, tab_b = start(page_a), start(page_b)
        assert tab_a != tab_b
        for tab in (tab_a, tab_b):
            wait_tab(server.api, tab, lambda s: s["connected"] and s["control"])
        # each page's plot cursor drives its own scene
        cursor(page_a, rid, 1.2)
        cursor(page_b, rid, 0.2)
        wait_tab(server.api, tab_a, lambda s: s["run_id"] == rid and s["t_s"] == 1.2)
        wait_tab(server.api, tab_b, lambda s: s["run_id"] == rid and s["t_s"] == 0.2)
        frame_a, frame_b = (p.frame_locator("#scene-frame") for p in (page_a, page_b))
        # each readout shows its time: the scene draws a pose before the readout of its time,
        # so both booms are drawn there now
        expect(frame_a.locator("body")).to_contain_text("t = 1.20 s", timeout=10_000)
        expect(frame_b.locator("body")).to_contain_text("t = 0.20 s", timeout=10_000)
        a, b = tab_state(server, tab_a), tab_state(server, tab_b)
        assert a["nodes"]["rod_position"][2] > b["nodes"]["rod_position"][2] + 0.01
        # page A replays (its Play button, in its own panel); page B's boom stays put
        frame_a.get_by_role("button", name="Play").click()
        wait_tab(server.api, tab_a, lambda s: s["t_s"] > 1.5)
        still = tab_state(server, tab_b)
        assert still["t_s"] == 0.2 and not still["playing"] and still["nodes"] == b["nodes"]
        # page B's 3D button on its run list replays the run there from 0; A is not reset
        page_b.click("#run-list .refresh")
        page_b.locator("#run-list tbody tr", has_text=rid).locator(".rl-3d").click()
        wait_tab(server.api, tab_b, lambda s: s["playing"] or s["t_s"] != 0.2)
        assert tab_state(server, tab_a)["t_s"] > 1.5
    finally:
        for i, (context, page, log) in enumerate(pages):
            finish(context, page, log, f"scene-two-pages-{'ab'[i]}")


def test_a_crafted_run_value_never_becomes_markup_in_chromium(
    browser: Any, server: Server, done_run: dict[str, Any]
) -> None:
    """The injection replayed on a real page's viser connection: when Load is clicked, the
    run dropdown's value is first set to a crafted ``<iframe srcdoc=...>`` (by a man in the
    middle of the page's websocket, as a crafted client would send it)."""
    # the man in the middle serves the scene from another port, a frame the dashboard's CSP
    # (frame-src 'self') refuses: this test is about the scene's escaping, so the policy is
    # bypassed here (tests/web/test_csp.py checks it)
    context, page, log = open_page(
        browser, server, {"width": 1600, "height": 1000}, bypass_csp=True
    )
    mitm = ViserMitm(server.url)

    def craft(m: dict[str, Any]) -> list[bytes]:
        if m.get("type") == "GuiUpdateMessage" and m.get("uuid") == mitm.elements.get("Load"):
            return [viser_wire.gui_update(mitm.elements["run"], value=CRAFTED)]
        return []

    mitm.on_client = craft
    try:
        tab = start(page)
        # the page's scene iframe, through the man in the middle (same tab id)
        page.evaluate(
            "(url) => { document.querySelector('#scene-frame').src = url; }",
            f"http://127.0.0.1:{mitm.port}/viser/tab/{tab}/",
        )
        frame = page.frame_locator("#scene-frame")
        expect(frame.locator("body")).to_contain_text("progvalve", timeout=60_000)
        wait_tab(server.api, tab, lambda s: s["connected"] and "Load" in mitm.elements)
        frame.get_by_text("Load a run").click()  # the panel starts open: unfold the picker
        frame.get_by_role("button", name="Load", exact=True).click()
        expect(frame.locator("body")).to_contain_text(NOT_LISTED.replace("**", ""), timeout=15_000)
        assert tab_state(server, tab)["run_id"] is None
        # text that does reach a markdown element, escaped as the scene escapes it, shows as
        # text; the same element given raw HTML renders it (so the check below can fail)
        title, *_, message = mitm.markdown
        control = '<b id="pv-raw-control">raw</b>'
        mitm.inject(
            viser_wire.encode_frame(
                [
                    viser_wire.GuiUpdate(uuid=title, updates={"_markdown": plain(CRAFTED)}),
                    viser_wire.GuiUpdate(uuid=message, updates={"_markdown": control}),
                ]
            )
        )
        expect(frame.locator("#pv-raw-control")).to_have_count(1, timeout=10_000)
        expect(frame.locator("body")).to_contain_text(CRAFTED)
        assert frame.locator("#pv-injected").count() == 0
        assert frame.locator("iframe").count() == 0
        assert page.evaluate("window.pvPwned") is None
        ARTIFACTS.mkdir(exist_ok=True)
        page.locator("#scene-pane").screenshot(path=str(ARTIFACTS / "scene-injection-pane.png"))
    finally:
        finish(context, page, log, "scene-injection-refused")
        mitm.close()


def test_with_a_token_a_page_without_it_gets_a_read_only_scene(
    browser: Any, tmp_path: Path
) -> None:
    env = server_env(
        PROGVALVE_SCENE="true", PROGVALVE_API_TOKEN="s3cret-token", PROGVALVE_WORKERS="1"
    )
    with running_server(tmp_path / "data", tmp_path / "server.log", env=env) as proc:
        api = httpx.Client(base_url=proc.url, timeout=10.0)
        context = browser.new_context(viewport={"width": 1600, "height": 1000}, base_url=proc.url)
        page = context.new_page()
        posts: list[str] = []

        def note_post(request: Any) -> None:
            if request.method == "POST":
                posts.append(request.url)

        page.on("request", note_post)
        try:
            page.goto("/")
            page.wait_for_function("() => window.pv && window.pv.ready === true", timeout=30_000)
            tab: str = page.evaluate("window.pv.scene.tabId")
            assert tab.startswith("ro-") and page.evaluate("window.pv.scene.control") is False
            assert posts == []  # nothing was tried without the token
            frame = page.frame_locator("#scene-frame")
            expect(frame.locator("body")).not_to_contain_text("Connecting", timeout=60_000)
            state = wait_tab(api, tab, lambda s: s["connected"])
            assert state["control"] is False
            expect(frame.get_by_role("button", name="Play")).to_be_disabled()  # panel open
            expect(frame.locator("body")).to_contain_text("does not control it")
            expect(page.locator("#scene-note")).to_contain_text("read-only")
            # with the token in this browser, the next page load gets a scene it controls
            page.evaluate("localStorage.setItem('pv.token', 's3cret-token')")
            page.reload()
            page.wait_for_function("() => window.pv && window.pv.ready === true", timeout=30_000)
            assert page.evaluate("window.pv.scene.control") is True
            tab = page.evaluate("window.pv.scene.tabId")
            assert not tab.startswith("ro-")
            assert api.get(f"/api/scene/tabs/{tab}").json()["control"] is True
        finally:
            ARTIFACTS.mkdir(exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / "scene-token-read-only.png"))
            context.close()
            api.close()
