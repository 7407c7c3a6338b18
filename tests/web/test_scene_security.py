"""The 3D scene against a hostile client: markup injection, foreign origins, viser's own port
and the API token (TestClient and a websocket client speaking viser's wire format).

The injection replayed here: a websocket client sets the scene's run dropdown to a crafted
``<iframe srcdoc=...>`` value and clicks Load. From a foreign origin it is refused before it
sees anything; from the service's own origin the value is refused as not one of the offered
options, and no text it sent reaches a markdown element.
"""

from __future__ import annotations

import html
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import viser
import websockets.exceptions
from fastapi.testclient import TestClient
from hypothesis import given
from hypothesis import strategies as st
from pydantic import SecretStr
from starlette.testclient import WebSocketDenialResponse
from starlette.websockets import WebSocketDisconnect
from websockets.sync.client import connect as ws_connect
from websockets.typing import Subprotocol

from progvalve_server.config import Settings
from progvalve_server.main import create_app
from progvalve_server.viser_scene.controller import DIRECT_REFUSED, KEY_HEADER, MAX_TABS
from progvalve_server.viser_scene.panel import NOT_LISTED, READ_ONLY_NOTE
from progvalve_server.viser_scene.text import MAX_TEXT_CHARS, plain
from tests.web import viser_wire
from tests.web.conftest import wait_tab
from tests.web.test_scene import sent_values
from tests.web.viser_wire import ViewClient

SUBPROTOCOL = f"viser-v{viser.__version__}"
CRAFTED = (
    "<iframe srcdoc=\"<script>fetch('/api/runs',{method:'POST',headers:{authorization:"
    "'Bearer '+parent.localStorage.getItem('pv.token')}})</script>\"></iframe>"
)
TOKEN = "s3cret-token"


def own() -> dict[str, str]:
    """Headers of a page of the service itself (fresh: the test client adds to them)."""
    return {"origin": "http://127.0.0.1:8000", "host": "127.0.0.1:8000"}


def foreign() -> dict[str, str]:
    return {"origin": "http://evil.example", "host": "127.0.0.1:8000"}


# ------------------------------------------------------------------------------ plain text

_UNESCAPE = re.compile(r"\\([!-/:-@\[-`{-~])")


def rendered_text(markdown: str) -> str:
    """What CommonMark shows for a backslash-escaped, entity-encoded text: the text."""
    return html.unescape(_UNESCAPE.sub(r"\1", markdown))


def bare_punctuation(markdown: str) -> list[str]:
    """ASCII punctuation that is neither backslash-escaped nor part of &lt; &gt; &amp;."""
    rest = re.sub(r"&(lt|gt|amp);", "", markdown)
    out, i = [], 0
    while i < len(rest):
        if rest[i] == "\\" and i + 1 < len(rest) and _PUNCT.match(rest[i + 1]):
            i += 2
            continue
        if _PUNCT.match(rest[i]):
            out.append(rest[i])
        i += 1
    return out


_PUNCT = re.compile(r"[!-/:-@\[-`{-~]")


@pytest.mark.parametrize(
    "text",
    [
        CRAFTED,
        "<img src=x onerror=alert(1)>",
        "[click](javascript:alert(1))",
        "![x](http://evil.example/x.png)",
        "**bold** _it_ `code` <b>b</b> &lt;",
        "line\n# heading\n<script>x</script>",
        "\\<iframe>",
    ],
)
def test_outside_text_becomes_markdown_with_no_markup(text: str) -> None:
    md = plain(text)
    assert not re.search(r"[<>]", md)  # no tag can open
    # every other punctuation character is escaped: nothing left to parse but text
    assert bare_punctuation(md) == [], md
    assert rendered_text(md) == " ".join(text.split())


@given(st.text(max_size=200))
def test_plain_shows_exactly_the_text(text: str) -> None:
    md = plain(text)
    assert "<" not in md and ">" not in md and "\n" not in md
    shown = rendered_text(md)
    assert len(shown) <= MAX_TEXT_CHARS
    assert not any(ch in shown for ch in "\x00\x1b\u202e")


# ------------------------------------------------------------------------------ the app


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    settings = Settings(
        data_dir=tmp_path_factory.mktemp("scene-sec"), workers=1, prestart_workers=False
    )
    with TestClient(create_app(settings)) as c:
        yield c


def tab_state(client: TestClient, tab_id: str) -> dict[str, Any]:
    state: dict[str, Any] = client.get(f"/api/scene/tabs/{tab_id}").json()
    return state


def latest_prop(view: ViewClient, uuid: str, prop: str) -> Any:
    """A GUI element's property as the browser last heard it (creation, then updates)."""
    value = None
    for m in view.snapshot():
        if m.get("uuid") != uuid:
            continue
        if m["type"] == "GuiUpdateMessage" and prop in m["updates"]:
            value = m["updates"][prop]
        elif isinstance(m.get("props"), dict) and prop in m["props"]:
            value = m["props"][prop]
    return value


