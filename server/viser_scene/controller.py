"""The scene controller: one viser server, one :class:`TabScene` per browser tab, one ticker.

One :class:`SceneController` per service process owns a :class:`viser.ViserServer` bound to
127.0.0.1. Browsers reach it only through the service's same-origin proxy at
``/viser/tab/<id>``, which checks the page's origin and then connects to viser with two
headers: the tab id, and a key that only this process knows. A connection to viser's port
without that key (a page or program that found the port) is closed before viser sends it
anything.

Each connected client is bound to the tab named in its connection: the tab's boom nodes and
GUI are built on that client's own ``client.scene`` and ``client.gui`` (one tab's Load, Play
or seek never moves another tab's boom), and dropped when it disconnects. A tab registered
through :meth:`register_tab` (``POST /api/scene/tabs``, which needs the API token when one is
set) may control its scene; with a token set, any other tab is a read-only view.

A daemon ticker thread at :data:`TICK_HZ` is the only writer of the scene nodes; HTTP routes
(FastAPI's threads) and GUI callbacks (viser's pool) only change a tab's state under its lock.
"""

from __future__ import annotations

import hmac
import logging
import re
import secrets
import threading
import time
from typing import TYPE_CHECKING, Any

import viser

from progvalve import BoomParams
from progvalve_server.exceptions import ConflictError, NotFoundError
from progvalve_server.jobs import JobRunner
from progvalve_server.storage import Repository
from progvalve_server.viser_scene.session import TabScene

if TYPE_CHECKING:
    from viser.infra import WebsockClientConnection

log = logging.getLogger("progvalve.server.scene")

TICK_HZ = 30.0
"""Frame rate of the ticker (pose updates per second)."""
TEXT_HZ = 8.0
"""Rate of the text readouts and labels."""
PLOT_HZ = 4.0
"""Rate of the GUI plots."""
HOUSEKEEPING_S = 5.0
IDLE_TAB_S = 600.0
"""A registered tab with no client for this long is forgotten."""
MAX_TABS = 256
"""Most tabs kept at once (connected or waiting for their client)."""
TAB_HEADER = "x-progvalve-tab"
"""Header of the proxy's upstream connection: the tab id from the page's URL."""
KEY_HEADER = "x-progvalve-scene-key"
"""Header of the proxy's upstream connection: this process's key."""
TAB_ID = re.compile(r"[A-Za-z0-9_-]{8,64}")
"""What a tab id looks like (ids are opaque; registered ones are 128-bit random)."""
ANONYMOUS = "view-"
"""Prefix of the id given to a client that named no tab (``/viser/`` opened on its own)."""
DIRECT_REFUSED = "the 3D scene is reached through the service's /viser proxy"


