"""The 3D scene without a browser: its geometry and camera framing, its replay clock, the
viser proxy, one scene per tab, the scene API, the dashboard's live stream and its static
files (TestClient, real worker process). A websocket client speaks viser's wire format
(:mod:`tests.web.viser_wire`) where a browser would."""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import re
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import viser
import viser.transforms as vtf
from fastapi.testclient import TestClient
from numpy.testing import assert_allclose
from starlette.websockets import WebSocketDisconnect

from progvalve.boom import BoomParams, kinematics, payload_arm_m
from progvalve_server.config import Settings
from progvalve_server.main import create_app
from progvalve_server.viser_scene import geometry as g
from progvalve_server.viser_scene.panel import NO_RUN
from progvalve_server.viser_scene.session import TabScene
from progvalve_server.viser_scene.text import plain
from progvalve_server.viser_scene.timeline import MAX_REPLAY_HZ, Playback, Timeline
from tests.progvalve.test_measured_log import Q_RAD, T_S, _log, _text
from tests.server.conftest import wait_run
from tests.waiting import eventually, get_json
from tests.web import viser_wire
from tests.web.conftest import wait_tab
from tests.web.viser_wire import ViewClient

REPO = Path(__file__).resolve().parents[2]
P = BoomParams()
QS = np.linspace(P.q_min_rad, P.q_max_rad, 25)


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
    # a measured log that starts at t = 100 s: the clock stays within its samples
    late = Playback(t_s=100.0, start_s=100.0, duration_s=102.0, playing=True, loop=True)
    late.tick(0.0)
    late.tick(2.5)
    assert late.t_s == pytest.approx(100.5)
    late.seek(3.0)
    assert late.t_s == 100.0


# ------------------------------------------------------------------------------ camera


@pytest.mark.parametrize("aspect", [0.6, 1.0, 1.4, 2.2, 3.5])
@pytest.mark.parametrize("fov_deg", [50.0, 75.0])
def test_the_side_view_frames_everything_the_boom_sweeps(aspect: float, fov_deg: float) -> None:
    extent = g.scene_extent(P)
    position, look_at = g.side_view(extent, math.radians(fov_deg), aspect)
    corners = [
        (x, 0.0, z) for x in (extent.x_min, extent.x_max) for z in (extent.z_min, extent.z_max)
    ]
    ndc = [project(c, position, look_at, math.radians(fov_deg), aspect) for c in corners]
    assert max(max(abs(u), abs(v)) for u, v in ndc) == pytest.approx(1.0 / g.FRAME_MARGIN)
    # every pose of the boom between its end stops lies inside that box
    for q in QS:
        tip = g.boom_pose(P, q).tip
        assert extent.x_min <= tip[0] <= extent.x_max and extent.z_min <= tip[2] <= extent.z_max


def project(
    point: tuple[float, float, float],
    position: Any,
    look_at: Any,
    fov_rad: float,
    aspect: float,
) -> tuple[float, float]:
    """Normalised device coordinates (−1…1 across the canvas) of a point seen by a camera
    at ``position`` looking at ``look_at`` with +z up."""
    eye = np.asarray(position, dtype=float)
    forward = np.asarray(look_at, dtype=float) - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    d = np.asarray(point, dtype=float) - eye
    depth = float(d @ forward)
    assert depth > 0.0, "behind the camera"
    t = math.tan(fov_rad / 2.0)
    return float(d @ right) / (depth * t * aspect), float(d @ up) / (depth * t)


def assert_in_view(extent: g.Extent, camera: dict[str, Any], aspect: float) -> None:
    """The four corners of ``extent`` (the whole sweep of the boom) lie inside the canvas
    of the reported ``camera``."""
    for x in (extent.x_min, extent.x_max):
        for z in (extent.z_min, extent.z_max):
            u, v = project(
                (x, 0.0, z), camera["position"], camera["look_at"], camera["fov_rad"], aspect
            )
            assert abs(u) < 1.0 and abs(v) < 1.0, (x, z, u, v)


# ------------------------------------------------------------------------------ the app

SUBPROTOCOL = f"viser-v{viser.__version__}"


