"""Real sessions in a real browser: exact default configs, the form and a running run kept
across a reload, two tabs at once, duplicate uploads, the boom's joint range, exports, units
and convergence at a glance."""

from __future__ import annotations

import io
import itertools
import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import scipy.io
from playwright.sync_api import expect

from progvalve import RunConfig
from progvalve.units import PA_PER_PSI
from progvalve.vocabulary import fig3_valve_errors
from tests.web.conftest import REPO, Server, _open_dashboard, open_dashboard, serve_dashboard
from tests.web.test_dashboard import plot_data

pytestmark = pytest.mark.slow  # Chromium

DEFAULT_CSV = REPO / "data" / "flowmaps" / "generic-poppet-30lpm.csv"


def started_run(page: Any) -> str:
    """Click Start run and return the id the API answered."""
    with page.expect_response(
        lambda r: r.url.endswith("/api/runs") and r.request.method == "POST"
    ) as resp:
        page.click("#rf-start")
    assert resp.value.status == 202, resp.value.text()
    rid: str = resp.value.json()["id"]
    return rid


def test_the_untouched_form_sends_the_apis_default_config(page: Any, server: Server) -> None:
    page.uncheck("#rf-follow-3d")
    with page.expect_request(lambda r: r.url.endswith("/api/runs") and r.method == "POST") as req:
        rid = started_run(page)
    sent = req.value.post_data_json
    expected = RunConfig().to_dict()

    def same(got: Any, want: Any, path: str) -> None:
        if isinstance(got, dict):
            for k, v in got.items():
                same(v, want[k], f"{path}.{k}")
        elif isinstance(got, list):
            assert len(got) == len(want), path
            for i, (g, w) in enumerate(zip(got, want, strict=True)):
                same(g, w, f"{path}[{i}]")
        else:
            assert got == want, path

    same(sent, expected, "config")  # every value sent is the default, to the last digit
    assert sent["trajectory"]["q_start_rad"] == -0.3  # shown in degrees, sent exactly
    ref = server.api.post("/api/runs", json={"duration_s": 12}).json()["id"]
    stored = server.api.get(f"/api/runs/{rid}").json()["config"]
    assert stored == server.api.get(f"/api/runs/{ref}").json()["config"]
    for r in (rid, ref):
        server.api.post(f"/api/runs/{r}/cancel")


@pytest.fixture(scope="module")
def slow_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """A server whose runs take seconds: every kernel runs uncompiled (``NUMBA_DISABLE_JIT``),
    as a compiled 40 s run ends in well under a second, before any reload could happen."""
    yield from serve_dashboard(tmp_path_factory, NUMBA_DISABLE_JIT="1")


@pytest.fixture
def slow_page(browser: Any, slow_server: Server, request: pytest.FixtureRequest) -> Iterator[Any]:
    yield from _open_dashboard(browser, slow_server, request, real_scene=False)


