"""The 3D scene over the service's own origin, and its REST control.

* ``GET /viser/``: viser's prebuilt client page (one self-contained ``index.html`` from the
  installed viser wheel), sent with ``Cache-Control: no-cache`` so that a viser upgrade is
  picked up at once. The client derives its websocket URL from the page URL without the
  trailing slash, i.e. ``/viser``.
* ``WS /viser``: relayed byte for byte to the viser server on ``127.0.0.1:<scene port>``,
  passing the client's ``viser-v<version>`` subprotocol through (viser refuses a client of
  another version with close code 1002, which is passed back). The relay's cleanup is
  shielded and time-bounded, so that a closing browser or a stopping server never leaves a
  task or an upstream socket behind.
* ``GET /api/scene``, ``POST /api/scene/load``, ``POST /api/scene/playback``: which run the
  scene shows and its replay clock (the dashboard's "3D" buttons use them), plus the state of
  the main scene handles, which tests read.

viser runs its own thread and event loop and is not an ASGI app, hence the relay (see
``docs/service/dashboard.md``). The scene is off when ``PROGVALVE_SCENE=false``: the page and the
POST routes then answer 404 (there is no scene to reach), the socket is closed with 1008, and
``GET /api/scene`` reports ``{"enabled": false}``.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib.metadata
import importlib.util
import math
from functools import cache
from pathlib import Path
from typing import Annotated, Any, Protocol

import websockets
from fastapi import APIRouter, Depends, HTTPException, Request, WebSocket
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import RedirectResponse, Response
from pydantic import BaseModel, Field, field_validator
from starlette.websockets import WebSocketDisconnect, WebSocketState
from websockets.asyncio.client import ClientConnection, connect
from websockets.typing import Subprotocol

from server.error_responses import responses

router = APIRouter(include_in_schema=False)
api_router = APIRouter(prefix="/scene", tags=["scene"])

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
    spec = importlib.util.find_spec("viser")
    if spec is None or spec.origin is None:
        raise RuntimeError("viser is not installed")
    return (Path(spec.origin).parent / "client" / "build" / "index.html").read_bytes()


class Scene(Protocol):
    """What the routes need of :class:`server.viser_scene.SceneController` (no viser import)."""

    @property
    def port(self) -> int: ...
    def state(self) -> dict[str, Any]: ...
    def load_run(self, run_id: str, *, play: bool = True) -> dict[str, Any]: ...
    def set_playback(
        self,
        *,
        playing: bool | None = None,
        speed: float | None = None,
        t_s: float | None = None,
        loop: bool | None = None,
    ) -> dict[str, Any]: ...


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


# ---------------------------------------------------------------------------- the page


@router.get("/viser")
async def viser_page_redirect() -> RedirectResponse:
    return RedirectResponse("/viser/", status_code=307)


@router.get("/viser/")
async def viser_page(scene: SceneDep) -> Response:
    return Response(
        content=client_index_html(),
        media_type="text/html; charset=utf-8",
        headers={"Cache-Control": "no-cache"},
    )


# ------------------------------------------------------------------------- the relay


@router.websocket("/viser")
async def viser_socket(ws: WebSocket) -> None:
    scene = scene_of(ws.app)
    offered: list[str] = list(ws.scope.get("subprotocols") or [])
    protocol = next((p for p in offered if p.startswith("viser-v")), None)
    if scene is None or protocol is None:
        await ws.close(code=1008, reason=SCENE_OFF if scene is None else "no viser subprotocol")
        return
    try:
        upstream = await asyncio.wait_for(
            connect(
                f"ws://127.0.0.1:{scene.port}",
                subprotocols=[Subprotocol(protocol)],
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
    """State of the main handles as sent to the browsers (world frame, z up, metres)."""

    boom_wxyz: list[float] = Field(description="Boom frame orientation (w, x, y, z).")
    rod_position: list[float] = Field(
        description="Centre of the rod in the cylinder frame; its z grows with x(q)."
    )
    cylinder_wxyz: list[float]
    payload_visible: bool
    valve_rgb: list[list[int]] = Field(
        description="Colour of valves 1…5 (grey closed, green open)."
    )
    hose_rgb: dict[str, list[int]] = Field(
        description="Colour of the head (P1) and rod (P2) hoses, blue 0 bar … red P_s."
    )


class SceneState(BaseModel):
    """Which run the 3D scene shows and its replay clock."""

    enabled: bool
    port: int | None = Field(
        default=None, description="Local port of the viser server (127.0.0.1)."
    )
    run_id: str | None = None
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
    duration_s: float = 0.0
    samples: int = 0
    payload_kg: float = 0.0
    frames: int = Field(default=0, description="Frames drawn since start.")
    clients: int = Field(default=0, description="Browsers connected to the scene.")
    nodes: SceneNodes | None = None


class SceneLoad(BaseModel):
    run_id: str = Field(description="A finished run is replayed, a queued or running one followed.")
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


@api_router.get("", response_model=SceneState, summary="What the 3D scene shows")
async def scene_state(scene: OptionalSceneDep) -> SceneState:
    if scene is None:
        return SceneState(enabled=False)
    return SceneState(**await run_in_threadpool(scene.state))


@api_router.post(
    "/load",
    response_model=SceneState,
    responses=responses(404, 409),
    summary="Show a run in the 3D scene (replay a finished one, follow a running one)",
)
def scene_load(body: SceneLoad, scene: SceneDep) -> SceneState:
    return SceneState(**scene.load_run(body.run_id, play=body.play))


@api_router.post(
    "/playback",
    response_model=SceneState,
    responses=responses(404, 422),
    summary="Play, pause, seek or change the replay speed",
)
def scene_playback(body: ScenePlayback, scene: SceneDep) -> SceneState:
    return SceneState(
        **scene.set_playback(playing=body.playing, speed=body.speed, t_s=body.t_s, loop=body.loop)
    )