def own() -> dict[str, str]:
    """Headers of a page of the service itself (the test client's websocket sends no origin).

    A fresh dict each time: the test client adds its handshake headers to the one it gets.
    """
    return {"origin": "http://127.0.0.1:8000", "host": "127.0.0.1:8000"}


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    """One app with the scene and one worker process for this module."""
    settings = Settings(data_dir=tmp_path_factory.mktemp("scene-store"), workers=1)
    with TestClient(create_app(settings)) as c:
        yield c


@contextlib.contextmanager
def view(client: TestClient, tab_id: str | None, **size: int) -> Iterator[tuple[ViewClient, Any]]:
    """A connected viser client of tab ``tab_id`` (None: ``/viser``), with its panel built."""
    path = "/viser" if tab_id is None else f"/viser/tab/{tab_id}"
    with client.websocket_connect(path, subprotocols=[SUBPROTOCOL], headers=own()) as ws:
        v = ViewClient(ws)
        elements = v.ready(**size)
        yield v, elements


@pytest.fixture(scope="module")
def done_run(client: TestClient) -> dict[str, Any]:
    rid = client.post("/api/runs", json={"duration_s": 3, "payload_kg": 25}).json()["id"]
    run = wait_run(client, rid)
    assert run["status"] == "done"
    return run


def new_tab(client: TestClient) -> str:
    r = client.post("/api/scene/tabs")
    assert r.status_code == 201, r.text
    tab: dict[str, Any] = r.json()
    assert (
        tab["control"] is True
        and not tab["connected"]
        and re.fullmatch(r"[\w-]{22}", tab["tab_id"])
    )
    return str(tab["tab_id"])


@pytest.mark.slow
def test_viser_pages_are_served_same_origin_without_caching(client: TestClient) -> None:
    tab = new_tab(client)
    for path in ("/viser/", f"/viser/tab/{tab}/"):
        r = client.get(path)
        assert r.status_code == 200 and r.headers["cache-control"] == "no-cache"
        assert r.headers["content-type"].startswith("text/html") and b"<html" in r.content[:500]
    r = client.get("/viser", follow_redirects=False)
    assert r.status_code == 307 and r.headers["location"] == "/viser/"
    r = client.get(f"/viser/tab/{tab}", follow_redirects=False)
    assert r.status_code == 307 and r.headers["location"] == f"/viser/tab/{tab}/"
    assert client.get("/viser/tab/x/").status_code == 422  # not a tab id


@pytest.mark.slow
def test_websocket_is_relayed_with_the_viser_subprotocol(client: TestClient) -> None:
    tab = new_tab(client)
    with client.websocket_connect(
        f"/viser/tab/{tab}", subprotocols=[SUBPROTOCOL], headers=own()
    ) as ws:
        accepted: object = ws.accepted_subprotocol  # typed None until the handshake
        assert accepted == SUBPROTOCOL
        frame = ws.receive_bytes()
        assert len(frame) > 16  # a 16-byte header, then the compressed messages


@pytest.mark.slow
def test_a_client_of_another_viser_version_gets_close_code_1002(client: TestClient) -> None:
    with (
        pytest.raises(WebSocketDisconnect) as exc,
        client.websocket_connect("/viser", subprotocols=["viser-v0.0.1"], headers=own()) as ws,
    ):
        while True:
            ws.receive_bytes()
    assert exc.value.code == 1002


@pytest.mark.slow
def test_a_socket_without_the_subprotocol_is_refused(client: TestClient) -> None:
    with (
        pytest.raises(WebSocketDisconnect) as exc,
        client.websocket_connect("/viser", headers=own()),
    ):
        pass
    assert exc.value.code == 1008