def test_a_reload_mid_run_keeps_the_form_and_the_whole_series(
    slow_page: Any, slow_server: Server
) -> None:
    page, server = slow_page, slow_server
    page.fill("#rf-name", "reload me")
    page.select_option('[data-field="profile"]', "ideal")  # θ1 true of the nominal machine
    page.fill('[data-field="payload_kg"]', "20")
    page.fill('[data-field="duration_s"]', "40")
    page.uncheck("#rf-follow-3d")
    rid = started_run(page)
    page.wait_for_function("() => (window.pv.liveRows || 0) > 20", timeout=60_000)
    before = page.evaluate("window.pv.plots['run.theta1'].data[0].length")
    # bounds and the true θ1 are drawn from the first sample, while the run runs
    t, _, lo, hi, true = page.evaluate(
        "(k) => window.pv.plots[k].data.map((a) => Array.from(a))", "run.theta1"
    )
    assert t[0] == 0.0  # the first live row is the run's first sample
    assert lo[0] is not None and hi[0] is not None
    assert math.isclose(true[0], 45.0 / (45.0 + 20.0 * 1.6**2), rel_tol=1e-12)
    page.reload()
    page.wait_for_function("() => window.pv && window.pv.ready === true")
    expect(page.locator("#rf-name")).to_have_value("reload me")
    expect(page.locator('[data-field="payload_kg"]')).to_have_value("20")
    expect(page.locator('[data-field="duration_s"]')).to_have_value("40")
    expect(page.locator('[data-field="profile"]')).to_have_value("ideal")
    assert page.evaluate("location.hash") == f"#run={rid}"
    expect(page.locator("#rv-title")).to_contain_text("reload me")
    page.wait_for_function(f"() => (window.pv.historyRows || 0) >= {before}", timeout=30_000)
    t = page.evaluate("Array.from(window.pv.plots['run.theta1'].data[0])")
    assert len(t) >= before and t[0] < 0.2  # the run from its start, not from the reload
    assert t == sorted(t) and len(set(t)) == len(t)
    server.api.post(f"/api/runs/{rid}/cancel")
    expect(page.locator("#rv-status")).to_have_text("cancelled", timeout=30_000)
    expect(page.locator("#rv-cancelled")).to_be_visible()  # said as such, not as an error
    expect(page.locator("#rv-error")).to_be_hidden()


def test_a_live_stream_that_connects_late_misses_no_row(
    slow_page: Any, slow_server: Server
) -> None:
    """The page reads the rows carried so far only once its stream is subscribed: a stream
    held up for a second and a half, while the run goes on, leaves no gap in the live plot."""
    page = slow_page
    page.fill('[data-field="duration_s"]', "40")
    page.uncheck("#rf-follow-3d")

    def late(route: Any) -> None:
        page.wait_for_timeout(1500)  # the run logs tens of rows meanwhile
        route.continue_()

    page.route("**/api/runs/*/live", late)
    rid = started_run(page)
    page.wait_for_function("() => (window.pv.liveRows || 0) > 20", timeout=60_000)
    t = page.evaluate("Array.from(window.pv.plots['run.theta1'].data[0])")
    slow_server.api.post(f"/api/runs/{rid}/cancel")
    assert page.evaluate("window.pv.historyRows") > 0  # the run had begun before the stream
    assert t[0] == 0.0
    gaps = [b - a for a, b in itertools.pairwise(t)]
    # rows are 50 ms of simulated time apart; the uncompiled run makes far less than 0.5 s of
    # simulated time in the 20 ms of wall time between two progress events
    assert max(gaps) < 0.5, max(gaps)


def test_two_tabs_work_independently(browser: Any, server: Server, request: Any) -> None:
    context = browser.new_context(base_url=server.url, viewport={"width": 1366, "height": 768})
    try:
        with (
            open_dashboard(
                browser, server, request, real_scene=False, context=context, shot="tab-a"
            ) as a,
            open_dashboard(
                browser, server, request, real_scene=False, context=context, shot="tab-b"
            ) as b,
        ):
            ids = {}
            for pg, kg in ((a, "10"), (b, "30")):
                pg.fill('[data-field="payload_kg"]', kg)
                pg.fill('[data-field="duration_s"]', "1")
                pg.uncheck("#rf-follow-3d")
                ids[kg] = started_run(pg)
            for pg, kg in ((a, "10"), (b, "30")):
                expect(pg.locator("#rv-status")).to_have_text("done", timeout=60_000)
                pg.reload()
                pg.wait_for_function("() => window.pv && window.pv.ready === true")
                expect(pg.locator('[data-field="payload_kg"]')).to_have_value(kg)
                expect(pg.locator("#rv-title")).to_contain_text(ids[kg])
                expect(pg.locator("#rv-title")).to_contain_text(f"{kg} kg")
    finally:
        context.close()


