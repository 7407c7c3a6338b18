"""The 3D scene over the service's own origin, one scene per browser tab, and its REST control.

* ``GET /viser/tab/<tab>/``: viser's prebuilt client page (one self-contained ``index.html``
  from the installed viser wheel), sent with ``Cache-Control: no-cache`` so that a viser
  upgrade is picked up at once. The dashboard opens it in an iframe under the tab id it got
  from ``POST /api/scene/tabs``. The client derives its websocket URL from the page URL
  without the trailing slash, i.e. ``/viser/tab/<tab>``. ``/viser/`` serves the same page
  for a view of its own (it names no tab).
* ``WS /viser/tab/<tab>`` (and ``WS /viser``): accepted only from a page of this service's
  own origin (``Origin`` equal to the request's host; on a loopback server the host must be
  a loopback name too, which a rebound DNS name is not), then relayed byte for byte to the
  viser server on ``127.0.0.1:<scene port>`` with the tab id and the process's scene key,
  without which viser's port closes the connection. The client's ``viser-v<version>``
  subprotocol is passed through (viser refuses a client of another version with close code
  1002, which is passed back). The relay's cleanup is shielded and time-bounded, so that a
  closing browser or a stopping server never leaves a task or an upstream socket behind.
* ``POST /api/scene/tabs``: a new tab id that may control its scene (it needs the API token
  when one is set, like every POST; with a token set, a view under any other id is
  read-only). ``GET /api/scene/tabs/<tab>``, ``POST .../load`` and ``POST .../playback``:
  which run or measured log that tab shows and its replay clock, and the state of its main
  handles, which tests read. ``GET /api/scene`` says whether the scene is on and how many
  tabs it serves.

viser runs its own thread and event loop and is not an ASGI app, hence the relay (see
``docs/service/dashboard.md``). The scene is off when ``PROGVALVE_SCENE=false``: the pages
and the tab routes then answer 404 (there is no scene to reach), the socket is closed with 1008, and
``GET /api/scene`` reports ``{"enabled": false}``.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import hashlib
import html
import importlib.metadata
import importlib.util
import logging
import math
import re
from functools import cache
from pathlib import Path
from typing import Annotated, Any, Literal, Protocol
from urllib.parse import urlsplit

import websockets
from fastapi import APIRouter, Depends, HTTPException, Request, WebSocket
from fastapi import Path as PathParam
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import RedirectResponse, Response
from pydantic import BaseModel, Field, field_validator
from starlette.datastructures import Headers
from starlette.websockets import WebSocketDisconnect, WebSocketState
from websockets.asyncio.client import ClientConnection, connect
from websockets.typing import Subprotocol

from progvalve_server.error_responses import responses
from progvalve_server.exceptions import InvalidInputError
from progvalve_server.security import is_loopback

router = APIRouter(include_in_schema=False)
api_router = APIRouter(prefix="/scene", tags=["scene"])
log = logging.getLogger("progvalve.server")

CONNECT_TIMEOUT_S = 5.0
"""Longest wait for the viser server to accept the relayed websocket."""
CLEANUP_TIMEOUT_S = 2.0
"""Longest wait for each step of closing a relay."""
SCENE_OFF = "the 3D scene is not running (PROGVALVE_SCENE=false)"
UNSENDABLE_CLOSE_CODES = frozenset({1005, 1006, 1015})
"""Close codes that describe a connection and may not be sent in a close frame."""


def viser_version() -> str:
    """Version of the installed viser (the client's subprotocol must carry exactly this)."""
    return importlib.metadata.version("viser")


@cache
def client_index_html() -> bytes:
    """viser's prebuilt client page, read once (the package is located, not imported)."""
    found = importlib.util.find_spec("viser")
    if found is None or found.origin is None:
        raise RuntimeError("viser is not installed")
    return (Path(found.origin).parent / "client" / "build" / "index.html").read_bytes()


_INLINE_SCRIPT = re.compile(r"<script([^>]*)>(.*?)</script>", re.S)
_PACKED = re.compile(r'data-p="([^"]*)"[^>]*?data-ss="(\d+)"[^>]*?data-cs="(\d+)"')
_BASE88 = (
    "!#$%()*+,-./0123456789:;=?@ABCDEFGHIJKLMNOPQRSTUVWXYZ[\\]^_abcdefghijklmnopqrstuvwxyz{|}~"
)


def _base88(text: str) -> bytes:
    """The bytes of the client page's packed payload (5 characters per 4 bytes, big-endian;
    a last group of r characters gives r - 1 bytes), as its loader decodes them."""
    digits = {c: i for i, c in enumerate(_BASE88)}
    out = bytearray()
    for i in range(0, len(text), 5):
        group = text[i : i + 5]
        v = 0
        for ch in group:
            v = v * 88 + digits[ch]
        out += v.to_bytes(4 if len(group) == 5 else len(group) - 1, "big")
    return bytes(out)


def _csp_hash(text: str) -> str:
    digest = hashlib.sha256(text.encode("utf-8")).digest()
    return f"'sha256-{base64.b64encode(digest).decode()}'"


@cache
def client_csp() -> str:
    """The Content-Security-Policy of viser's client page.

    The page is one inline loader script that inflates (zstd, in WebAssembly) a module script
    and a stylesheet from a data attribute and inserts them inline; its scripts are allowed
    by their SHA-256 (the loader's and the inflated module's, computed here the way the
    loader builds it), WebAssembly by ``'wasm-unsafe-eval'``; the module's WebAssembly
    bindings (emscripten's embind) generate their glue functions with ``Function(...)``, which
    needs ``'unsafe-eval'`` (on this page only; no inline script beyond the two hashed ones
    runs). The client and its component library set styles at run time (``'unsafe-inline'``
    for styles only). It connects to its websocket on this origin. Should the page's layout
    change so that the module cannot be found, inline scripts are allowed, and a warning
    says so.
    """
    page = client_index_html().decode("utf-8")
    scripts = [_csp_hash(body) for _attrs, body in _INLINE_SCRIPT.findall(page) if body]
    try:
        import zstandard  # viser's own dependency

        found = _PACKED.search(page)
        if found is None:
            raise ValueError("no packed module in the client page")
        css_n, js_n = int(found.group(2)), int(found.group(3))
        packed = _base88(html.unescape(found.group(1)))
        unpacked = zstandard.ZstdDecompressor().decompress(packed, max_output_size=css_n + js_n)
        scripts.append(_csp_hash(unpacked[css_n : css_n + js_n].decode("utf-8")))
        script_src = " ".join(["'self'", *scripts, "'unsafe-eval'", "'wasm-unsafe-eval'"])
    except Exception:
        log.warning("the viser client's module was not found; allowing inline scripts")
        script_src = "'self' 'unsafe-inline' 'unsafe-eval' 'wasm-unsafe-eval'"
    return (
        f"default-src 'self'; script-src {script_src}; style-src 'self' 'unsafe-inline'; "
        "img-src 'self' data: blob:; font-src 'self' data:; connect-src 'self' data: blob:; "
        "worker-src 'self' blob:; base-uri 'none'; object-src 'none'; form-action 'self'; "
        "frame-ancestors 'self'"
    )


TAB_ID_PATTERN = r"^[A-Za-z0-9_-]{8,64}$"
"""Tab ids as the scene accepts them (see ``progvalve_server.viser_scene.controller.TAB_ID``)."""
TAB_HEADER = "x-progvalve-tab"
KEY_HEADER = "x-progvalve-scene-key"
"""Headers of the upstream connection (``progvalve_server.viser_scene.controller``)."""
FOREIGN_ORIGIN = "the 3D scene accepts connections only from this service's own pages"
_TAB_ID = re.compile(TAB_ID_PATTERN)


class Tab(Protocol):
    """What the routes need of one tab's scene
    (:class:`progvalve_server.viser_scene.session.TabScene`)."""

    tab_id: str

    @property
    def control(self) -> bool: ...
    def state(self) -> dict[str, Any]: ...
    def load_run(self, run_id: str, *, play: bool = True) -> dict[str, Any]: ...
    def load_measurement(self, measurement_id: str, *, play: bool = True) -> dict[str, Any]: ...
    def set_playback(
        self,
        *,
        playing: bool | None = None,
        speed: float | None = None,
        t_s: float | None = None,
        loop: bool | None = None,
    ) -> dict[str, Any]: ...


class Scene(Protocol):
    """What the routes need of :class:`progvalve_server.viser_scene.SceneController` (no viser
    import)."""

    @property
    def port(self) -> int: ...
    @property
    def proxy_key(self) -> str: ...
    def state(self) -> dict[str, Any]: ...
    def register_tab(self) -> Tab: ...
    def tab(self, tab_id: str) -> Tab: ...


def scene_of(app: Any) -> Scene | None:
    """The app's scene (``app.state.scene``), or None when it is off."""
    scene: Scene | None = getattr(app.state, "scene", None)
    return scene


async def get_scene(request: Request) -> Scene | None:
    return scene_of(request.app)


async def require_scene(request: Request) -> Scene:
    scene = scene_of(request.app)
    if scene is None:
        raise HTTPException(status_code=404, detail=SCENE_OFF)
    return scene


SceneDep = Annotated[Scene, Depends(require_scene)]
OptionalSceneDep = Annotated[Scene | None, Depends(get_scene)]
TabId = Annotated[str, PathParam(pattern=TAB_ID_PATTERN, description="The tab's id.")]


def same_origin(headers: Headers, scheme: str, bound_host: str | None) -> bool:
    """Whether a websocket's ``Origin`` is this service's own origin.

    The origin must be ``http(s)://<Host>`` for the request's own ``Host`` (a page served
    by this service). When the service listens on a loopback address, the host must also be
    a loopback name: a foreign site whose DNS name was rebound to 127.0.0.1 would otherwise
    send a matching pair.
    """
    origin, host = headers.get("origin"), headers.get("host")
    if not origin or not host:
        return False
    parts = urlsplit(origin)
    want = "https" if scheme == "wss" else "http"
    if parts.scheme != want or parts.netloc.lower() != host.lower() or parts.path:
        return False
    hostname = (parts.hostname or "").lower()
    loopback_only = bound_host is not None and is_loopback(bound_host)
    return is_loopback(hostname) or not loopback_only


def _bound_host(app: Any) -> str | None:
    state = getattr(app.state, "progvalve", None)
    settings = getattr(state, "settings", None)
    host = getattr(settings, "host", None)
    return host if isinstance(host, str) else None


# ---------------------------------------------------------------------------- the page


def _page() -> Response:
    return Response(
        content=client_index_html(),
        media_type="text/html; charset=utf-8",
        headers={"Cache-Control": "no-cache", "Content-Security-Policy": client_csp()},
    )


@router.get("/viser")
async def viser_page_redirect() -> RedirectResponse:
    return RedirectResponse("/viser/", status_code=307)


@router.get("/viser/")
async def viser_page(scene: SceneDep) -> Response:
    return _page()


@router.get("/viser/tab/{tab_id}")
async def viser_tab_page_redirect(tab_id: TabId) -> RedirectResponse:
    return RedirectResponse(f"/viser/tab/{tab_id}/", status_code=307)


@router.get("/viser/tab/{tab_id}/")
async def viser_tab_page(tab_id: TabId, scene: SceneDep) -> Response:
    return _page()


# ------------------------------------------------------------------------- the relay


@router.websocket("/viser")
async def viser_socket(ws: WebSocket) -> None:
    await _relay(ws, None)


@router.websocket("/viser/tab/{tab_id}")
async def viser_tab_socket(ws: WebSocket, tab_id: str) -> None:
    await _relay(ws, tab_id)


async def _relay(ws: WebSocket, tab_id: str | None) -> None:
    scene = scene_of(ws.app)
    offered: list[str] = list(ws.scope.get("subprotocols") or [])
    protocol = next((p for p in offered if p.startswith("viser-v")), None)
    if scene is None:
        await ws.close(code=1008, reason=SCENE_OFF)
        return
    if not same_origin(ws.headers, ws.scope.get("scheme", "ws"), _bound_host(ws.app)):
        await ws.close(code=1008, reason=FOREIGN_ORIGIN)
        return
    if protocol is None:
        await ws.close(code=1008, reason="no viser subprotocol")
        return
    if tab_id is not None and (len(tab_id) > 64 or not _TAB_ID.fullmatch(tab_id)):
        await ws.close(code=1008, reason="not a tab id")
        return
    headers = {KEY_HEADER: scene.proxy_key}
    if tab_id is not None:
        headers[TAB_HEADER] = tab_id
    try:
        upstream = await asyncio.wait_for(
            connect(
                f"ws://127.0.0.1:{scene.port}",
                subprotocols=[Subprotocol(protocol)],
                additional_headers=headers,
                compression=None,
                max_size=None,
                open_timeout=CONNECT_TIMEOUT_S,
                ping_interval=None,
            ),
            timeout=CONNECT_TIMEOUT_S,
        )
    except (OSError, TimeoutError, websockets.exceptions.WebSocketException):
        await ws.close(code=1011, reason="the 3D scene does not answer")
        return
    await ws.accept(subprotocol=upstream.subprotocol)
    tasks = [
        asyncio.create_task(_to_browser(upstream, ws)),
        asyncio.create_task(_to_viser(ws, upstream)),
    ]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        await asyncio.shield(asyncio.create_task(_close_relay(tasks, upstream, ws)))


async def _to_browser(upstream: ClientConnection, ws: WebSocket) -> None:
    with contextlib.suppress(websockets.exceptions.ConnectionClosed):
        async for message in upstream:
            if isinstance(message, bytes):
                await ws.send_bytes(message)
            else:
                await ws.send_text(message)


async def _to_viser(ws: WebSocket, upstream: ClientConnection) -> None:
    with contextlib.suppress(WebSocketDisconnect, websockets.exceptions.ConnectionClosed):
        while True:
            message = await ws.receive()
            if message["type"] == "websocket.disconnect":
                return
            data = message.get("bytes")
            if data is None:
                data = message.get("text")
            if data is not None:
                await upstream.send(data)


async def _close_relay(
    tasks: list[asyncio.Task[None]], upstream: ClientConnection, ws: WebSocket
) -> None:
    """Stop both directions, close viser's side, then pass its close code to the browser."""
    for task in tasks:
        task.cancel()
    await asyncio.wait(tasks, timeout=CLEANUP_TIMEOUT_S)
    with contextlib.suppress(Exception):
        await asyncio.wait_for(upstream.close(), timeout=CLEANUP_TIMEOUT_S)
    code = upstream.close_code
    if code is None or code in UNSENDABLE_CLOSE_CODES:
        code = 1000
    if (
        ws.application_state == WebSocketState.CONNECTED
        and ws.client_state == WebSocketState.CONNECTED
    ):
        with contextlib.suppress(Exception):
            await asyncio.wait_for(
                ws.close(code=code, reason=upstream.close_reason or ""),
                timeout=CLEANUP_TIMEOUT_S,
            )


# ------------------------------------------------------------------------- REST control


class SceneNodes(BaseModel):
    """State of the main handles as sent to the tab's browser (world frame, z up, metres)."""

    boom_wxyz: list[float] = Field(description="Boom frame orientation (w, x, y, z).")
    rod_position: list[float] = Field(
        description="Centre of the rod in the cylinder frame; its z grows with x(q)."
    )
    cylinder_wxyz: list[float]
    payload_visible: bool
    payload_position: list[float] = Field(description="Centre of the payload sphere.")
    payload_radius_m: float = Field(description="Radius of the payload sphere (0: hidden).")
    payload_label_position: list[float] = Field(
        description="The payload's label: just below the sphere, at every angle."
    )
    valve_rgb: list[list[int]] = Field(
        description="Colour of valves 1…5 (grey closed, green open)."
    )
    hose_rgb: dict[str, list[int]] = Field(
        description="Colour of the head (P1) and rod (P2) hoses, blue 0 bar … red P_s."
    )


class SceneCamera(BaseModel):
    """The camera the tab's client was told to use, for the canvas size it reported."""

    position: list[float]
    look_at: list[float]
    fov_rad: float = Field(description="Vertical field of view (rad).")
    canvas_px: list[int] = Field(description="Width and height of the 3D canvas (px).")
    panel_minimized: bool = Field(
        description="The control panel started minimized (a canvas too narrow for it)."
    )


class SceneState(BaseModel):
    """Whether the 3D scene is on, and how many browser tabs it serves."""

    enabled: bool
    clients: int = Field(default=0, description="Browsers connected to the scene.")
    tabs: int = Field(default=0, description="Tabs known (connected or registered).")
    connected_tabs: int = 0
    token_required: bool = Field(
        default=False, description="Only tabs registered with the API token control a scene."
    )
    refused_direct: int = Field(
        default=0, description="Connections to viser's own port closed for lacking the key."
    )


class TabState(BaseModel):
    """Which run or measured log one tab's 3D scene shows and its replay clock."""

    tab_id: str
    connected: bool = Field(description="The tab's viser client is connected.")
    control: bool = Field(description="The tab's client may change its scene.")
    source: Literal["run", "measurement"] | None = Field(
        default=None, description="What the tab shows: a run, a measured log, or nothing yet."
    )
    run_id: str | None = None
    measurement_id: str | None = Field(default=None, description="The measured log shown.")
    label: str = ""
    status: str | None = None
    following: bool = Field(
        default=False, description="True while a queued or running run is followed."
    )
    progress: float = 0.0
    playing: bool = False
    speed: float = 1.0
    loop: bool = False
    t_s: float = 0.0
    start_s: float = Field(default=0.0, description="Time of the first sample (s).")
    duration_s: float = Field(default=0.0, description="Time of the last sample (s).")
    samples: int = 0
    payload_kg: float = 0.0
    frames: int = Field(default=0, description="Frames drawn for this tab since it opened.")
    nodes: SceneNodes | None = None
    camera: SceneCamera | None = None


class SceneLoad(BaseModel):
    """One of ``run_id`` and ``measurement_id``."""

    run_id: str | None = Field(
        default=None,
        max_length=200,
        description="A finished run is replayed, a queued or running one followed.",
    )
    measurement_id: str | None = Field(
        default=None, max_length=200, description="Or a stored measured log, replayed."
    )
    play: bool = Field(default=True, description="Start replaying at once.")


class ScenePlayback(BaseModel):
    playing: bool | None = None
    speed: float | None = Field(default=None, gt=0.0, le=16.0, description="Multiple of real time.")
    t_s: float | None = Field(
        default=None, description="Seek to this time (s); clipped to the run."
    )
    loop: bool | None = None

    @field_validator("t_s")
    @classmethod
    def _finite(cls, v: float | None) -> float | None:
        if v is not None and not math.isfinite(v):
            raise ValueError(f"must be finite, got {v!r}")
        return v


@api_router.get("", response_model=SceneState, summary="Whether the 3D scene is on")
async def scene_state(scene: OptionalSceneDep) -> SceneState:
    if scene is None:
        return SceneState(enabled=False)
    return SceneState(**await run_in_threadpool(scene.state))


@api_router.post(
    "/tabs",
    response_model=TabState,
    status_code=201,
    responses=responses(404, 409),
    summary="Open a 3D view for this browser tab (its iframe is /viser/tab/{tab_id}/)",
)
def scene_new_tab(scene: SceneDep) -> TabState:
    return TabState(**scene.register_tab().state())


@api_router.get(
    "/tabs/{tab_id}",
    response_model=TabState,
    responses=responses(404),
    summary="What one tab's 3D scene shows",
)
def scene_tab(tab_id: TabId, scene: SceneDep) -> TabState:
    return TabState(**scene.tab(tab_id).state())


@api_router.post(
    "/tabs/{tab_id}/load",
    response_model=TabState,
    responses=responses(404, 409, 422),
    summary="Show a run or a measured log in one tab's 3D scene (replay a finished run or a "
    "log, follow a running run)",
)
def scene_load(tab_id: TabId, body: SceneLoad, scene: SceneDep) -> TabState:
    if (body.run_id is None) == (body.measurement_id is None):
        raise InvalidInputError(("body", "run_id"), "give run_id or measurement_id, not both")
    tab = scene.tab(tab_id)
    if body.measurement_id is not None:
        return TabState(**tab.load_measurement(body.measurement_id, play=body.play))
    assert body.run_id is not None
    return TabState(**tab.load_run(body.run_id, play=body.play))


@api_router.post(
    "/tabs/{tab_id}/playback",
    response_model=TabState,
    responses=responses(404, 422),
    summary="Play, pause, seek or change the replay speed of one tab's 3D scene",
)
def scene_playback(tab_id: TabId, body: ScenePlayback, scene: SceneDep) -> TabState:
    tab = scene.tab(tab_id)
    return TabState(
        **tab.set_playback(playing=body.playing, speed=body.speed, t_s=body.t_s, loop=body.loop)
    )
