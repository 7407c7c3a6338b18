"""Access control and untrusted names: the optional API token, and safe labels and file names.

* :class:`ApiTokenAuth` — when ``PROGVALVE_API_TOKEN`` is set, every mutating request under
  ``/api`` (POST, PUT, PATCH, DELETE) must carry ``Authorization: Bearer <token>``; the token is
  compared in constant time (:func:`hmac.compare_digest`). Anything else gets 401 with
  ``WWW-Authenticate: Bearer`` and the API's JSON error shape. Reads (GET, HEAD) and CORS
  preflights (OPTIONS) stay open, so the dashboard can show data before it asks for the token;
  ``GET /api/health`` says whether one is required (``"auth": true``).
* :class:`HostGuard` — every request, websockets included, must name this server in its
  ``Host`` header: a loopback name (``localhost``, ``127.0.0.1``, ``[::1]``), the address it
  is bound to, or one of ``PROGVALVE_ALLOWED_HOSTS``. Anything else gets 421 with the API's
  JSON error shape, before any route runs. This is what stops DNS rebinding: a page of
  ``evil.example`` whose name was made to resolve to 127.0.0.1 reaches the service with
  ``Host: evil.example`` (and a matching ``Origin``, which the cross-site guard alone would
  let through).
* :class:`CrossSiteGuard` — a mutating request under ``/api`` that a browser sends for another
  site is refused with 403, whether or not a token is set. A browser marks every request with
  ``Sec-Fetch-Site`` (only ``same-origin`` and ``none``, a typed URL, pass) and a cross-origin
  POST with ``Origin`` (it must be the server's own ``scheme://host[:port]`` or one of the CORS
  origins). Clients that are not browsers (curl, httpx, :mod:`progvalve.client`) send neither
  header and pass; so does the dashboard, which is served from the same origin. A form, a
  multipart upload or a ``text/plain`` body posted from a foreign page is refused before its
  body is read.
* :func:`clean_label` — a display name from a client (an upload's form field or file name):
  path components dropped, control and format characters removed, whitespace collapsed,
  length capped.
* :func:`safe_cell`, :func:`neutralise_csv` and :func:`neutralise_stored_csv` — no CSV the
  service sends (calibrated maps, amplifier settings, series, batch tables, and the uploaded
  flow maps it gives back) holds a text cell that a spreadsheet would run as a formula: a
  text cell starting with ``=``, ``+``, ``-``, ``@``, a tab or a carriage return gets a
  leading ``'``. Numbers (``-0.5``, ``+1e3``) stay numbers.
* :func:`safe_filename` — an ASCII file name for ``Content-Disposition`` or for a file on
  disk: letters, digits, ``-``, ``_`` and ``.`` only, no leading dot, length capped.
"""

from __future__ import annotations

import hmac
import ipaddress
import re
import unicodedata
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any
from urllib.parse import quote

from fastapi.middleware.cors import CORSMiddleware
from starlette.datastructures import Headers
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Receive, Scope, Send

from progvalve_server.headers import SecurityHeaders

if TYPE_CHECKING:
    from fastapi import FastAPI

    from progvalve_server.config import Settings

MUTATING_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})
"""Methods that need the token when one is set."""
API_PREFIX = "/api"
MAX_LABEL_CHARS = 200
MAX_FILENAME_CHARS = 100


class ApiTokenAuth:
    """ASGI middleware requiring ``Authorization: Bearer <token>`` on mutating API requests.

    Parameters
    ----------
    app:
        The wrapped application.
    token:
        The expected token; None or empty lets every request through.
    """

    def __init__(self, app: ASGIApp, token: str | None) -> None:
        self.app = app
        self._token = token.encode() if token else None

    def _authorized(self, scope: Scope) -> bool:
        assert self._token is not None
        header = Headers(scope=scope).get("authorization", "")
        scheme, _, credentials = header.partition(" ")
        given = credentials.strip().encode("utf-8", errors="replace")
        # compare_digest even for a wrong scheme, so the timing does not tell which was wrong
        match = hmac.compare_digest(given, self._token)
        return match and scheme.lower() == "bearer"

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if (
            self._token is not None
            and scope["type"] == "http"
            and scope["method"] in MUTATING_METHODS
            and _under_api(scope["path"])
            and not self._authorized(scope)
        ):
            has_header = "authorization" in Headers(scope=scope)
            detail = (
                "invalid API token" if has_header else "this server requires an API token"
            ) + "; send it as 'Authorization: Bearer <token>'"
            response = JSONResponse(
                {"detail": detail},
                status_code=401,
                headers={"WWW-Authenticate": 'Bearer realm="progvalve"'},
            )
            await response(scope, receive, send)
            return
        await self.app(scope, receive, send)


LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1"})
WILDCARD_ADDRESSES = frozenset({"", "0.0.0.0", "::", "*"})
"""Bind addresses that stand for every interface (no name of their own)."""


def is_loopback(hostname: str) -> bool:
    """``localhost`` or a loopback address (127.0.0.0/8, ::1)."""
    name = hostname.strip().strip("[]").rstrip(".").lower()
    if name in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:
        return False


def host_name(host: str | None) -> str | None:
    """The name of a ``Host`` header without its port (``[::1]:8000`` → ``::1``), lower case
    and without a trailing dot; None when there is none."""
    if host is None:
        return None
    text = host.strip().lower()
    if text.startswith("["):
        end = text.find("]")
        name = text[1:end] if end > 0 else ""
    elif text.count(":") == 1:
        name = text.split(":", 1)[0]
    else:
        name = text
    name = name.rstrip(".")
    return name or None


class HostGuard:
    """ASGI middleware refusing requests whose ``Host`` is not a name of this server (421).

    Parameters
    ----------
    app:
        The wrapped application.
    allowed:
        Names accepted besides the loopback ones (``*``: any), e.g. the public name behind a
        reverse proxy.
    bound_host:
        The address the server listens on; accepted too unless it is a wildcard.
    """

    def __init__(self, app: ASGIApp, allowed: Sequence[str] = (), bound_host: str = "") -> None:
        self.app = app
        self._any = "*" in allowed
        names = {n for n in (host_name(a) for a in allowed if a != "*") if n}
        bound = host_name(bound_host) if bound_host.strip() not in WILDCARD_ADDRESSES else None
        if bound is not None:
            names.add(bound)
        self._names = frozenset(names)

    def accepts(self, host: str | None) -> bool:
        """Whether a request with this ``Host`` header is for this server."""
        if self._any:
            return True
        name = host_name(host)
        return name is not None and (is_loopback(name) or name in self._names)

    def refusal(self, host: str | None) -> str:
        shown = "no Host header" if host is None else f"Host {host[:100]!r}"
        return (
            f"misdirected request: {shown} is not a name of this server (DNS rebinding?); it "
            "answers to localhost, its loopback addresses, its bind address and the names of "
            "PROGVALVE_ALLOWED_HOSTS"
        )

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        host = Headers(scope=scope).get("host")
        if self.accepts(host):
            await self.app(scope, receive, send)
            return
        response = JSONResponse({"detail": self.refusal(host)}, status_code=421)
        if scope["type"] == "http":
            await response(scope, receive, send)
        elif "websocket.http.response" in scope.get("extensions", {}):
            await send(
                {
                    "type": "websocket.http.response.start",
                    "status": response.status_code,
                    "headers": response.raw_headers,
                }
            )
            await send({"type": "websocket.http.response.body", "body": response.body})
        else:  # a server without denial responses: refuse the handshake (403)
            await send({"type": "websocket.close", "code": 1008})


SAFE_FETCH_SITES = frozenset({"same-origin", "none"})
"""``Sec-Fetch-Site`` values of requests the server's own pages (or the user) made."""


class CrossSiteGuard:
    """ASGI middleware refusing mutating ``/api`` requests sent by a browser for another site.

    Parameters
    ----------
    app:
        The wrapped application.
    allowed_origins:
        Origins besides the server's own whose pages may write (the CORS origins).
    """

    def __init__(self, app: ASGIApp, allowed_origins: Sequence[str] = ()) -> None:
        self.app = app
        self._allowed = frozenset(_normalised_origin(o) for o in allowed_origins)

    def refusal(self, scope: Scope) -> str | None:
        """Why the request is cross-site, or None when it may go on."""
        headers = Headers(scope=scope)
        origin = headers.get("origin")
        site = headers.get("sec-fetch-site")
        if origin is not None:
            normalised = _normalised_origin(origin)
            if normalised in self._allowed:
                return None
            own = _normalised_origin(f"{scope.get('scheme', 'http')}://{headers.get('host', '')}")
            if normalised != own:
                return f"the request comes from another origin ({origin[:100]!r})"
        if site is not None and site.strip().lower() not in SAFE_FETCH_SITES:
            return f"the browser marks the request as {site[:40]!r} (Sec-Fetch-Site)"
        return None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if (
            scope["type"] == "http"
            and scope["method"] in MUTATING_METHODS
            and _under_api(scope["path"])
        ):
            why = self.refusal(scope)
            if why is not None:
                response = JSONResponse(
                    {
                        "detail": f"cross-site request refused: {why}; write requests are "
                        "accepted from this server's own pages, from the configured CORS "
                        "origins and from clients that are not browsers"
                    },
                    status_code=403,
                )
                await response(scope, receive, send)
                return
        await self.app(scope, receive, send)


