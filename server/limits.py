"""Limits on what a client may send: the body size (413 in the API's JSON error shape), the
encoding of a JSON body (UTF-8 only), how long the head and the body of a request may take to
arrive, and how long a response may wait for a client that does not read it."""

from __future__ import annotations

import asyncio
import logging
from typing import Any

from starlette.datastructures import Headers
from starlette.exceptions import HTTPException
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

log = logging.getLogger("progvalve.server")


class BodySizeLimit:
    """Refuse request bodies over ``max_body_bytes`` (or, for a path under a prefix of
    ``path_limits``, that prefix's limit) with 413.

    A declared ``Content-Length`` over the limit is refused before the body is read. A body
    without one (``Transfer-Encoding: chunked``) is counted as it arrives: past the limit,
    ``receive`` raises ``HTTPException(413)``, and whatever the app answers then (the form
    parser turns the error into a 400) is replaced by the 413, so the client learns that the
    size was the problem.
    """

    def __init__(
        self, app: ASGIApp, max_body_bytes: int, path_limits: dict[str, int] | None = None
    ) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes
        self.path_limits = dict(path_limits or {})

    def _limit(self, scope: Scope) -> int:
        path = str(scope.get("path", ""))
        for prefix, limit in self.path_limits.items():
            if path == prefix or path.startswith(prefix.rstrip("/") + "/"):
                return limit
        return self.max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self._limit(scope)

        def detail(size: int | str) -> str:
            return f"request body of {size} bytes is over the limit of {limit} bytes"

        declared = Headers(scope=scope).get("content-length")
        if declared is not None and declared.isdigit() and int(declared) > limit:
            response = JSONResponse({"detail": detail(int(declared))}, status_code=413)
            await response(scope, receive, send)
            return
        total = 0
        too_large: str | None = None
        replaced = False

        async def limited() -> Message:
            nonlocal total, too_large
            message = await receive()
            if message["type"] == "http.request":
                total += len(message.get("body", b""))
                if total > limit:
                    too_large = detail(f"more than {total}")
                    raise HTTPException(413, too_large)
            return message

        async def answer(message: Message) -> None:
            nonlocal replaced
            if too_large is None:
                await send(message)
                return
            if message["type"] == "http.response.start":
                replaced = True
                response = JSONResponse({"detail": too_large}, status_code=413)
                await response(scope, receive, send)
            elif not replaced:  # pragma: no cover - the response began before the overflow
                await send(message)

        await self.app(scope, limited, answer)


JSON_BODY_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})
_UTF16_32_BOMS = (b"\xff\xfe", b"\xfe\xff", b"\x00\x00\xfe\xff")


class BodyEncodingError(ValueError):
    """A JSON request body that is not UTF-8."""


def _is_json(content_type: str | None) -> bool:
    """True for a JSON body, or one without a ``Content-Type`` (which FastAPI reads as JSON)."""
    if content_type is None:
        return True
    media = content_type.split(";", 1)[0].strip().lower()
    return media == "application/json" or (
        media.startswith("application/") and media.endswith("+json")
    )


