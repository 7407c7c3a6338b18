"""Fixtures of the dashboard tests: a real ``progvalve serve`` and Debian's Chromium.

The browser is driven with the ``playwright`` package against the system Chromium
(``executable_path``; ``playwright install`` cannot download here). ``scripts/test.sh``
installs Chromium when it is missing. Every page keeps a log of the URLs it requested
(documents, scripts, fetches, event streams and websockets, in every frame); a test fails
if any of them left this machine. Each test leaves a screenshot in ``tests/web/artifacts/``.
"""

from __future__ import annotations

import contextlib
import os
import re
import urllib.parse
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.server.serverproc import running_server, server_env
from tests.waiting import HttpClient, eventually, get_json, wait_status

REPO = Path(__file__).resolve().parents[2]
# The in-process apps are reached by TestClient as http://testserver: a name the host guard
# (progvalve_server.security.HostGuard) accepts only when it is listed, as a deployment lists
# its public names. Servers in subprocesses do not inherit it (serverproc.server_env).
os.environ.setdefault("PROGVALVE_ALLOWED_HOSTS", "testserver")
ARTIFACTS = Path(__file__).resolve().parent / "artifacts"
CHROMIUM = os.environ.get("PROGVALVE_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
]
LOCAL_HOSTS = frozenset({"127.0.0.1", "localhost"})
LOCAL_SCHEMES = frozenset({"data", "blob", "about"})
VIEWPORT = {"width": 1600, "height": 1000}


@dataclass
class Server:
    """A running ``progvalve serve`` and an HTTP client for setting up test data."""

    url: str
    api: httpx.Client
    log_path: Path

    def run(self, config: dict[str, Any], timeout_s: float = 600.0) -> dict[str, Any]:
        """Start a run through the API and wait until it has finished (the bound is for a
        hang, not a speed: a cold server compiles its kernels first)."""
        rid = self.api.post("/api/runs", json=config).raise_for_status().json()["id"]
        return self.wait(rid, timeout_s)

    def wait(self, run_id: str, timeout_s: float = 600.0) -> dict[str, Any]:
        """The run once it has finished."""
        return wait_status(self.api, f"/api/runs/{run_id}", timeout_s)


def wait_tab(
    client: HttpClient,
    tab_id: str,
    until: Callable[..., object],
    timeout_s: float = 60.0,
) -> dict[str, Any]:
    """The state of one tab's 3D scene (``GET /api/scene/tabs/<id>``) once ``until`` holds."""
    return eventually(
        lambda: get_json(client, f"/api/scene/tabs/{tab_id}"),
        timeout_s,
        until=until,
        what=f"the scene of tab {tab_id} to change as expected",
    )


NEXT_FRAMES = """(n) => new Promise((done) => {
  const step = (k) => (k > 0 ? requestAnimationFrame(() => step(k - 1)) : done());
  step(n);
})"""


def next_frames(target: Any, n: int = 2) -> None:
    """Until a page (or frame) has drawn ``n`` more frames: by then its layout has followed a
    change, its ResizeObservers have run and the redraws they asked for are drawn."""
    target.evaluate(NEXT_FRAMES, n)


def serve_dashboard(
    tmp_path_factory: pytest.TempPathFactory, **env_overrides: str
) -> Iterator[Server]:
    """``progvalve serve`` on a free port and a fresh data dir, with the 3D scene, 2 workers
    and the given environment."""
    data_dir = tmp_path_factory.mktemp("web-store")
    log_path = data_dir / "server.log"
    env = server_env(PROGVALVE_SCENE="true", PROGVALVE_WORKERS="2", **env_overrides)
    with running_server(data_dir, log_path, env=env) as proc:
        api = httpx.Client(base_url=proc.url, timeout=10.0)
        try:
            yield Server(proc.url, api, log_path)
        finally:
            api.close()


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """The module's dashboard server (see :func:`serve_dashboard`)."""
    yield from serve_dashboard(tmp_path_factory)


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    """Debian's Chromium, headless, with no background traffic: one per test module, so that
    playwright's event loop (and the greenlets it switches) ends with the module and never
    runs under another module's tests in the same test process (scripts/test.sh runs two)."""
    if not Path(CHROMIUM).exists():
        pytest.fail(
            f"{CHROMIUM} is missing: run scripts/test.sh (it installs Debian's chromium) "
            "or apt-get install -y chromium"
        )
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        try:
            yield b
        finally:
            b.close()


@dataclass
class RequestLog:
    """Every URL a page asked for, in any frame, and the errors the page raised."""

    urls: list[str] = field(default_factory=list)
    page_errors: list[str] = field(default_factory=list)

    def external(self) -> list[str]:
        out = []
        for url in self.urls:
            parts = urllib.parse.urlsplit(url)
            if parts.scheme in LOCAL_SCHEMES:
                continue
            if parts.hostname not in LOCAL_HOSTS:
                out.append(url)
        return out


SCENE_STUB = (
    "<!doctype html><html><body style='font:14px sans-serif;color:#888;padding:2em'>"
    "3D scene not loaded in this test</body></html>"
)


def _open_dashboard(
    browser: Any,
    server: Server,
    request: pytest.FixtureRequest,
    *,
    real_scene: bool,
    viewport: dict[str, int] | None = None,
    context: Any = None,
    shot: str | None = None,
) -> Iterator[Any]:
    own_context = context is None
    if context is None:
        context = browser.new_context(
            viewport=viewport or VIEWPORT, base_url=server.url, accept_downloads=True
        )
    if not real_scene:
        # viser's client takes ~10 s of CPU to start under software WebGL, and a same-origin
        # iframe shares the page's main thread: tests that do not look at the scene get a stub
        context.route(
            re.compile(r"/viser/(tab/[^/]+/)?$"),
            lambda route: route.fulfill(body=SCENE_STUB, content_type="text/html"),
        )
    pg = context.new_page()
    if not own_context and viewport is not None:
        pg.set_viewport_size(viewport)
    log = RequestLog()
    pg.on("request", lambda r: log.urls.append(r.url))
    pg.on("websocket", lambda ws: log.urls.append(ws.url))
    pg.on("pageerror", lambda e: log.page_errors.append(str(e)))
    pg.request_log = log
    pg.goto("/")
    pg.wait_for_function("() => window.pv && window.pv.ready === true", timeout=30_000)
    try:
        yield pg
    finally:
        ARTIFACTS.mkdir(exist_ok=True)
        pg.screenshot(path=str(ARTIFACTS / f"{shot or request.node.name}.png"), full_page=True)
        if own_context:
            context.close()
        else:
            pg.close()
    assert log.urls, "the request log is empty"
    assert log.external() == [], f"requests left 127.0.0.1: {log.external()}"
    assert log.page_errors == [], f"errors in the page: {log.page_errors}"


open_dashboard = contextlib.contextmanager(_open_dashboard)
"""``with open_dashboard(browser, server, request, real_scene=False, viewport=...) as page``:
a dashboard tab at a given size (or in a given context), checked and screenshotted like
``page``."""


@pytest.fixture
def page(browser: Any, server: Server, request: pytest.FixtureRequest) -> Iterator[Any]:
    """A fresh tab on the dashboard (3D iframe stubbed); screenshot and request check after."""
    yield from _open_dashboard(browser, server, request, real_scene=False)


@pytest.fixture
def scene_page(browser: Any, server: Server, request: pytest.FixtureRequest) -> Iterator[Any]:
    """Like ``page``, with the real viser client in the dashboard's 3D iframe."""
    yield from _open_dashboard(browser, server, request, real_scene=True)