@pytest.mark.slow
@pytest.mark.parametrize("path", ["/viser", "/viser/tab/{tab}"])
@pytest.mark.parametrize(
    "headers",
    [
        {"origin": "http://evil.example", "host": "127.0.0.1:8000"},
        {"origin": "null", "host": "127.0.0.1:8000"},
        {"host": "127.0.0.1:8000"},  # no origin at all
        {"origin": "https://127.0.0.1:8000", "host": "127.0.0.1:8000"},  # another scheme
        {"origin": "http://127.0.0.1:8001", "host": "127.0.0.1:8000"},  # another port
        # a foreign name rebound to 127.0.0.1: origin and host agree, but neither is loopback
        {"origin": "http://evil.example:8000", "host": "evil.example:8000"},
    ],
)
def test_the_injection_from_a_foreign_origin_is_refused_before_it_sees_the_scene(
    client: TestClient, path: str, headers: dict[str, str]
) -> None:
    tab = client.post("/api/scene/tabs").json()["tab_id"]
    before = client.get("/api/scene").json()
    with (
        pytest.raises((WebSocketDisconnect, WebSocketDenialResponse)) as exc,
        client.websocket_connect(
            path.format(tab=tab), subprotocols=[SUBPROTOCOL], headers=dict(headers)
        ) as ws,
    ):
        # the replay: report a camera, set the run dropdown, click Load; none of it arrives
        ws.send_bytes(viser_wire.camera())
        ws.send_bytes(viser_wire.gui_update("any-uuid", value=CRAFTED))
        ws.receive_bytes()
    if isinstance(exc.value, WebSocketDenialResponse):  # a foreign Host: refused first (421)
        assert headers["host"].startswith("evil.example") and exc.value.status_code == 421
    else:
        assert exc.value.code == 1008 and "own pages" in exc.value.reason
    after = client.get("/api/scene").json()
    assert after["connected_tabs"] == before["connected_tabs"]
    assert tab_state(client, tab)["connected"] is False


@pytest.mark.slow
def test_a_crafted_dropdown_value_from_the_own_origin_is_refused_as_text(
    client: TestClient,
) -> None:
    tab = client.post("/api/scene/tabs").json()["tab_id"]
    with client.websocket_connect(
        f"/viser/tab/{tab}", subprotocols=[SUBPROTOCOL], headers=own()
    ) as ws:
        view = ViewClient(ws)
        gui = view.ready()
        view.send(viser_wire.gui_update(gui["run"]["uuid"], value=CRAFTED))
        view.send(viser_wire.gui_update(gui["Load"]["uuid"], value=True))
        view.wait_for(lambda ms: NOT_LISTED in ViewClient.markdown_of(ms))
        view.send(viser_wire.gui_update(gui["speed"]["uuid"], value=CRAFTED))
        view.round_trip()  # the crafted speed has been handled
        state = tab_state(client, tab)
        assert state["run_id"] is None and state["speed"] == 1.0
        for text in view.markdown():
            assert "<" not in text and "iframe" not in text, text
        # the panel's own run options are all the server ever offered
        options = latest_prop(view, gui["run"]["uuid"], "options")
        assert CRAFTED not in options


@pytest.mark.slow
def test_viser_s_own_port_refuses_every_connection_without_the_process_key(
    client: TestClient,
) -> None:
    scene = client.app.state.scene  # type: ignore[attr-defined]
    url = f"ws://127.0.0.1:{scene.port}"
    refused = client.get("/api/scene").json()["refused_direct"]
    cases: list[dict[str, Any]] = [
        {"origin": "http://evil.example"},  # a foreign page that found the port
        {"origin": f"http://127.0.0.1:{scene.port}"},  # viser's own page on that port
        {"additional_headers": {KEY_HEADER: "guessed"}},
    ]
    for kwargs in cases:
        ws = ws_connect(url, subprotocols=[Subprotocol(SUBPROTOCOL)], open_timeout=5, **kwargs)
        try:
            with pytest.raises(websockets.exceptions.ConnectionClosed) as exc:
                ws.recv(timeout=5)  # nothing at all arrives before the close
        finally:
            ws.close()
        assert exc.value.rcvd is not None and exc.value.rcvd.code == 1008, kwargs
        assert exc.value.rcvd.reason == DIRECT_REFUSED
    assert client.get("/api/scene").json()["refused_direct"] == refused + len(cases)
    assert client.get("/api/scene").json()["connected_tabs"] == 0


# ------------------------------------------------------------------------------ token