class Utf8JsonBody:
    """Refuse a JSON request body that is not UTF-8 (RFC 8259 §8.1), e.g. UTF-16 or UTF-32.

    Python's JSON decoder guesses UTF-16 and UTF-32 from the bytes and would accept them. A
    UTF-8 JSON text holds no NUL byte (a NUL in a string must be escaped), while the other
    encodings put one beside every ASCII character: the body is scanned for a NUL and for a
    UTF-16/32 byte-order mark as it arrives, and ``receive`` raises
    :class:`BodyEncodingError`, which the API answers with 422 (``body_parse_error``) before
    anything is parsed or stored.
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if (
            scope["type"] != "http"
            or scope["method"] not in JSON_BODY_METHODS
            or not _is_json(Headers(scope=scope).get("content-type"))
        ):
            await self.app(scope, receive, send)
            return
        seen = 0

        async def checked() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                body: bytes = message.get("body", b"")
                if seen == 0 and body.startswith(_UTF16_32_BOMS):
                    raise BodyEncodingError(
                        "the JSON body starts with a UTF-16 or UTF-32 byte-order mark; send it "
                        "as UTF-8"
                    )
                at = body.find(b"\x00")
                if at >= 0:
                    raise BodyEncodingError(
                        f"the JSON body holds a NUL byte at offset {seen + at}: it is not "
                        "UTF-8 (UTF-16 or UTF-32?); send it as UTF-8"
                    )
                seen += len(body)
            return message

        await self.app(scope, checked, send)


def with_deadlines(
    base: type[Any], head_timeout_s: float, body_timeout_s: float, send_timeout_s: float = 60.0
) -> type[Any]:
    """A subclass of one of uvicorn's HTTP protocols that bounds how long a client may take.

    * the head of a request (request line and headers) must be complete within
      ``head_timeout_s`` of the connection opening or of the previous response ending;
    * its body, within ``body_timeout_s`` of the head;
    * its response may wait for the client at most ``send_timeout_s`` in all: the time the
      connection's send buffer is full (the event loop pauses the protocol's writing) is
      added up over the response, and past the limit the connection is aborted, so a client
      that reads nothing, or too little, cannot hold a streamed response (and its
      large-response slot) open.

    Otherwise the connection is closed (a client that trickles bytes cannot hold it open; an
    app waiting for a body, or sending a response, then sees the client gone). A connection
    upgraded to a websocket (the 3D scene's) leaves all three deadlines behind. uvicorn's own
    ``timeout_keep_alive`` still closes a connection that sends nothing after a response.
    """

    class DeadlineProtocol(base):  # type: ignore[misc]
        _head_timer: asyncio.TimerHandle | None = None
        _body_timer: asyncio.TimerHandle | None = None
        _send_timer: asyncio.TimerHandle | None = None
        _seen_cycle: Any = None
        _paused_at: float | None = None
        _waited_s = 0.0

        def connection_made(self, transport: asyncio.Transport) -> None:
            super().connection_made(transport)
            self._arm_head()

        def data_received(self, data: bytes) -> None:
            super().data_received(data)
            if self._upgraded():
                return
            cycle = self.cycle
            if cycle is None or cycle is self._seen_cycle or cycle.response_complete:
                return
            self._seen_cycle = cycle  # a new request's head is complete
            self._cancel("_head_timer")
            if cycle.more_body:
                self._body_timer = self.loop.call_later(body_timeout_s, self._body_expired)

        def on_response_complete(self) -> None:
            super().on_response_complete()
            self._cancel("_body_timer")
            self._cancel("_send_timer")
            self._paused_at, self._waited_s = None, 0.0  # the next response starts afresh
            if not self.transport.is_closing():
                self._arm_head()

        def pause_writing(self) -> None:
            super().pause_writing()
            if self._paused_at is None:
                self._paused_at = self.loop.time()
                left = max(send_timeout_s - self._waited_s, 0.0)
                self._cancel("_send_timer")
                self._send_timer = self.loop.call_later(left, self._send_expired)

        def resume_writing(self) -> None:
            super().resume_writing()
            if self._paused_at is not None:
                self._waited_s += self.loop.time() - self._paused_at
                self._paused_at = None
            self._cancel("_send_timer")

        def connection_lost(self, exc: Exception | None) -> None:
            self._cancel("_head_timer")
            self._cancel("_body_timer")
            self._cancel("_send_timer")
            super().connection_lost(exc)

        def _upgraded(self) -> bool:
            """True once the connection became a websocket: its own protocol runs it now."""
            if self.transport.get_protocol() is self:
                return False
            self._cancel("_head_timer")
            self._cancel("_body_timer")
            self._cancel("_send_timer")
            return True

        def _cancel(self, name: str) -> None:
            timer = getattr(self, name)
            if timer is not None:
                timer.cancel()
                setattr(self, name, None)

        def _arm_head(self) -> None:
            self._cancel("_head_timer")
            self._head_timer = self.loop.call_later(head_timeout_s, self._head_expired)

        def _head_expired(self) -> None:
            self._head_timer = None
            if self._upgraded():
                return
            cycle = self.cycle
            if cycle is None or (cycle is self._seen_cycle and cycle.response_complete):
                log.info("closing a connection whose request head took over %g s", head_timeout_s)
                self.transport.close()

        def _body_expired(self) -> None:
            self._body_timer = None
            if self._upgraded():
                return
            cycle = self._seen_cycle
            if cycle is not None and cycle.more_body and not cycle.response_complete:
                log.info("closing a connection whose request body took over %g s", body_timeout_s)
                self.transport.close()

        def _send_expired(self) -> None:
            self._send_timer = None
            if self._upgraded() or self._paused_at is None:
                return
            log.info(
                "aborting a connection whose client left its response waiting for %g s",
                send_timeout_s,
            )
            self.transport.abort()  # close() would wait for the unread buffer to drain

    DeadlineProtocol.__name__ = f"Deadline{base.__name__}"
    return DeadlineProtocol


def http_protocol(
    head_timeout_s: float, body_timeout_s: float, send_timeout_s: float = 60.0
) -> type[Any]:
    """uvicorn's fastest installed HTTP protocol (httptools, else h11) with the deadlines."""
    try:
        from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

        base: type[Any] = HttpToolsProtocol
    except ImportError:
        from uvicorn.protocols.http.h11_impl import H11Protocol

        base = H11Protocol
    return with_deadlines(base, head_timeout_s, body_timeout_s, send_timeout_s)
