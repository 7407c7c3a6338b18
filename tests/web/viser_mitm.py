"""A man in the middle of one viser page's websocket, for the browser tests.

It serves the service's ``/viser/tab/<id>/`` page on a port of its own and relays the page's
websocket to the service as that page would (same path, the service's own origin), letting
a test rewrite what the browser sends (:attr:`ViserMitm.on_client`) and add frames of its
own towards the browser (:meth:`ViserMitm.inject`), as a crafted client could. Runs on its
own event loop in a daemon thread; :meth:`close` stops it.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections.abc import Callable
from typing import Any

import httpx
import msgspec
import viser
from websockets.asyncio.client import connect
from websockets.asyncio.server import ServerConnection, serve
from websockets.datastructures import Headers
from websockets.http11 import Request, Response
from websockets.typing import Subprotocol

from tests.web import viser_wire

SUBPROTOCOL = Subprotocol(f"viser-v{viser.__version__}")


class ViserMitm:
    def __init__(self, service_url: str) -> None:
        self.service_url = service_url
        self.on_client: Callable[[dict[str, Any]], list[bytes]] = lambda m: []
        """Called with each decoded client message; the messages it returns go first."""
        self.elements: dict[str, str] = {}
        """uuid of each GUI element the service created, by label."""
        self.markdown: list[str] = []
        """uuids of the markdown elements, in the order they were created."""
        self._loop = asyncio.new_event_loop()
        self._to_browser: asyncio.Queue[bytes] | None = None
        self._stop: asyncio.Event | None = None
        ready = threading.Event()
        self.port = 0
        self._thread = threading.Thread(target=self._run, args=(ready,), daemon=True)
        self._thread.start()
        assert ready.wait(10.0)

    def _run(self, ready: threading.Event) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._serve(ready))
        finally:
            self._loop.run_until_complete(self._loop.shutdown_asyncgens())
            self._loop.close()

    async def _serve(self, ready: threading.Event) -> None:
        self._stop = asyncio.Event()
        self._to_browser = asyncio.Queue()
        async with serve(
            self._relay,
            "127.0.0.1",
            0,
            process_request=self._page,
            subprotocols=[SUBPROTOCOL],
            max_size=None,
            compression=None,
        ) as server:
            self.port = server.sockets[0].getsockname()[1]
            ready.set()
            await self._stop.wait()

    async def _page(self, connection: ServerConnection, request: Request) -> Response | None:
        if request.headers.get("Upgrade", "").lower() == "websocket":
            return None
        async with httpx.AsyncClient() as c:
            r = await c.get(self.service_url + request.path)
        headers = Headers([("Content-Type", r.headers.get("content-type", "text/html"))])
        return Response(r.status_code, r.reason_phrase, headers, r.content)

    async def _relay(self, browser: ServerConnection) -> None:
        assert browser.request is not None and self._to_browser is not None
        ws_url = self.service_url.replace("http://", "ws://") + browser.request.path
        async with connect(
            ws_url,
            subprotocols=[SUBPROTOCOL],
            origin=self.service_url,  # type: ignore[arg-type]
            max_size=None,
            compression=None,
        ) as service:
            queue = self._to_browser

            async def down() -> None:
                async for frame in service:
                    assert isinstance(frame, bytes)
                    self._note(frame)
                    await browser.send(frame)

            async def injected() -> None:
                while True:
                    await browser.send(await queue.get())

            async def up() -> None:
                async for message in browser:
                    assert isinstance(message, bytes)
                    for extra in self.on_client(msgspec.msgpack.decode(message)):
                        await service.send(extra)
                    await service.send(message)

            tasks = [asyncio.create_task(c()) for c in (down, injected, up)]
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            for t in tasks:
                t.cancel()
            with contextlib.suppress(BaseException):
                await asyncio.gather(*tasks)

    def _note(self, frame: bytes) -> None:
        for m in viser_wire.decode_frame(frame):
            props = m.get("props")
            if m["type"] == "GuiMarkdownMessage":
                self.markdown.append(str(m["uuid"]))
            elif isinstance(props, dict) and "label" in props:
                self.elements[str(props["label"])] = str(m["uuid"])

    def inject(self, frame: bytes) -> None:
        """Send a frame to the browser as if the service had sent it."""
        assert self._to_browser is not None
        self._loop.call_soon_threadsafe(self._to_browser.put_nowait, frame)

    def close(self) -> None:
        if self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout=10.0)