@pytest.fixture(scope="module")
def token_client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    settings = Settings(
        data_dir=tmp_path_factory.mktemp("scene-token"),
        workers=1,
        prestart_workers=False,
        api_token=SecretStr(TOKEN),
    )
    with TestClient(create_app(settings)) as c:
        yield c


AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.mark.slow
def test_with_a_token_only_a_tab_opened_with_it_controls_its_scene(
    token_client: TestClient,
) -> None:
    c = token_client
    assert c.get("/api/scene").json()["token_required"] is True
    assert c.post("/api/scene/tabs").status_code == 401
    r = c.post("/api/scene/tabs", headers=AUTH)
    assert r.status_code == 201 and r.json()["control"] is True
    granted = r.json()["tab_id"]
    for tab, control in ((granted, True), ("ro-0123456789abcdef", False)):
        with c.websocket_connect(
            f"/viser/tab/{tab}", subprotocols=[SUBPROTOCOL], headers=own()
        ) as ws:
            view = ViewClient(ws)
            gui = view.ready()
            assert tab_state(c, tab)["control"] is control
            view.round_trip()  # everything the scene built for this client has arrived
            for label in ("time (s)", "Play", "Pause", "speed", "loop", "Load"):
                assert latest_prop(view, gui[label]["uuid"], "disabled") is (not control), label
            assert (plain(READ_ONLY_NOTE) in view.markdown()) is (not control)
            # a crafted client ignores "disabled": the server still refuses its changes
            view.send(viser_wire.gui_update(gui["loop"]["uuid"], value=True))
            view.send(viser_wire.gui_update(gui["speed"]["uuid"], value="4×"))
            view.round_trip()  # both changes have been handled
            if control:  # both take effect (their callbacks may still be finishing)
                state = wait_tab(c, tab, lambda s: s["loop"] and s["speed"] == 4.0)
            else:
                state = tab_state(c, tab)
            assert state["loop"] is control and state["speed"] == (4.0 if control else 1.0)
            # the server set neither control back (an echo of one undid the other's change)
            for label in ("loop", "speed"):
                assert sent_values(view.snapshot(), gui[label]["uuid"]) == [], label
        # the REST control of any tab is a POST under /api: it needs the token too
        body = {"playing": False}
        assert c.post(f"/api/scene/tabs/{tab}/playback", json=body).status_code == 401
        ok = c.post(f"/api/scene/tabs/{tab}/playback", json=body, headers=AUTH)
        assert ok.status_code == 200, ok.text


@pytest.mark.slow
def test_a_server_on_a_lan_address_accepts_its_own_name(tmp_path: Path) -> None:
    """The loopback-name rule applies only to a loopback server; origin must still match."""
    settings = Settings(
        data_dir=tmp_path,
        workers=1,
        prestart_workers=False,
        host="0.0.0.0",
        load_default_flowmaps=False,
        allowed_hosts="boom-rig.lan",  # the name its clients use, as a deployment lists it
    )
    lan = {"origin": "http://boom-rig.lan:8000", "host": "boom-rig.lan:8000"}
    with TestClient(create_app(settings)) as c:
        with c.websocket_connect("/viser", subprotocols=[SUBPROTOCOL], headers=dict(lan)) as ws:
            assert len(ws.receive_bytes()) > 16
        with (
            pytest.raises(WebSocketDisconnect) as exc,
            c.websocket_connect("/viser", subprotocols=[SUBPROTOCOL], headers=foreign()),
        ):
            pass
        assert exc.value.code == 1008


@pytest.mark.slow
@pytest.mark.parametrize("tab", ["short", "a" * 65, "abc%2F..%2Fdef", "has.dots.in"])
def test_a_socket_with_a_malformed_tab_id_is_refused(client: TestClient, tab: str) -> None:
    with (
        pytest.raises(WebSocketDisconnect) as exc,
        client.websocket_connect(f"/viser/tab/{tab}", subprotocols=[SUBPROTOCOL], headers=own()),
    ):
        pass
    # refused at the handshake: 1008 from the relay, or 1000 where no route matches at all
    # (an encoded slash is a path separator again)
    assert exc.value.code == (1000 if "%2F" in tab else 1008)
    assert client.get(f"/viser/tab/{tab}/").status_code in (404, 422)


@pytest.mark.slow
def test_registering_tabs_without_end_keeps_a_bounded_number(client: TestClient) -> None:
    scene = client.app.state.scene  # type: ignore[attr-defined]
    first = client.post("/api/scene/tabs").json()["tab_id"]
    for _ in range(MAX_TABS):
        assert client.post("/api/scene/tabs").status_code == 201
    assert client.get("/api/scene").json()["tabs"] == MAX_TABS
    # the longest-idle tab made room (it had no client); the newest are all there
    assert client.get(f"/api/scene/tabs/{first}").status_code == 404
    assert len(scene._tabs) == MAX_TABS
