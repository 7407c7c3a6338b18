"""The Content-Security-Policy in real Chromium: the dashboard's tabs, the 3D scene in its
iframe and the API documentation run under it without a single violation.

Every frame reports each violation twice: Chromium logs it to the console ("Refused to ..."),
and an init script turns the frame's ``securitypolicyviolation`` event into a console error
naming the directive and the blocked resource. A policy that blocked anything the pages use
(an inline script, ``eval``, WebAssembly, a worker, a style, the websocket) would fail here.
"""

from __future__ import annotations

import time
from typing import Any

import httpx
import pytest
from playwright.sync_api import expect

from tests.web.conftest import ARTIFACTS, RequestLog, Server, next_frames

pytestmark = pytest.mark.slow

REPORT = """
document.addEventListener("securitypolicyviolation", (e) => {
  console.error(`CSP violation: ${e.violatedDirective} blocked ${e.blockedURI} ` +
                `at ${e.sourceFile}:${e.lineNumber} in ${e.documentURI}`);
});
"""
TABS = ("run", "flowmaps", "logs", "compare", "batches", "calibration", "tuning")


class Console:
    """Console messages of a page and its frames that report a CSP violation."""

    def __init__(self, page: Any) -> None:
        self.violations: list[str] = []
        self.messages = 0
        page.on("console", self._add)

    def _add(self, msg: Any) -> None:
        self.messages += 1
        text = msg.text
        if "CSP violation" in text or "Content Security Policy" in text:
            self.violations.append(text)


class InFlight:
    """The requests of a page and its frames that have not ended, its live event stream
    aside (that one stays open as long as the page, so the page is never "network idle")."""

    def __init__(self, page: Any) -> None:
        self.page = page
        self.open: set[Any] = set()
        page.on("request", self._start)
        page.on("requestfinished", self.open.discard)
        page.on("requestfailed", self.open.discard)

    def _start(self, request: Any) -> None:
        if request.resource_type != "eventsource":
            self.open.add(request)

    def settle(self, quiet_s: float = 0.3, timeout_s: float = 15.0) -> None:
        """Until no request has been open for ``quiet_s`` (the dashboard's polls start new
        ones now and then), or ``timeout_s`` has passed."""
        deadline = time.monotonic() + timeout_s
        quiet_since = time.monotonic()
        while time.monotonic() < deadline:
            self.page.wait_for_timeout(50)  # playwright delivers the events meanwhile
            if self.open:
                quiet_since = time.monotonic()
            elif time.monotonic() - quiet_since >= quiet_s:
                return


def _context(browser: Any, server: Server) -> tuple[Any, Any, Console, RequestLog]:
    context = browser.new_context(viewport={"width": 1600, "height": 1000}, base_url=server.url)
    context.add_init_script(REPORT)  # runs in every frame, the viser iframe included
    page = context.new_page()
    console = Console(page)
    log = RequestLog()
    page.on("request", lambda r: log.urls.append(r.url))
    page.on("pageerror", lambda e: log.page_errors.append(str(e)))
    return context, page, console, log


@pytest.fixture(scope="module")
def finished_run(server: Server) -> dict[str, Any]:
    run = server.run({"controller": "arc", "payload_kg": 25, "duration_s": 2})
    assert run["status"] == "done"
    return run


@pytest.fixture(scope="module")
def other_run(server: Server) -> dict[str, Any]:
    run = server.run({"controller": "drc", "payload_kg": 25, "duration_s": 2})
    assert run["status"] == "done"
    return run


def test_every_page_sends_its_policy_and_nosniff(server: Server) -> None:
    for path, directive in (
        ("/", "script-src 'self';"),
        ("/viser/", "'wasm-unsafe-eval'"),
        ("/docs", "script-src 'self';"),
        ("/redoc", "script-src 'self';"),
        ("/api/health", "default-src 'none'"),
    ):
        r = httpx.get(server.url + path, timeout=30.0)
        assert r.status_code == 200, path
        assert r.headers["x-content-type-options"] == "nosniff"
        assert r.headers["x-frame-options"] == "SAMEORIGIN"
        csp = r.headers["content-security-policy"]
        assert directive in csp, (path, csp)
        assert "frame-ancestors" in csp
        if path != "/viser/":  # viser's WebAssembly bindings build functions at run time
            assert "unsafe-eval'" not in csp.replace("wasm-unsafe-eval", ""), csp
            assert "script-src 'self' 'unsafe-inline'" not in csp


def test_dashboard_tabs_and_3d_scene_raise_no_csp_violation(
    browser: Any, server: Server, finished_run: dict[str, Any], other_run: dict[str, Any]
) -> None:
    context, page, console, log = _context(browser, server)
    fetches = InFlight(page)
    try:
        page.goto("/")
        page.wait_for_function("() => window.pv && window.pv.ready === true", timeout=30_000)
        frame = page.frame_locator("#scene-frame")
        expect(frame.locator("body")).not_to_contain_text("Connecting", timeout=90_000)
        tab = page.evaluate("window.pv.scene.tabId")
        # the finished run in the 3D scene, replayed: the scene draws and plays it
        r = server.api.post(
            f"/api/scene/tabs/{tab}/load", json={"run_id": finished_run["id"], "play": True}
        )
        assert r.status_code == 200, r.text
        page.locator("#run-list .refresh").click()
        page.locator("#run-list tbody tr", has_text=finished_run["id"]).first.click()
        for name in TABS:
            page.click(f"nav.tabs button[data-tab='{name}']")
            expect(page.locator(f"#tab-{name}")).to_be_visible()
            # the tab's fetches answered and its plots drawn (the violations of whatever has
            # drawn are collected either way)
            fetches.settle()
            next_frames(page)
        # the comparison table and its colour swatches
        page.click("nav.tabs button[data-tab='compare']")
        for rid in (finished_run["id"], other_run["id"]):
            page.locator(f'#cmp-list input[value="{rid}"]').check()
        page.click("#cmp-overlay")
        expect(page.locator("#cmp-table tbody tr")).to_have_count(2)
        swatch = page.locator("#cmp-table .swatch").first
        assert swatch.evaluate("s => getComputedStyle(s).backgroundColor") != "rgba(0, 0, 0, 0)"
        page.click("nav.tabs button[data-tab='run']")
        frame.get_by_text("progvalve").first.click()  # the scene's panel (viser's GUI)
        state = server.api.get(f"/api/scene/tabs/{tab}").json()
        assert state["run_id"] == finished_run["id"] and state["frames"] > 0, state
        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "csp_dashboard.png"))
    finally:
        context.close()
    assert console.violations == [], console.violations
    assert log.page_errors == [], log.page_errors
    assert log.external() == [], log.external()


@pytest.mark.parametrize(
    ("path", "ready"),
    [("/docs", ".swagger-ui .opblock"), ("/redoc", "[data-section-id]")],
)
def test_api_docs_render_offline_without_csp_violation(
    browser: Any, server: Server, path: str, ready: str
) -> None:
    context, page, console, log = _context(browser, server)
    try:
        page.goto(path)
        expect(page.locator(ready).first).to_be_visible(timeout=60_000)
        expect(page.locator("body")).to_contain_text("/api/runs")
        page.screenshot(path=str(ARTIFACTS / f"csp_docs{path.replace('/', '_')}.png"))
    finally:
        context.close()
    assert console.violations == [], console.violations
    assert log.page_errors == [], log.page_errors
    assert log.external() == [], f"the API docs reached out: {log.external()}"
    assert any("/ui/vendor/" in u for u in log.urls), log.urls