def _normalised_origin(origin: str) -> str:
    """``scheme://host[:port]`` in lower case, without a trailing slash or a default port."""
    text = origin.strip().rstrip("/").lower()
    for scheme, port in (("http://", ":80"), ("https://", ":443")):
        if text.startswith(scheme) and text.endswith(port):
            return text[: -len(port)]
    return text


def _under_api(path: str) -> bool:
    return path == API_PREFIX or path.startswith(API_PREFIX + "/")


_PATH_SEPARATORS = re.compile(r"[/\\]")
_SPACES = re.compile(r"\s+")


def clean_label(text: str | None, *, max_chars: int = MAX_LABEL_CHARS) -> str:
    """A display label from untrusted text; '' when nothing printable is left.

    Removes control and format characters (``\\x00``, ``\\n``, bidi overrides, zero-width
    spaces), collapses whitespace and caps the length at ``max_chars`` characters. A label is
    text (``30 L/min`` keeps its slash); it becomes a file name only through
    :func:`safe_filename`.
    """
    if not text:
        return ""
    name = "".join(
        " " if ch in "\t\r\n" else ch
        for ch in text
        if ch in "\t\r\n" or unicodedata.category(ch) not in ("Cc", "Cf", "Cs", "Co", "Cn")
    )
    name = _SPACES.sub(" ", name).strip()
    if name in (".", ".."):
        return ""
    return name[:max_chars].rstrip()


def label_from_upload(name: str | None, filename: str | None) -> str:
    """The label of an uploaded map: the form's ``name``, else the file name's stem.

    Of a file name only the last path component counts (``../../x.csv``, ``C:\\maps\\x.csv``
    → ``x``).
    """
    label = clean_label(name)
    if label:
        return label
    base = clean_label(_PATH_SEPARATORS.split(filename or "")[-1])
    stem = base.rsplit(".", 1)[0] if "." in base.lstrip(".") else base
    return stem.strip() or "flowmap"


FORMULA_STARTS = ("=", "+", "-", "@", "\t", "\r")
"""First characters that make a spreadsheet read a cell as a formula (OWASP, CSV injection)."""


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def safe_cell(value: Any) -> Any:
    """A CSV cell value that no spreadsheet runs: text that starts like a formula gets a
    leading ``'``; numbers and other text are returned unchanged."""
    if not isinstance(value, str):
        return value
    if value.lstrip(" ").startswith(FORMULA_STARTS) and not _is_number(value):
        return "'" + value
    return value


CELL_SEPARATORS = ",;\t"
"""Where a spreadsheet may start a new cell: the separators of the CSV dialects the service
reads (``,``, ``;``, tab), whichever one a file uses and whichever its reader assumes."""
_FORMULA_CHARS = "=+-@"


def neutralise_csv(text: str) -> str:
    """CSV text with every formula-like text cell neutralised: a ``'`` is put before the
    ``=``, ``+``, ``-`` or ``@`` that starts a cell (after leading spaces and an opening
    quote) unless the cell is a number (``-0.5``, ``+1e3``).

    A cell starts at the beginning of a line and after each ``,``, ``;`` and tab, so the
    text is safe under any of these separators, in ``#`` comment lines too, and a cell that
    starts with a tab or follows a carriage return is covered as well (both start a cell
    here). Nothing else changes: a line without such a cell is kept character for character
    (the numbers of a flow map are not rewritten, the quoting of a line is kept).
    """
    out = []
    for line in text.splitlines(keepends=True):
        if not any(ch in line for ch in _FORMULA_CHARS):
            out.append(line)
            continue
        starts = [0] + [i + 1 for i, ch in enumerate(line) if ch in CELL_SEPARATORS]
        pieces, done = [], 0
        for k, b in enumerate(starts):
            end = starts[k + 1] - 1 if k + 1 < len(starts) else len(line)
            j = b
            while j < end and line[j] == " ":
                j += 1
            if j < end and line[j] == '"':
                j += 1
            if j >= end or line[j] not in _FORMULA_CHARS:
                continue
            cell = line[j:end].rstrip("\r\n").rstrip(' "')
            if _is_number(cell):
                continue
            pieces.append(line[done:j] + "'")
            done = j
        out.append("".join(pieces) + line[done:])
    return "".join(out)


_UTF16_BOMS = {b"\xff\xfe": "utf-16-le", b"\xfe\xff": "utf-16-be"}
_UTF8_BOM = b"\xef\xbb\xbf"


def neutralise_stored_csv(data: bytes) -> bytes:
    """An uploaded CSV (as stored, byte for byte) with its formula-like text cells
    neutralised by :func:`neutralise_csv`, in the file's own encoding: UTF-8 (with its BOM if
    it had one), UTF-16 with its BOM, or Latin-1 as the reader took it. A file without such
    a cell is returned unchanged."""
    codec, bom = "utf-8", b""
    for mark, name in _UTF16_BOMS.items():
        if data.startswith(mark):
            codec, bom = name, mark
    if not bom and data.startswith(_UTF8_BOM):
        bom = _UTF8_BOM
    body = data[len(bom) :]
    try:
        text = body.decode(codec)
    except UnicodeDecodeError:
        if codec != "utf-8":
            return data  # not a file the reader accepted: nothing a spreadsheet would run
        codec, text = "latin-1", body.decode("latin-1")
    safe = neutralise_csv(text)
    if safe == text:
        return data
    return bom + safe.encode(codec)