def test_a_duplicate_upload_is_named_and_offered(page: Any, server: Server, tmp_path: Path) -> None:
    csv = tmp_path / "dup.csv"
    csv.write_bytes(DEFAULT_CSV.read_bytes() + b"# duplicate test\r\n")
    page.click('nav.tabs button[data-tab="flowmaps"]')
    page.set_input_files("#fm-file", str(csv))
    page.fill("#fm-name", "first copy")
    page.click("#fm-upload")
    expect(page.locator("#fm-file-name")).to_contain_text("stored", timeout=15_000)
    n = len(server.api.get("/api/flowmaps").json())
    page.set_input_files("#fm-file", str(csv))
    page.fill("#fm-name", "second copy")
    page.click("#fm-upload")
    box = page.locator("#fm-error")
    expect(box).to_contain_text("already stored as 'first copy'")
    assert len(server.api.get("/api/flowmaps").json()) == n
    existing = next(m for m in server.api.get("/api/flowmaps").json() if m["name"] == "first copy")
    page.click(".fm-use-existing")
    expect(page.locator("#tab-run")).to_be_visible()
    expect(page.locator('[data-field="flowmap_id"]')).to_have_value(existing["id"])


def test_a_500_degree_target_is_refused_naming_the_field(page: Any, server: Server) -> None:
    n_runs = len(server.api.get("/api/runs", params={"limit": 1000}).json())
    page.click("summary:has-text('Trajectory')")
    page.fill('[data-field="trajectory.q_end_rad"]', "500")
    page.click("#rf-start")
    slot = page.locator('.field-error[data-for="trajectory.q_end_rad"]')
    expect(slot).to_contain_text("joint range")
    expect(slot).to_contain_text("41.4°")
    expect(page.locator('[data-field="trajectory.q_end_rad"]')).to_have_class("num invalid")
    assert len(server.api.get("/api/runs", params={"limit": 1000}).json()) == n_runs


def test_the_duration_limit_has_one_wording_and_number(page: Any, server: Server) -> None:
    limit = server.api.get("/api/health").json()["limits"]["max_duration_s"]
    expect(page.locator("#rf-duration-limit")).to_have_text(
        f"> 0 s and at most {limit:g} s on this server"
    )
    for value in (limit + 1, 1e9):
        page.fill('[data-field="duration_s"]', f"{value:g}")
        page.click("#rf-start")
        expect(page.locator('.field-error[data-for="duration_s"]')).to_have_text(
            f"must be > 0 s and at most {limit:g} s, got {int(value)!r}"  # JSON integers
        )


def test_a_gain_error_message_speaks_percent(page: Any) -> None:
    page.click("summary:has-text('True valves')")
    page.fill('[data-field="valves[1].gain_error"]', "250")
    page.click("#rf-start")
    slot = page.locator('.field-error[data-for="valves[1].gain_error"]')
    expect(slot).to_contain_text("must be in [-90, 200] %, got 250 %")


def test_each_export_downloads_and_parses(page: Any, server: Server) -> None:
    run = server.run({"name": "export me", "payload_kg": 25, "duration_s": 1})
    page.select_option("#unit-pressure", "psi")
    page.select_option("#unit-flow", "gpm")
    page.evaluate("(id) => { location.hash = '#run=' + id; }", run["id"])
    page.reload()
    page.wait_for_function("() => window.pv && window.pv.ready === true")
    expect(page.locator("#rv-status")).to_have_text("done")
    expect(page.locator("#pl-p .u-legend")).to_contain_text("P1 head (psi)")
    expect(page.locator("#rv-cards")).to_contain_text("supply pressure P_s1000 psi")  # 6.895 MPa
    si = server.api.get(f"/api/runs/{run['id']}/series").json()["columns"]

    with page.expect_download() as dl:
        page.click("#rv-csv")
    lines = Path(dl.value.path()).read_text().splitlines()
    header = lines[0].split(",")
    assert "p1_psi" in header and "q1_gpm" in header and "q_deg" in header and "t_s" in header
    first = dict(zip(header, map(float, lines[1].split(",")), strict=True))
    assert math.isclose(first["p1_psi"], si["p1_pa"][0] / PA_PER_PSI, rel_tol=1e-12)
    assert math.isclose(first["q_deg"], math.degrees(si["q_rad"][0]), rel_tol=1e-12)
    assert len(lines) == 1 + len(si["t_s"])

    with page.expect_download() as dl:
        page.click("#rv-mat")
    mat = scipy.io.loadmat(io.BytesIO(Path(dl.value.path()).read_bytes()))
    assert mat["p1_pa"].ravel().tolist() == si["p1_pa"]

    with page.expect_download() as dl:
        page.click("#rv-json")
    cfg = json.loads(Path(dl.value.path()).read_text())
    assert cfg["name"] == "export me"
    assert (
        RunConfig.from_dict({k: v for k, v in cfg.items() if k != "name"}).to_dict()
        == run["config"]
    )

    with page.expect_download() as dl:
        page.locator("#pl-q .plot-png").click()
    assert Path(dl.value.path()).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    page.click('nav.tabs button[data-tab="compare"]')
    page.locator(f'#cmp-list input[value="{run["id"]}"]').check()
    page.click("#cmp-overlay")
    expect(page.locator("#cmp-table tbody tr")).to_have_count(1)
    with page.expect_download() as dl:
        page.click("#cmp-csv")
    rows = Path(dl.value.path()).read_text().splitlines()
    assert rows[0].startswith("run,run_id,max |e| (°)") and run["id"] in rows[1]
    assert "export me" in rows[1]


