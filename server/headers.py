"""Security headers on every response, and the Content-Security-Policy of each kind of page.

Every response carries ``X-Content-Type-Options: nosniff`` (a browser never guesses a type:
a CSV or a JSON error is not run as a script or shown as HTML), ``X-Frame-Options:
SAMEORIGIN`` and ``Referrer-Policy: same-origin``, and a ``Content-Security-Policy``:

* the dashboard (``/``, the pages under ``/ui/``): :data:`DASHBOARD_CSP`: scripts, styles,
  fetches, event streams and frames from this origin only, no inline script, no ``eval``;
* the 3D scene's pages (``/viser/...``): the policy the viser client needs, built by
  :mod:`progvalve_server.routers.viser_proxy` with the hashes of its inline scripts;
* the API documentation (``/docs``, ``/redoc``): :data:`DOCS_CSP`, for the vendored Swagger
  UI and ReDoc;
* everything else (JSON, CSV, MAT-files, ...): :data:`NONE_CSP`, which loads nothing and may
  not be framed.

Every page may be framed by this origin only (``frame-ancestors 'self'``; the dashboard
frames the 3D scene), so no other site can frame the dashboard (clickjacking).
"""

from __future__ import annotations

from starlette.datastructures import MutableHeaders
from starlette.types import ASGIApp, Message, Receive, Scope, Send

CSP_HEADER = "content-security-policy"
_COMMON = "base-uri 'none'; object-src 'none'; form-action 'self'; frame-ancestors 'self'"
DASHBOARD_CSP = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; "
    "font-src 'self' data:; connect-src 'self'; frame-src 'self'; worker-src 'self' blob:; "
    + _COMMON
)
"""The dashboard: its files, its API and its 3D-scene frame, all from this origin."""
DOCS_CSP = (
    "default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; "
    "img-src 'self' data:; font-src 'self' data:; connect-src 'self'; "
    "worker-src 'self' blob:; " + _COMMON
)
"""Swagger UI and ReDoc: their scripts from this origin; both set styles at run time
(ReDoc writes its own ``<style>`` elements), and ReDoc's search runs in a blob worker."""
NONE_CSP = "default-src 'none'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
"""A response that is not a page: it loads nothing and is framed by nobody."""

STATIC_HEADERS = {
    "x-content-type-options": "nosniff",
    "x-frame-options": "SAMEORIGIN",
    "referrer-policy": "same-origin",
}


class SecurityHeaders:
    """ASGI middleware adding :data:`STATIC_HEADERS` and, unless the route set its own, the
    Content-Security-Policy :data:`NONE_CSP` to every HTTP response."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = MutableHeaders(scope=message)
                for name, value in STATIC_HEADERS.items():
                    headers.setdefault(name, value)
                headers.setdefault(CSP_HEADER, NONE_CSP)
            await send(message)

        await self.app(scope, receive, with_headers)