@pytest.mark.slow
def test_a_tab_replays_a_run_and_seeks(client: TestClient, done_run: dict[str, Any]) -> None:
    tab = new_tab(client)
    assert client.get("/api/scene/tabs/nosuchtab0").status_code == 404
    with view(client, tab):
        base = f"/api/scene/tabs/{tab}"
        assert client.post(f"{base}/load", json={"run_id": "run-nope"}).status_code == 404
        r = client.post(f"{base}/load", json={"run_id": done_run["id"], "play": False})
        assert r.status_code == 200
        state = r.json()
        assert state["run_id"] == done_run["id"] and not state["following"] and state["connected"]
        assert state["duration_s"] == pytest.approx(3.0) and state["samples"] > 100
        assert state["payload_kg"] == 25.0
        positions = []
        for t in (0.2, 1.2):  # at rest at q_a, then half way up the first move
            drawn = client.get(f"/api/scene/tabs/{tab}").json()["frames"]
            assert client.post(f"{base}/playback", json={"t_s": t}).json()["t_s"] == t
            state = wait_tab(client, tab, lambda s, f=drawn: s["frames"] > f)
            positions.append(state["nodes"]["rod_position"][2])
        assert positions[1] > positions[0] + 0.01  # the boom went up: the rod came out
        assert state["nodes"]["payload_visible"] is True
        played = client.post(f"{base}/playback", json={"playing": True, "speed": 4}).json()
        assert played["playing"] and played["speed"] == 4
        for bad in ({"speed": 0}, {"speed": 100}, {"t_s": "x"}):
            assert client.post(f"{base}/playback", json=bad).status_code == 422, bad


@pytest.mark.slow
def test_the_payload_label_stays_just_below_its_sphere(
    client: TestClient, done_run: dict[str, Any]
) -> None:
    """At every boom angle the label sits straight below the sphere, clear of it."""
    tab = new_tab(client)
    r = g.payload_radius_m(25.0)
    with view(client, tab):
        base = f"/api/scene/tabs/{tab}"
        client.post(f"{base}/load", json={"run_id": done_run["id"], "play": False})
        tips = []
        for t in (0.2, 1.2, 2.0):  # at rest, moving up, up
            drawn = client.get(base).json()["frames"]
            client.post(f"{base}/playback", json={"t_s": t})
            nodes = wait_tab(client, tab, lambda s, f=drawn: s["frames"] > f)["nodes"]
            centre, label = nodes["payload_position"], nodes["payload_label_position"]
            assert nodes["payload_visible"] and nodes["payload_radius_m"] == pytest.approx(r)
            assert label[0] == pytest.approx(centre[0]) and label[1] == pytest.approx(centre[1])
            assert label[2] == pytest.approx(centre[2] - r - g.PAYLOAD_LABEL_GAP_M)
            tips.append(centre)
        assert tips[1][2] > tips[0][2] + 0.01  # the boom moved, and the label went with it


LOG_NAME = '<img src=x onerror="parent.pvPwned=1"> rig *log* [a](javascript:x)'
"""A log name with markup of every kind the scene's markdown could render."""


@pytest.mark.slow
def test_a_tab_replays_a_measured_log_through_the_same_path(client: TestClient) -> None:
    """A stored log (angle, pressures and commands only; no q_d, estimates or mode) loads
    like a run: REST or the panel's picker, the boom at the log's angle, the name as text."""
    up = client.post(
        "/api/measurements",
        files={"file": ("rig.csv", _text(_log()).encode(), "text/csv")},
        data={"name": LOG_NAME},
    )
    assert up.status_code == 201, up.text
    mid = up.json()["id"]
    tab = new_tab(client)
    base = f"/api/scene/tabs/{tab}"
    with view(client, tab) as (v, gui):
        for bad in ({}, {"run_id": "run-x", "measurement_id": mid}):
            r = client.post(f"{base}/load", json=bad)
            assert r.status_code == 422 and "run_id or measurement_id" in r.text, bad
        assert client.post(f"{base}/load", json={"measurement_id": "ms-nope"}).status_code == 404
        r = client.post(f"{base}/load", json={"measurement_id": mid, "play": False})
        assert r.status_code == 200, r.text
        state = r.json()
        assert state["source"] == "measurement" and state["measurement_id"] == mid
        assert state["run_id"] is None and state["following"] is False
        assert state["start_s"] == pytest.approx(T_S[0]) and state["t_s"] == state["start_s"]
        assert state["duration_s"] == pytest.approx(T_S[-1])
        assert state["samples"] == 11  # the 500 Hz log thinned to 200 Hz (every 2nd, and the last)
        assert state["payload_kg"] == 0.0
        rods = []
        for t in (float(T_S[0]), float(T_S[-1])):  # the log's angle goes from -0.3 to 0.5 rad
            drawn = client.get(base).json()["frames"]
            client.post(f"{base}/playback", json={"t_s": t})
            rods.append(wait_tab(client, tab, lambda s, f=drawn: s["frames"] > f)["nodes"])
        assert rods[1]["rod_position"][2] > rods[0]["rod_position"][2] + 0.01
        assert Q_RAD[-1] > Q_RAD[0]
        # the readout leaves out what the log lacks, and the name reaches markdown as text
        v.wait_for(lambda ms: any("P1 = " in m for m in ViewClient.markdown_of(ms)))
        texts = v.markdown()
        readout = [m for m in texts if "P1 = " in m][-1]
        assert "nan" not in readout and "q_d" not in readout and "mode" not in readout
        v.wait_for(lambda ms: any(plain(LOG_NAME) in m for m in ViewClient.markdown_of(ms)))
        for text in v.markdown():
            assert "<img" not in text and "](" not in text, text
        # the panel's picker offers the log beside the runs, and its Load shows it
        client.post(f"{base}/load", json={"run_id": _any_run(client), "play": False})
        v.send(viser_wire.gui_update(gui["Refresh list"]["uuid"], value=True))
        v.wait_for(lambda ms: any(mid in o for o in _options(ms, gui["run"]["uuid"])))
        option = next(o for o in _options(v.snapshot(), gui["run"]["uuid"]) if mid in o)
        assert "measured log" in option
        v.send(viser_wire.gui_update(gui["run"]["uuid"], value=option))
        v.send(viser_wire.gui_update(gui["Load"]["uuid"], value=True))
        state = wait_tab(client, tab, lambda s: s["measurement_id"] == mid)
        assert state["source"] == "measurement" and state["playing"] is True
    # deleting the log leaves the scene showing what it loaded, and a new load says 404
    assert client.delete(f"/api/measurements/{mid}").status_code == 204
    assert client.post(f"{base}/load", json={"measurement_id": mid}).status_code == 404