def test_convergence_at_a_glance(page: Any, server: Server) -> None:
    run = server.run({"payload_kg": 25, "duration_s": 6, "valves": fig3_valve_errors()})
    page.evaluate("(id) => { location.hash = '#run=' + id; }", run["id"])
    page.reload()
    page.wait_for_function("() => window.pv && window.pv.convergence")
    conv = page.evaluate("window.pv.convergence")
    # the run's own true θ (docs/model/rig.md, §True parameters): θ1 from its config, the
    # rest closing the controller's model over the run's last 0.5 s
    truth = run["metrics"]["theta_true"]
    for key in ("theta1", "theta2", "theta3", "theta4", "thetaq"):
        assert truth[key] is not None and conv[f"{key}_hat"]["truth"] == truth[key], key
    # judged only where the truth is a plant constant: θ̂1; the lumped flow errors are shown
    # beside their run-dependent references, never as "% off"
    expect(page.locator('#rv-conv [data-estimate="theta1_hat"]')).to_contain_text("±5 %")
    assert conv["theta1_hat"]["judged"] and not conv["theta3_hat"]["judged"]
    for key in ("theta2_hat", "theta3_hat", "theta4_hat", "thetaq_hat"):
        row = page.locator(f'#rv-conv [data-estimate="{key}"]')
        expect(row).to_contain_text("run-dependent reference")
        expect(row).not_to_contain_text("% off")
    expect(page.locator('#rv-conv [data-estimate="excitation"]')).to_contain_text("10 %")
    # the θ3 and θ_Q plots draw the true values as lines (in L/min, the default unit)
    th3, th4 = plot_data(page, "run.theta3"), plot_data(page, "run.theta4")
    assert th3[-1][0] == pytest.approx(truth["theta3"] * 6.0e4, rel=1e-9)
    assert th4[-1][0] == pytest.approx(truth["thetaq"] * 6.0e4, rel=1e-9)
    assert th4[-2][0] == pytest.approx(truth["theta4"] * 6.0e4, rel=1e-9)
    expect(page.locator("#rv-mode-key")).to_contain_text("high-side regeneration extension")
    # the rules themselves, on made-up samples
    result = page.evaluate(
        """async () => {
          const c = await import('/ui/js/convergence.js');
          const t = Array.from({length: 201}, (_, i) => i * 0.5);          // 100 s
          const settles = t.map((s) => 0.5 + 0.5 * Math.exp(-s));          // → 0.5
          const drifts = t.map((s) => 0.005 * s);                           // creeps up
          return {
            settle: c.settling(t, settles, 0.5, c.band(0.5, 0.28, 1)).settledAt,
            drift: c.drift(t, drifts, -2.2, 2.2),
            calm: c.drift(t, t.map(() => 0.1), -2.2, 2.2).drifting,
          };
        }"""
    )
    assert math.isclose(result["settle"], 3.0)  # 0.5 e^-t ≤ 0.025 from t = ln 20 ≈ 3.0 s
    assert result["drift"]["drifting"] and result["drift"]["seconds"] >= 90
    assert result["calm"] is False


