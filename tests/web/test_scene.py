"""The 3D scene without a browser: its geometry, its replay clock, the viser proxy, the scene
API, the dashboard's live stream and its static files (TestClient, real worker process)."""

from __future__ import annotations

import itertools
import json
import math
import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import viser
import viser.transforms as vtf
from fastapi.testclient import TestClient
from numpy.testing import assert_allclose
from pydantic import SecretStr
from starlette.websockets import WebSocketDisconnect

from progvalve.boom import BoomParams, kinematics, payload_arm_m
from server.config import Settings
from server.exceptions import InvalidInputError
from server.main import create_app
from server.viser_scene import geometry as g
from server.viser_scene.timeline import MAX_REPLAY_HZ, Playback, Timeline

REPO = Path(__file__).resolve().parents[2]
P = BoomParams()
QS = np.linspace(P.q_min_rad, P.q_max_rad, 25)
SUBPROTOCOL = f"viser-v{viser.__version__}"
FINISHED = ("done", "failed", "cancelled")


# ------------------------------------------------------------------------------ geometry


@pytest.mark.parametrize("q", QS)
def test_pin_to_pin_length_is_the_kinematic_x(q: float) -> None:
    pose = g.boom_pose(P, q)
    assert math.dist(pose.base, pose.pin) == pytest.approx(kinematics(P, q).x_m, rel=1e-12)
    assert math.dist((0.0, 0.0, 0.0), pose.base) == pytest.approx(P.a_m)
    assert math.dist((0.0, 0.0, 0.0), pose.pin) == pytest.approx(P.b_m)
    # the cylinder frame's +z runs from the base pin to the rod pin
    axis = vtf.SO3(np.asarray(pose.cylinder_wxyz)).apply(np.array([0.0, 0.0, 1.0]))
    assert_allclose(axis, (np.asarray(pose.pin) - pose.base) / pose.x_m, atol=1e-12)
    # the boom frame's +x is the boom line at angle q; the payload hangs where l_g says
    boom_x = vtf.SO3(np.asarray(pose.boom_wxyz)).apply(np.array([1.0, 0.0, 0.0]))
    assert_allclose(boom_x, [math.cos(q), 0.0, math.sin(q)], atol=1e-12)
    assert pose.tip[0] == pytest.approx(payload_arm_m(P, q), rel=1e-12)


def test_rod_extends_over_the_stroke_between_the_end_stops() -> None:
    poses = [g.boom_pose(P, q) for q in QS]
    offsets = [p.rod_offset_m for p in poses]
    assert all(b > a for a, b in itertools.pairwise(offsets))
    assert poses[0].s_m == pytest.approx(0.0, abs=1e-9)
    assert poses[-1].s_m == pytest.approx(P.stroke_m, abs=1e-9)
    assert offsets[-1] - offsets[0] == pytest.approx(P.stroke_m, rel=1e-9)
    # the rod stays inside the barrel: its inner end never leaves it
    for p in poses:
        assert 0.0 < p.rod_offset_m - g.ROD_LENGTH_M / 2.0 < g.BARREL_LENGTH_M
    # outside the joint range the pose is that of the end stop
    assert g.boom_pose(P, P.q_max_rad + 1.0).x_m == pytest.approx(poses[-1].x_m)


def test_payload_sphere_and_colour_scales() -> None:
    assert g.payload_radius_m(0.0) == 0.0
    r = g.payload_radius_m(25.0)
    assert 4.0 / 3.0 * math.pi * r**3 * g.STEEL_KG_M3 == pytest.approx(25.0)
    assert g.opening_rgb(0.0) == g.CLOSED_RGB and g.opening_rgb(100.0) == g.OPEN_RGB
    assert g.opening_rgb(math.nan) == g.CLOSED_RGB
    ps = P.p_supply_pa
    assert g.pressure_rgb(0.0, ps) == g.LOW_P_RGB
    assert g.pressure_rgb(ps / 2.0, ps) == g.MID_P_RGB
    assert g.pressure_rgb(ps, ps) == g.HIGH_P_RGB
    assert g.pressure_rgb(3.0 * ps, ps) == g.HIGH_P_RGB


# ------------------------------------------------------------------------------ timeline


def test_timeline_interpolates_and_steps_the_mode() -> None:
    tl = Timeline()
    assert tl.sample(1.0) == {}
    assert tl.append({"t_s": 0.0, "q_rad": 0.0, "mode": 1.0})
    assert tl.append({"t_s": 1.0, "q_rad": 1.0, "mode": 4.0})
    assert not tl.append({"t_s": 1.0, "q_rad": 5.0})  # not later: ignored
    v = tl.sample(0.25)
    assert v["q_rad"] == pytest.approx(0.25) and v["mode"] == 1.0
    assert math.isnan(v["p1_pa"])  # not in the rows
    assert tl.sample(7.0)["q_rad"] == 1.0 and tl.sample(-1.0)["t_s"] == 0.0
    assert tl.duration_s == 1.0


