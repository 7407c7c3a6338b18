"""Request body size limit answering with the API's JSON error shape (413, ``{"detail"}``)."""

from __future__ import annotations

from starlette.datastructures import Headers
from starlette.exceptions import HTTPException
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send


class BodySizeLimit:
    """Refuse request bodies over ``max_body_bytes`` with 413.

    A declared ``Content-Length`` over the limit is refused before the body is read. A body
    without one (``Transfer-Encoding: chunked``) is counted as it arrives: past the limit,
    ``receive`` raises ``HTTPException(413)``, and whatever the app answers then (the form
    parser turns the error into a 400) is replaced by the 413, so the client learns that the
    size was the problem.
    """

    def __init__(self, app: ASGIApp, max_body_bytes: int) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes

    def _detail(self, size: int | str) -> str:
        return f"request body of {size} bytes is over the limit of {self.max_body_bytes} bytes"

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = Headers(scope=scope).get("content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_body_bytes:
            response = JSONResponse({"detail": self._detail(int(declared))}, status_code=413)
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
                if total > self.max_body_bytes:
                    too_large = self._detail(f"more than {total}")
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