def test_per_valve_estimates_against_each_valves_own_constants(page: Any, server: Server) -> None:
    valves = fig3_valve_errors()
    cfg = {
        "payload_kg": 10,
        "duration_s": 6,
        "valves": valves,
        "adaptation": {"flow_errors": "per_valve"},
    }
    run = server.run(cfg)
    page.evaluate("(id) => { location.hash = '#run=' + id; }", run["id"])
    page.reload()
    page.wait_for_function("() => window.pv && window.pv.convergence && window.pv.convergence.v1")
    conv = page.evaluate("window.pv.convergence")
    learnt = run["metrics"]["valve_learnt_s"]
    for i in range(5):
        got = conv[f"v{i + 1}"]
        assert got["judged"] and got["truth"]["gain_error"] == valves[i]["gain_error"]
        row = page.locator(f'#rv-conv [data-estimate="v{i + 1}"]')
        if learnt[i] == 0.0:
            expect(row).to_contain_text("not excited")
        else:
            expect(row).to_contain_text("gain")
    assert 0.0 in learnt and any(v > 0 for v in learnt)  # both kinds are shown
    expect(page.locator("#pl-vgain")).to_be_visible()
    gains = plot_data(page, "run.vgain")  # t, the five estimates, the five true values
    for i in range(5):
        assert gains[6 + i][-1] == pytest.approx(valves[i]["gain_error"])
        if learnt[i] == 0.0:
            assert all(v == 0.0 for v in gains[1 + i])
        else:
            assert any(v != 0.0 for v in gains[1 + i])


def test_units_apply_to_every_panel(page: Any, server: Server) -> None:
    page.select_option("#unit-angle", "rad")
    page.select_option("#unit-pressure", "MPa")
    expect(page.locator('[data-angle-label="0"]').first).to_have_text("rad")
    page.click("summary:has-text('Trajectory')")
    expect(page.locator('[data-field="trajectory.q_start_rad"]')).to_have_value("-0.3")
    page.click('nav.tabs button[data-tab="flowmaps"]')
    page.wait_for_function("() => window.pv.plots['flowmap.family'] !== undefined")
    expect(page.locator("#fm-plot .u-legend")).to_contain_text("ΔP 0.35 MPa")
    page.click('nav.tabs button[data-tab="batches"]')
    page.fill(".sweep-row .bt-path >> nth=0", "valves[2].gain_error")
    expect(page.locator(".sweep-row .bt-unit").first).to_have_text("%")
    page.select_option("#unit-angle", "deg")
    expect(page.locator('[data-angle-label="0"]').first).to_have_text("°")  # applied
    page.click('nav.tabs button[data-tab="run"]')
    expect(page.locator('[data-field="trajectory.q_start_rad"]')).to_have_value("-17.19")


def test_a_psi_map_shows_its_own_units(page: Any, tmp_path: Path) -> None:
    from tests.server.conftest import psi_gpm_csv

    csv = tmp_path / "vendor-psi.csv"
    csv.write_bytes(psi_gpm_csv())
    page.select_option("#unit-pressure", "psi")
    page.select_option("#unit-flow", "gpm")
    page.click('nav.tabs button[data-tab="flowmaps"]')
    page.set_input_files("#fm-file", str(csv))
    page.click("#fm-upload")
    expect(page.locator("#fm-file-name")).to_contain_text("stored", timeout=15_000)
    expect(page.locator("#fm-info .fm-original")).to_contain_text("command_pct, dp_psi, q_gpm")
    first_dp = float(psi_gpm_csv().decode().splitlines()[2].split(",")[1])
    expect(page.locator("#fm-plot .u-legend")).to_contain_text(f"ΔP {first_dp:.4g} psi")
    assert page.evaluate("window.pv.plots['flowmap.family'].axes[1].label") == "Q (gpm)"