def _any_run(client: TestClient) -> str:
    runs = client.get("/api/runs").json()
    if runs:
        return str(runs[0]["id"])
    rid = client.post("/api/runs", json={"duration_s": 1.0, "controller": "drc"}).json()["id"]
    wait_run(client, rid)
    return str(rid)


def _options(messages: list[dict[str, Any]], uuid: str) -> list[str]:
    """The options of a dropdown as the browser last heard them."""
    options: list[str] = [NO_RUN]
    for m in messages:
        if m.get("uuid") != uuid:
            continue
        if m["type"] == "GuiUpdateMessage" and "options" in m["updates"]:
            options = list(m["updates"]["options"])
        elif isinstance(m.get("props"), dict) and "options" in m["props"]:
            options = list(m["props"]["options"])
    return options


@pytest.mark.slow
def test_two_tabs_each_keep_their_own_scene(client: TestClient, done_run: dict[str, Any]) -> None:
    a, b = new_tab(client), new_tab(client)
    with view(client, a) as (view_a, gui_a), view(client, b) as (view_b, gui_b):
        assert gui_a["Pause"]["uuid"] != gui_b["Pause"]["uuid"]  # handles of their own
        drawn = {}
        for tab, t in ((a, 1.2), (b, 0.2)):
            before = client.get(f"/api/scene/tabs/{tab}").json()["frames"]
            client.post(
                f"/api/scene/tabs/{tab}/load", json={"run_id": done_run["id"], "play": False}
            )
            # the load draws its own first frame; only a frame after that shows the seek
            drawn[tab] = wait_tab(client, tab, lambda s, n=before: s["frames"] > n)["frames"]
            client.post(f"/api/scene/tabs/{tab}/playback", json={"t_s": t})
        # each tab has drawn a frame since its seek
        sa = wait_tab(client, a, lambda s: s["t_s"] == 1.2 and s["frames"] > drawn[a])
        sb = wait_tab(client, b, lambda s: s["t_s"] == 0.2 and s["frames"] > drawn[b])
        assert sa["nodes"]["rod_position"][2] > sb["nodes"]["rod_position"][2] + 0.01
        # tab A plays from its own Play button (looping: it plays until paused); tab B stays
        # where it was
        client.post(f"/api/scene/tabs/{a}/playback", json={"loop": True})
        view_a.send(viser_wire.gui_update(gui_a["Play"]["uuid"], value=True))
        wait_tab(client, a, lambda s: s["t_s"] > 1.3)
        assert client.get(f"/api/scene/tabs/{b}").json()["t_s"] == 0.2
        # B's client pressing A's Pause (its uuid is no element of B's) pauses nothing
        view_b.send(viser_wire.gui_update(gui_a["Pause"]["uuid"], value=True))
        view_b.round_trip()
        assert client.get(f"/api/scene/tabs/{a}").json()["playing"] is True
        # B's own Pause: only B is affected (it was not playing, and A still is)
        view_b.send(viser_wire.gui_update(gui_b["Pause"]["uuid"], value=True))
        view_b.round_trip()
        assert client.get(f"/api/scene/tabs/{a}").json()["playing"] is True
        assert client.get(f"/api/scene/tabs/{b}").json()["t_s"] == 0.2
        nodes_b = client.get(f"/api/scene/tabs/{b}").json()["nodes"]
        assert nodes_b == sb["nodes"]  # A's replay never moved B's boom
    # the tab notices its viewer's close shortly after
    assert wait_tab(client, a, lambda s: s["connected"] is False)["connected"] is False