_UNSAFE_FILENAME = re.compile(r"[^A-Za-z0-9._-]+")


def safe_filename(
    text: str, *, default: str = "download", max_chars: int = MAX_FILENAME_CHARS
) -> str:
    """An ASCII file name from any text: safe in a header and as one path component.

    Accents are folded (``Ölventil`` → ``Olventil``); every run of other characters outside
    ``[A-Za-z0-9._-]``, path separators included, becomes one ``_``; leading and trailing dots
    and underscores go (no hidden files, no ``..``).
    """
    folded = unicodedata.normalize("NFKD", clean_label(text)).encode("ascii", "ignore").decode()
    name = _UNSAFE_FILENAME.sub("_", folded).strip("._")
    return name[:max_chars].rstrip("._") or default


def content_disposition(filename: str) -> str:
    """A ``Content-Disposition: attachment`` value with an ASCII-safe file name."""
    stem, dot, ext = filename.rpartition(".")
    if not dot:
        stem, ext = filename, ""
    safe = safe_filename(stem, default="download") + (f".{safe_filename(ext)}" if ext else "")
    label = clean_label(filename)
    value = f'attachment; filename="{safe}"'
    if label and label != safe:  # RFC 6266/5987: the original name for clients that read it
        value += f"; filename*=UTF-8''{quote(label, safe='')}"
    return value


# ----------------------------------------------------------------------------- wiring


def install_security(app: FastAPI, settings: Settings) -> None:
    """Add the cross-site guard, the token check and (only if origins are configured) CORS.

    Call it after the other middleware: the last added runs first, so the Host check comes
    before anything else, CORS answers preflights and decorates even 401 and 403 responses,
    and all checks happen before a body is read. The OpenAPI document gains the bearer
    scheme on mutating operations when a token is set, and the store's 503/507 answers on
    every API operation.
    """
    token = settings.token
    app.add_middleware(ApiTokenAuth, token=token)
    origins = settings.cors_origin_list
    app.add_middleware(CrossSiteGuard, allowed_origins=origins)
    if origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=origins,
            allow_methods=["GET", "POST", "PUT", "PATCH", "DELETE"],
            allow_headers=["Authorization", "Content-Type"],
            max_age=600,
        )
    app.add_middleware(HostGuard, allowed=settings.allowed_host_list, bound_host=settings.host)
    app.add_middleware(SecurityHeaders)  # on every answer, the guards' refusals included
    build = app.openapi

    def openapi() -> dict[str, Any]:
        fresh = app.openapi_schema is None
        schema = build()
        if fresh:
            _document(schema, token_required=token is not None)
        return schema

    app.openapi = openapi  # type: ignore[method-assign]


def _document(schema: dict[str, Any], *, token_required: bool) -> None:
    if token_required:
        schemes = schema.setdefault("components", {}).setdefault("securitySchemes", {})
        schemes["bearer"] = {
            "type": "http",
            "scheme": "bearer",
            "description": "The server's PROGVALVE_API_TOKEN; needed by POST, PUT, PATCH and "
            "DELETE under /api (GET /api/health tells whether it is set).",
        }
    error = {"$ref": "#/components/schemas/ErrorDetail"}
    schema.setdefault("components", {}).setdefault("schemas", {}).setdefault(
        "ErrorDetail",
        {
            "title": "ErrorDetail",
            "type": "object",
            "properties": {"detail": {"title": "Detail", "type": "string"}},
            "required": ["detail"],
        },
    )
    for path, item in schema.get("paths", {}).items():
        if not _under_api(path):
            continue
        for method, op in item.items():
            if not isinstance(op, dict) or "responses" not in op:
                continue
            responses = op["responses"]
            json_error = {"content": {"application/json": {"schema": error}}}
            responses.setdefault(
                "503",
                {
                    "description": "The store is unavailable (read-only, failing or locked)",
                    **json_error,
                },
            )
            if method.upper() in MUTATING_METHODS:
                responses.setdefault(
                    "403",
                    {"description": "Sent by a browser page of another site", **json_error},
                )
                responses.setdefault(
                    "507",
                    {"description": "The store's disk is full; nothing was stored", **json_error},
                )
                if token_required:
                    op["security"] = [{"bearer": []}]
                    responses.setdefault(
                        "401", {"description": "Missing or wrong API token", **json_error}
                    )