def test_stored_series_are_thinned_for_replay() -> None:
    t = np.arange(12001) * 1e-3
    tl = Timeline.from_series({"t_s": t, "q_rad": np.sin(t)})
    a = tl.arrays()
    assert a["t_s"][-1] == pytest.approx(12.0)
    assert np.diff(a["t_s"]).min() >= 1.0 / MAX_REPLAY_HZ - 1e-9
    assert len(tl.thinned(600)["t_s"]) == 600


def test_playback_clock() -> None:
    clock = Playback(duration_s=2.0, playing=True, speed=2.0)
    assert not clock.tick(10.0)  # the first tick only starts the clock
    assert clock.tick(10.25) and clock.t_s == pytest.approx(0.5)
    clock.tick(20.0)
    assert clock.t_s == 2.0 and not clock.playing  # stops at the end
    loop = Playback(duration_s=2.0, playing=True, loop=True)
    loop.tick(0.0)
    loop.tick(2.5)
    assert loop.t_s == pytest.approx(0.5) and loop.playing


# ------------------------------------------------------------------------------ the app


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    """One app with the scene and one worker process for this module."""
    settings = Settings(data_dir=tmp_path_factory.mktemp("scene-store"), workers=1)
    with TestClient(create_app(settings)) as c:
        yield c