@pytest.mark.slow
def test_a_tab_follows_a_running_run_then_shows_its_end(client: TestClient) -> None:
    tab = new_tab(client)
    with view(client, tab):
        rid = client.post("/api/runs", json={"duration_s": 2.0, "controller": "drc"}).json()["id"]
        state = client.post(f"/api/scene/tabs/{tab}/load", json={"run_id": rid}).json()
        assert state["run_id"] == rid
        wait_run(client, rid)
        state = wait_tab(client, tab, lambda s: not s["following"])
        assert state["status"] == "done" and state["t_s"] == pytest.approx(2.0)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("width", "height", "minimized"), [(300, 420, True), (360, 420, False), (1300, 700, False)]
)
def test_the_camera_frames_the_boom_in_the_canvas_the_tab_reports(
    client: TestClient, width: int, height: int, minimized: bool
) -> None:
    """A narrow 3D view starts with its panel minimized (the dashboard's narrowest leaves
    360 px beside the panel: open), and the camera shows the whole sweep of the boom in the
    canvas that is left."""
    tab = new_tab(client)
    with view(client, tab, width_px=width, height_px=height):
        camera = wait_tab(client, tab, lambda s: s["camera"] is not None)["camera"]
        assert camera["canvas_px"] == [width, height]
        assert camera["panel_minimized"] is minimized
        assert_in_view(g.scene_extent(P), camera, width / height)


@pytest.mark.slow
def test_a_view_without_a_tab_id_gets_a_scene_of_its_own(client: TestClient) -> None:
    before = eventually(  # the views of the tests before have gone (their close is handled)
        lambda: get_json(client, "/api/scene"),
        15,
        until=lambda s: s["connected_tabs"] == 0,
        what="no view connected",
    )
    with view(client, None):
        during = client.get("/api/scene").json()
        assert during["connected_tabs"] == 1 and during["tabs"] == before["tabs"] + 1
    eventually(  # forgotten at disconnect
        lambda: get_json(client, "/api/scene"),
        15,
        until=lambda s: s["tabs"] == before["tabs"] and s["connected_tabs"] == 0,
        what="the anonymous view's tab to be forgotten",
    )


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


@pytest.mark.slow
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


@pytest.mark.slow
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


def test_the_dashboard_s_events_are_named_once() -> None:
    """The six ``pv:*`` events are declared in web/js/events.js only; every module emits and
    listens to them through its constants, and each is both emitted and heard."""
    declared = dict(
        re.findall(r'^export const ([A-Z_]+) = "(pv:[a-z-]+)";$', EVENTS_JS.read_text(), re.M)
    )
    assert len(declared) == 6 and len(set(declared.values())) == 6, declared
    emitted: set[str] = set()
    heard: set[str] = set()
    for f in [REPO / "web" / "app.js", *sorted((REPO / "web" / "js").glob("*.js"))]:
        if f == EVENTS_JS:
            continue
        text = f.read_text()
        # no name of its own, no event of its own on the document
        assert '"pv:' not in text and "document.dispatchEvent(" not in text, f
        for fn, name in re.findall(r"\b(emit|on)\(([A-Za-z_]+)", text):
            assert name in declared, (f, fn, name)
            (emitted if fn == "emit" else heard).add(name)
    assert emitted == heard == set(declared)


EVENTS_JS = REPO / "web" / "js" / "events.js"


