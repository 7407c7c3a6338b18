"""A short-lived cache of the list responses (``GET /api/runs``, ``/api/batches``, ...).

Many dashboards polling the same lists make the server build the same response again and
again: each is a store query and a JSON rendering of up to a thousand records. The cache keeps
the rendered response of each list URL (path and query) for ``ttl_s`` seconds and lets
concurrent requests for the same URL wait for one rendering. Any mutating request (POST, PUT,
PATCH, DELETE) empties it, so a client sees its own writes at once; what the workers change by
themselves (progress, a run ending) shows after at most ``ttl_s``.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterable
from dataclasses import dataclass

from starlette.types import ASGIApp, Message, Receive, Scope, Send

MUTATING_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})
CACHED_PATHS = ("/api/runs", "/api/batches", "/api/flowmaps", "/api/tunings", "/api/calibrations")
"""The list endpoints (their exact paths: single records are read fresh)."""


def now_s() -> float:
    """The cache's clock (monotonic seconds)."""
    return time.monotonic()


MAX_ENTRIES = 256
"""Distinct list URLs kept at once (beyond it the cache starts afresh)."""


@dataclass(frozen=True)
class _Entry:
    stored_at: float
    start: Message
    body: bytes


class ListCache:
    """ASGI middleware caching 200 answers of ``GET`` on ``paths`` for ``ttl_s`` seconds.

    Parameters
    ----------
    app:
        The wrapped application.
    ttl_s:
        How long a rendered list is served again, s; 0 turns the cache off.
    paths:
        Exact request paths whose ``GET`` responses are cached.
    """

    def __init__(self, app: ASGIApp, ttl_s: float, paths: Iterable[str] = CACHED_PATHS) -> None:
        self.app = app
        self.ttl_s = ttl_s
        self.paths = frozenset(paths)
        self._entries: dict[tuple[str, bytes], _Entry] = {}
        self._pending: dict[tuple[str, bytes], asyncio.Future[_Entry | None]] = {}
        self._generation = 0

    def clear(self) -> None:
        """Forget every rendering, and any that started before now."""
        self._generation += 1
        self._entries.clear()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or self.ttl_s <= 0:
            await self.app(scope, receive, send)
            return
        if scope["method"] in MUTATING_METHODS:
            self.clear()
            try:
                await self.app(scope, receive, send)
            finally:
                self.clear()  # also what changed while the write ran
            return
        if scope["method"] != "GET" or scope["path"] not in self.paths:
            await self.app(scope, receive, send)
            return
        key = (str(scope["path"]), bytes(scope.get("query_string", b"")))
        entry = self._entries.get(key)
        if entry is None or now_s() - entry.stored_at > self.ttl_s:
            pending = self._pending.get(key)
            if pending is not None:
                entry = await asyncio.shield(pending)
            else:
                await self._render(key, scope, receive, send)
                return
        if entry is None:  # the rendering this request waited for was not cacheable
            await self.app(scope, receive, send)
            return
        await send(entry.start)
        await send({"type": "http.response.body", "body": entry.body, "more_body": False})

    async def _render(
        self, key: tuple[str, bytes], scope: Scope, receive: Receive, send: Send
    ) -> None:
        future: asyncio.Future[_Entry | None] = asyncio.get_running_loop().create_future()
        self._pending[key] = future
        generation = self._generation
        start: Message | None = None
        chunks: list[bytes] = []
        complete = False

        async def capture(message: Message) -> None:
            nonlocal start, complete
            if message["type"] == "http.response.start":
                start = message
            elif message["type"] == "http.response.body":
                chunks.append(bytes(message.get("body", b"")))
                complete = not message.get("more_body", False)
            await send(message)

        entry: _Entry | None = None
        try:
            await self.app(scope, receive, capture)
            fresh = generation == self._generation  # no write ran meanwhile
            if fresh and start is not None and start["status"] == 200 and complete:
                entry = _Entry(now_s(), start, b"".join(chunks))
                if len(self._entries) >= MAX_ENTRIES:
                    self._entries.clear()
                self._entries[key] = entry
        finally:
            del self._pending[key]
            future.set_result(entry)