class SceneController:
    """The per-tab scenes of one service process (thread-safe public methods)."""

    def __init__(
        self,
        server: viser.ViserServer,
        repo: Repository,
        runner: JobRunner,
        params: BoomParams | None = None,
        *,
        token_required: bool = False,
    ) -> None:
        self._server = server
        self._repo = repo
        self._runner = runner
        self._params = params or BoomParams()
        self._token_required = token_required
        self.proxy_key = secrets.token_urlsafe(32)
        """Sent by the proxy on its upstream connection; nothing outside this process has it."""
        self._lock = threading.Lock()
        self._tabs: dict[str, TabScene] = {}
        self._tab_of_client: dict[int, str] = {}
        self._pending: dict[int, str | None] = {}
        """Connections that passed the key check, by client id: the tab they named."""
        self.refused = 0
        """Direct connections closed for lacking the key."""
        self._install_connection_hooks()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="progvalve-scene", daemon=True)
        self._thread.start()

    @classmethod
    def start(
        cls,
        repo: Repository,
        runner: JobRunner,
        *,
        port: int = 0,
        token_required: bool = False,
    ) -> SceneController:
        """Start a viser server on 127.0.0.1 (``port`` 0 = a free port).

        ``token_required`` (the service has an API token): only tabs registered with the
        token may control their scene.
        """
        server = viser.ViserServer(host="127.0.0.1", port=port, label="progvalve", verbose=False)
        try:
            return cls(server, repo, runner, token_required=token_required)
        except BaseException:
            server.stop()
            raise

    @property
    def port(self) -> int:
        """The local port of the viser server (HTTP and websocket)."""
        return self._server.get_port()

    def stop(self) -> None:
        """Stop the ticker, then the viser server (its port is free at once)."""
        self._stop.set()
        self._thread.join(timeout=5.0)
        self._server.stop()

    # ---------------------------------------------------------------- tabs

    def register_tab(self) -> TabScene:
        """A new tab allowed to control its scene, under a fresh unguessable id."""
        with self._lock:
            self._make_room()
            tab = self._new_tab(secrets.token_urlsafe(16), control=True)
        return tab

    def tab(self, tab_id: str) -> TabScene:
        """The tab with this id (registered, or one whose client is connected)."""
        with self._lock:
            tab = self._tabs.get(tab_id)
        if tab is None:
            raise NotFoundError("3D view (tab)", tab_id)
        return tab

    def state(self) -> dict[str, Any]:
        """How many browsers and tabs the scene serves (no tab's id or content)."""
        with self._lock:
            tabs = len(self._tabs)
            connected = len(self._tab_of_client)
        return {
            "enabled": True,
            "clients": len(self._server.get_clients()),
            "tabs": tabs,
            "connected_tabs": connected,
            "token_required": self._token_required,
            "refused_direct": self.refused,
        }

    def _new_tab(self, tab_id: str, *, control: bool) -> TabScene:
        tab = TabScene(tab_id, self._repo, self._runner, self._params, control=control)
        self._tabs[tab_id] = tab
        return tab

    def _make_room(self) -> None:
        """Drop the longest-idle detached tab when full (caller holds the lock)."""
        if len(self._tabs) < MAX_TABS:
            return
        idle = [t for t in self._tabs.values() if t.client_id is None]
        if not idle:
            raise ConflictError(f"{MAX_TABS} 3D views are open; close one first")
        oldest = min(idle, key=lambda t: t.last_seen_s)
        del self._tabs[oldest.tab_id]

    # ---------------------------------------------------------------- viser connections

    def _install_connection_hooks(self) -> None:
        # viser's public on_client_connect fires after the client's first camera message,
        # when the shared state has already been sent; the key is checked earlier, on the
        # websocket layer's own connect hook, before any message leaves. That layer is
        # private API of the pinned viser version (tests/web/test_scene_security.py).
        websock = self._server._websock_server
        live = websock._live_connections

        async def check_key(conn: WebsockClientConnection) -> None:
            ws = live.get(conn.client_id)
            request = None if ws is None else ws.request
            headers = request.headers if request is not None else None
            given = "" if headers is None else headers.get(KEY_HEADER, "")
            if ws is None or not hmac.compare_digest(given.encode(), self.proxy_key.encode()):
                self.refused += 1
                if ws is not None:
                    await ws.close(1008, DIRECT_REFUSED)
                return
            tab_id = headers.get(TAB_HEADER) if headers is not None else None
            with self._lock:
                self._pending[conn.client_id] = (
                    tab_id if tab_id and TAB_ID.fullmatch(tab_id) else None
                )

        async def forget(conn: WebsockClientConnection) -> None:
            with self._lock:
                self._pending.pop(conn.client_id, None)

        websock.on_client_connect(check_key)
        websock.on_client_disconnect(forget)

        @self._server.on_client_connect
        def _(client: viser.ClientHandle) -> None:
            try:
                self._attach(client)
            except Exception:
                log.exception("could not build the 3D view of client %d", client.client_id)

        @self._server.on_client_disconnect
        def _(client: viser.ClientHandle) -> None:
            with self._lock:
                tab_id = self._tab_of_client.pop(client.client_id, None)
                tab = None if tab_id is None else self._tabs.get(tab_id)
                if tab is not None and tab_id is not None and tab_id.startswith(ANONYMOUS):
                    del self._tabs[tab_id]  # nobody can name it again
            if tab is not None:
                tab.detach(client.client_id)

    def _attach(self, client: viser.ClientHandle) -> None:
        with self._lock:
            if client.client_id not in self._pending:
                return  # refused: no key
            tab_id = self._pending.pop(client.client_id) or ANONYMOUS + secrets.token_urlsafe(12)
            tab = self._tabs.get(tab_id)
            if tab is None:  # not registered: it controls its scene only if no token is set
                self._make_room()
                tab = self._new_tab(tab_id, control=not self._token_required)
            previous = tab.client_id
            if previous is not None:  # the same tab's iframe again (a reload): the new one
                self._tab_of_client.pop(previous, None)
            self._tab_of_client[client.client_id] = tab_id
        tab.attach(client)

    # ---------------------------------------------------------------- ticker

    def _loop(self) -> None:
        period = 1.0 / TICK_HZ
        last_text = last_plot = last_housekeeping = 0.0
        failures = 0
        while not self._stop.wait(period):
            now = time.monotonic()
            text = now - last_text >= 1.0 / TEXT_HZ
            plot_due = now - last_plot >= 1.0 / PLOT_HZ
            with self._lock:
                tabs = list(self._tabs.values())
            for tab in tabs:
                try:
                    tab.tick(now, text=text, plot_due=plot_due)
                    failures = 0
                except Exception:  # keep the scene alive; say why, but not 30 times a second
                    failures += 1
                    if failures in (1, 100) or failures % 1000 == 0:
                        log.exception("scene frame failed (%d in a row)", failures)
            if text:
                last_text = now
            if plot_due:
                last_plot = now
            if now - last_housekeeping >= HOUSEKEEPING_S:
                last_housekeeping = now
                self._drop_idle(now)

    def _drop_idle(self, now: float) -> None:
        with self._lock:
            for tab_id, tab in list(self._tabs.items()):
                if tab.client_id is None and now - tab.last_seen_s > IDLE_TAB_S:
                    del self._tabs[tab_id]