def test_scene_off(tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path, scene=False, workers=1, prestart_workers=False)
    with TestClient(create_app(settings)) as c:
        assert c.get("/api/scene").json()["enabled"] is False
        assert c.get("/viser/").status_code == 404
        assert c.get("/viser/tab/abcdefgh/").status_code == 404
        for path in ("/api/scene/tabs", "/api/scene/tabs/abcdefgh/load"):
            r = c.post(path, json={"run_id": "x"})
            assert r.status_code == 404 and "PROGVALVE_SCENE" in r.json()["detail"]
        with (
            pytest.raises(WebSocketDisconnect) as exc,
            c.websocket_connect("/viser", subprotocols=[SUBPROTOCOL], headers=own()),
        ):
            pass
        assert exc.value.code == 1008


@pytest.mark.slow
def test_a_tab_opened_again_is_driven_only_by_its_newest_client(
    client: TestClient, done_run: dict[str, Any]
) -> None:
    tab = new_tab(client)
    with view(client, tab) as (old, old_gui), view(client, tab) as (new, new_gui):
        client.post(f"/api/scene/tabs/{tab}/load", json={"run_id": done_run["id"], "play": False})
        old.send(viser_wire.gui_update(old_gui["Play"]["uuid"], value=True))
        old.round_trip()  # the old client's Play has been handled
        assert client.get(f"/api/scene/tabs/{tab}").json()["playing"] is False
        new.send(viser_wire.gui_update(new_gui["Play"]["uuid"], value=True))
        wait_tab(client, tab, lambda s: s["playing"])


@pytest.mark.slow
def test_a_change_sent_while_the_view_is_being_built_takes_effect(
    client: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A client acts on an element as soon as it has it, while the scene is still building the
    rest of its view (on viser's thread pool). Here the build is held after the panel, until
    the client's change has taken effect: the tab knows its client before it builds anything."""
    release = threading.Event()
    clients_seen: list[int | None] = []
    real = TabScene.recent_sources

    def held(tab: TabScene) -> list[tuple[Any, str, str]]:
        clients_seen.append(tab.client_id)
        assert release.wait(60.0), "never released"
        return real(tab)

    monkeypatch.setattr(TabScene, "recent_sources", held)
    tab = new_tab(client)
    try:
        with client.websocket_connect(
            f"/viser/tab/{tab}", subprotocols=[SUBPROTOCOL], headers=own()
        ) as ws:
            v = ViewClient(ws)
            v.send(viser_wire.camera())
            gui = viser_wire.gui_elements(
                v.wait_for(lambda ms: "loop" in viser_wire.gui_elements(ms), what="the panel")
            )
            v.send(viser_wire.gui_update(gui["loop"]["uuid"], value=True))
            state = wait_tab(client, tab, lambda s: s["loop"])  # while the build is held
            assert state["connected"] is False and clients_seen[0] is not None
            release.set()
            assert wait_tab(client, tab, lambda s: s["connected"])["loop"] is True
    finally:
        release.set()


@pytest.mark.slow
def test_changing_one_playback_control_leaves_the_other_as_its_client_set_it(
    client: TestClient,
) -> None:
    """The speed the client has just chosen (in the server's handle, its callback not run yet)
    is not put back when the loop setting changes meanwhile."""
    tab = new_tab(client)
    with view(client, tab) as (v, gui):
        panel = client.app.state.scene.tab(tab)._view.panel  # type: ignore[attr-defined]
        panel.speed.value = "4×"  # as the client's change is held, before its callback runs
        v.wait_for(lambda ms: sent_values(ms, gui["speed"]["uuid"]) == ["4×"], what="4×")
        r = client.post(f"/api/scene/tabs/{tab}/playback", json={"loop": True})
        assert r.status_code == 200 and r.json()["loop"] is True and r.json()["speed"] == 1.0
        v.wait_for(lambda ms: sent_values(ms, gui["loop"]["uuid"]) == [True], what="loop on")
        v.round_trip()
        assert sent_values(v.snapshot(), gui["speed"]["uuid"]) == ["4×"]


def sent_values(messages: list[dict[str, Any]], uuid: str) -> list[Any]:
    """The values the server set on a GUI element after creating it."""
    return [
        m["updates"]["value"]
        for m in messages
        if m["type"] == "GuiUpdateMessage" and m.get("uuid") == uuid and "value" in m["updates"]
    ]