def wait_run(client: TestClient, run_id: str, timeout_s: float = 60.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        run: dict[str, Any] = client.get(f"/api/runs/{run_id}").json()
        if run["status"] in FINISHED:
            return run
        assert time.monotonic() < deadline, run
        time.sleep(0.05)


@pytest.fixture(scope="module")
def done_run(client: TestClient) -> dict[str, Any]:
    rid = client.post("/api/runs", json={"duration_s": 3, "payload_kg": 25}).json()["id"]
    run = wait_run(client, rid)
    assert run["status"] == "done"
    return run


def test_viser_page_is_served_same_origin_without_caching(client: TestClient) -> None:
    r = client.get("/viser/")
    assert r.status_code == 200 and r.headers["cache-control"] == "no-cache"
    assert r.headers["content-type"].startswith("text/html") and b"<html" in r.content[:500]
    r = client.get("/viser", follow_redirects=False)
    assert r.status_code == 307 and r.headers["location"] == "/viser/"


def test_websocket_is_relayed_with_the_viser_subprotocol(client: TestClient) -> None:
    with client.websocket_connect("/viser", subprotocols=[SUBPROTOCOL]) as ws:
        accepted: object = ws.accepted_subprotocol  # typed None until the handshake
        assert accepted == SUBPROTOCOL
        frame = ws.receive_bytes()
        assert len(frame) > 16  # a 16-byte header, then the compressed messages


def test_a_client_of_another_viser_version_gets_close_code_1002(client: TestClient) -> None:
    with (
        pytest.raises(WebSocketDisconnect) as exc,
        client.websocket_connect("/viser", subprotocols=["viser-v0.0.1"]) as ws,
    ):
        while True:
            ws.receive_bytes()
    assert exc.value.code == 1002


def test_a_socket_without_the_subprotocol_is_refused(client: TestClient) -> None:
    with pytest.raises(WebSocketDisconnect) as exc, client.websocket_connect("/viser"):
        pass
    assert exc.value.code == 1008


def test_scene_replays_a_run_and_seeks(client: TestClient, done_run: dict[str, Any]) -> None:
    assert client.post("/api/scene/load", json={"run_id": "run-nope"}).status_code == 404
    r = client.post("/api/scene/load", json={"run_id": done_run["id"], "play": False})
    assert r.status_code == 200
    state = r.json()
    assert state["run_id"] == done_run["id"] and not state["following"]
    assert state["duration_s"] == pytest.approx(3.0) and state["samples"] > 100
    assert state["payload_kg"] == 25.0
    positions = []
    for t in (0.2, 1.2):  # at rest at q_a, then half way up the first move
        assert client.post("/api/scene/playback", json={"t_s": t}).json()["t_s"] == t
        time.sleep(0.15)  # the ticker draws the frame
        positions.append(client.get("/api/scene").json()["nodes"]["rod_position"][2])
    assert positions[1] > positions[0] + 0.01  # the boom went up: the rod came out
    state = client.get("/api/scene").json()
    assert state["nodes"]["payload_visible"] is True
    played = client.post("/api/scene/playback", json={"playing": True, "speed": 4}).json()
    assert played["playing"] and played["speed"] == 4
    for bad in ({"speed": 0}, {"speed": 100}, {"t_s": "x"}):
        assert client.post("/api/scene/playback", json=bad).status_code == 422, bad


def test_scene_gui_starts_runs_through_the_service_layer(client: TestClient) -> None:
    scene = client.app.state.scene  # type: ignore[attr-defined]
    with pytest.raises(InvalidInputError, match="payload_kg"):
        scene.start_run({"payload_kg": 99})
    rid = scene.start_run({"duration_s": 1.0, "payload_kg": 10.0, "controller": "drc"})
    run = client.get(f"/api/runs/{rid}").json()
    assert run["controller"] == "drc" and run["payload_kg"] == 10.0
    wait_run(client, rid)
    deadline = time.monotonic() + 10.0
    while (state := client.get("/api/scene").json())["following"]:
        assert time.monotonic() < deadline, state
        time.sleep(0.05)
    assert state["run_id"] == rid and state["status"] == "done"
    assert state["t_s"] == pytest.approx(1.0)  # shows the end of the finished run


def _events(client: TestClient, path: str) -> list[tuple[str, dict[str, Any]]]:
    events: list[tuple[str, dict[str, Any]]] = []
    kind = ""
    with client.stream("GET", path) as r:
        assert r.status_code == 200
        for line in r.iter_lines():
            if line.startswith("event:"):
                kind = line.split(":", 1)[1].strip()
            elif line.startswith("data:"):
                events.append((kind, json.loads(line.split(":", 1)[1])))
    return events


def test_live_stream_carries_every_series(client: TestClient) -> None:
    assert client.get("/api/runs/run-nope/live").status_code == 404
    rid = client.post("/api/runs", json={"duration_s": 3}).json()["id"]
    events = _events(client, f"/api/runs/{rid}/live")
    kinds = [k for k, _ in events]
    assert kinds[0] == "status" and kinds[-1] == "end" and kinds.count("end") == 1
    rows = [d["row"] for k, d in events if k == "progress" and d["row"] is not None]
    assert rows, kinds
    for name in ("t_s", "q_rad", "p1_pa", "p2_pa", "u1_pct", "u5_pct", "mode", "theta3_hat"):
        assert name in rows[-1], name
    t = [r["t_s"] for r in rows]
    assert t == sorted(t)
    assert events[-1][1]["metrics"]["energy_j"] > 0
    # a finished run: status, its final values and end at once
    again = _events(client, f"/api/runs/{rid}/live")
    assert [k for k, _ in again] == ["status", "progress", "end"]
    assert again[1][1]["t_s"] == rows[-1]["t_s"]


def test_dashboard_files_are_local_and_not_cached(client: TestClient) -> None:
    r = client.get("/")
    assert r.status_code == 200 and r.headers["cache-control"] == "no-cache"
    assert "<title>progvalve" in r.text
    for path in ("/ui/app.js", "/ui/style.css", "/ui/vendor/uplot/uPlot.iife.min.js"):
        r = client.get(path)
        assert r.status_code == 200 and r.headers["cache-control"] == "no-cache", path
    assert client.get("/ui/../pyproject.toml").status_code == 404
    # nothing in the dashboard points at another host
    external = re.compile(r"""(?:src|href)\s*=\s*["'](?:https?:)?//|import\s[^;]*["']https?:""")
    for f in (REPO / "web").rglob("*"):
        if f.suffix in {".html", ".js", ".css"} and "vendor" not in f.parts:
            assert not external.search(f.read_text()), f


def test_scene_off(tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path, scene=False, workers=1, prestart_workers=False)
    with TestClient(create_app(settings)) as c:
        assert c.get("/api/scene").json()["enabled"] is False
        assert c.get("/viser/").status_code == 404
        r = c.post("/api/scene/load", json={"run_id": "x"})
        assert r.status_code == 404 and "PROGVALVE_SCENE" in r.json()["detail"]
        with (
            pytest.raises(WebSocketDisconnect) as exc,
            c.websocket_connect("/viser", subprotocols=[SUBPROTOCOL]),
        ):
            pass
        assert exc.value.code == 1008


def test_with_an_api_token_the_scene_gui_starts_no_runs(tmp_path: Path) -> None:
    settings = Settings(
        data_dir=tmp_path, workers=1, prestart_workers=False, api_token=SecretStr("s3cret")
    )
    with TestClient(create_app(settings)) as c:
        scene = c.app.state.scene  # type: ignore[attr-defined]
        assert scene._panel.start.disabled is True
        with pytest.raises(PermissionError, match="API token"):
            scene.start_run({"duration_s": 1.0})
        assert c.get("/api/runs").json() == []
        # the REST control of the scene is a mutating /api request: it needs the token too
        assert c.post("/api/scene/playback", json={"playing": False}).status_code == 401
        ok = c.post(
            "/api/scene/playback",
            json={"playing": False},
            headers={"Authorization": "Bearer s3cret"},
        )
        assert ok.status_code == 200
