"""The dashboard on a fresh install, in real Chromium: while the compiled engine builds, the
run bar, its note and the Recent-runs row say so with the kernels compiled so far, and the
finished run's card counts what its user waited (a real ``progvalve serve`` on an empty
kernel cache)."""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from playwright.sync_api import expect

from tests.web.conftest import ARTIFACTS, Server, _open_dashboard, serve_dashboard

pytestmark = pytest.mark.slow  # Chromium, and the service compiles its engine from scratch
CLIP = {"x": 0, "y": 0, "width": 1600, "height": 420}


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    cache = Path(tmp_path_factory.mktemp("empty-kernel-cache"))
    yield from serve_dashboard(tmp_path_factory, PROGVALVE_CACHE_DIR=str(cache))


@pytest.fixture
def page(browser: Any, server: Server, request: pytest.FixtureRequest) -> Iterator[Any]:
    yield from _open_dashboard(browser, server, request, real_scene=False)


def test_a_run_during_the_engine_build_says_so_and_its_wait_is_counted(
    page: Any, server: Server
) -> None:
    assert server.api.get("/api/health").json()["engine"]["state"] == "compiling"
    page.fill('[data-field="duration_s"]', "4")
    page.uncheck("#rf-follow-3d")
    page.click("#rf-start")  # a new user's first run, from the form
    page.wait_for_function("() => location.hash.startsWith('#run=')", timeout=30_000)
    rid = page.evaluate("location.hash").removeprefix("#run=")
    badge = page.locator("#rv-engine")
    expect(badge).to_be_visible(timeout=60_000)
    expect(badge).to_contain_text(re.compile(r"compiling engine · \d+/\d+ kernels"))
    note = page.locator("#rv-engine-note")
    expect(note).to_contain_text("Compiling the simulation engine")
    expect(note).to_contain_text(re.compile(r"(goes on uncompiled|waits in the queue)"))
    total = int(re.search(r"/(\d+) kernels", badge.inner_text()).group(1))  # type: ignore[union-attr]
    assert total > 0
    ARTIFACTS.mkdir(exist_ok=True)  # for people (docs/service/dashboard.md shows one)
    page.screenshot(path=str(ARTIFACTS / "engine-compiling.png"), clip=CLIP)
    progress = page.locator("#rv-engine-progress")
    assert 0.0 <= float(progress.evaluate("(el) => el.value")) < 1.0
    row = page.locator(f'#run-list tbody tr[data-id="{rid}"]')
    expect(row.locator(".rl-engine")).to_contain_text("compiling engine", timeout=30_000)

    run = server.wait(rid)
    assert run["status"] == "done" and run["waited_s"] >= run["wall_s"]
    expect(badge).to_be_hidden(timeout=30_000)
    expect(note).to_be_hidden()
    waited = page.locator("#rv-cards .card", has_text="waited (queue + compile + run)")
    expect(waited).to_have_count(1, timeout=30_000)
    shown = float(waited.locator(".card-value").inner_text().split()[0])
    assert shown == pytest.approx(run["waited_s"], rel=6e-3)  # three significant digits
    expect(page.locator("#rv-cards .card", has_text="run in the worker")).to_have_count(1)
    expect(row.locator(".rl-engine")).to_have_count(0, timeout=30_000)
