"""The one place that turns errors into HTTP responses (docs/service/api.md, §HTTP API: 4xx for bad
input, never 500).

==============================  ======  ======================================================
error                           status  ``detail``
==============================  ======  ======================================================
``ConfigError`` (run config)    422     ``[{loc, msg, type: "config_error", field}]``
``FlowMapError`` (CSV)          422     ``[{loc, msg, type: "flowmap_error", line, column}]``
``MeasuredLogError`` (CSV)      422     ``[{loc, msg, type: "measured_log_error", line, column}]``
``ChartError`` (a chart)        422     ``[{loc, msg, type: "chart_error", field, curve, region}]``
other ``ProgvalveError``        422     ``[{loc, msg, type: "value_error"}]``
``InvalidInputError``           422     ``[{loc, msg, type, field}]`` (type config_error for
                                        a run-config value, else value_error): one item per
                                        bad field of a run config (:func:`config_errors`)
``RequestValidationError``      422     FastAPI's list of ``{loc, msg, type, input, ...}``
unparsable body (FastAPI 400)   422     ``[{loc: ["body"], msg, type: "body_parse_error"}]``
``NotFoundError``               404     ``"run 'run-…' not found"``
``ConflictError``               409     a sentence saying what clashes
``PayloadTooLargeError``        413     the size and the limit
``QueueFullError``              429     how many runs wait and the limit (``Retry-After``)
``ServiceBusyError``            503     too many large responses at once (``Retry-After``)
``StorageError``                503     the store cannot be written or read (read-only data
                                        dir, I/O error, locked); 507 when the disk is full
405 (a method a path lacks)     405     ``Allow`` lists every method of the path
any other exception             500     ``"internal error (ValueError) on POST /api/...; it
                                        was logged"``: JSON, and the connection stays open
==============================  ======  ======================================================

A missing or wrong API token gets 401 before any handler runs (:mod:`progvalve_server.security`).

422 details are always a list of objects with ``loc`` and ``msg`` (FastAPI's shape), extended
with ``field`` (the run-config path such as ``valves[2].gain_error``) or ``line`` and
``column`` (of an uploaded CSV).
"""

from __future__ import annotations

import copy
import logging
import re
from collections.abc import Mapping
from typing import Any

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from progvalve import RunConfig
from progvalve.errors import (
    ChartError,
    ConfigError,
    CsvFileError,
    FlowMapError,
    MeasuredLogError,
    ProgvalveError,
)
from progvalve.jsonsafe import finite
from progvalve_server.exceptions import (
    ConflictError,
    InvalidInputError,
    NotFoundError,
    PayloadTooLargeError,
    QueueFullError,
    ServiceBusyError,
    StorageError,
)
from progvalve_server.sweeps import field_loc


def _unprocessable(items: list[dict[str, Any]]) -> JSONResponse:
    return JSONResponse(status_code=422, content={"detail": finite(jsonable_encoder(items))})


async def _config_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, ConfigError)
    return _unprocessable(
        [
            {
                "loc": ["body", *field_loc(exc.field)],
                "msg": exc.message,
                "type": "config_error",
                "field": exc.field,
            }
        ]
    )


async def _csv_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, CsvFileError)
    return _unprocessable(
        [
            {
                "loc": ["body", "file"],
                "msg": str(exc),
                "type": "measured_log_error"
                if isinstance(exc, MeasuredLogError)
                else "flowmap_error",
                "line": exc.line,
                "column": exc.column,
            }
        ]
    )


async def _chart_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, ChartError)
    field = exc.field or "spec"
    loc = ["body", *field_loc(field)]
    region = None if exc.region is None else [float(v) for v in exc.region]
    return _unprocessable(
        [
            {
                "loc": loc,
                "msg": exc.message,
                "type": "chart_error",
                "field": field,
                "curve": exc.curve,
                "region": region,
            }
        ]
    )


async def _progvalve_error(request: Request, exc: Exception) -> JSONResponse:
    return _unprocessable([{"loc": ["body"], "msg": str(exc), "type": "value_error"}])


async def _invalid_input(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, InvalidInputError)
    items = []
    for e in (exc, *exc.also):
        item: dict[str, Any] = {"loc": list(e.loc), "msg": e.message, "type": e.kind}
        if e.field is not None:
            item["field"] = e.field
        items.append(item)
    return _unprocessable(items)


MAX_CONFIG_ERRORS = 50
"""Most bad fields of one run config reported together."""


def config_errors(data: Mapping[str, Any], first: ConfigError) -> list[ConfigError]:
    """Every bad field of a run config, not only the first one :meth:`RunConfig.from_dict`
    names (``first``).

    The library stops at the first bad value. Here the config is validated again with each
    field named so far left out of a copy (its default stands in), until it passes, names a
    field again, or names one that cannot be left out alone (then the errors so far are all
    that can be told apart). Each pass costs one validation; at most :data:`MAX_CONFIG_ERRORS`.
    """
    errors = [first]
    trial = copy.deepcopy(dict(data))
    while len(errors) < MAX_CONFIG_ERRORS and _leave_out(trial, errors[-1].field):
        try:
            RunConfig.from_dict(trial)
        except ConfigError as exc:
            if any(e.field == exc.field for e in errors):
                break
            errors.append(exc)
            continue
        break
    return errors


def _leave_out(doc: dict[str, Any], field: str) -> bool:
    """Remove the value at ``field`` (``valves[2].gain_error``) from ``doc``; a field that is a
    list entry (``adaptation.gamma[1]``) takes its list with it, as the list's length is part
    of the config. False if there is no such value."""
    tokens = field_loc(field)
    if tokens and isinstance(tokens[-1], int):
        tokens = tokens[:-1]
    parent: Any = doc
    for tok in tokens[:-1]:
        if isinstance(tok, int):
            ok = isinstance(parent, list) and 0 <= tok < len(parent)
        else:
            ok = isinstance(parent, dict) and tok in parent
        if not ok:
            return False
        parent = parent[tok]
    last = tokens[-1] if tokens else None
    if not isinstance(last, str) or not isinstance(parent, dict) or last not in parent:
        return False
    del parent[last]
    return True


async def _request_validation(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    errors = []
    for err in exc.errors():
        err = dict(err)
        ctx = err.get("ctx")
        if isinstance(ctx, dict):  # exception objects in ctx are not JSON
            err["ctx"] = {
                k: v if isinstance(v, int | float | str) else str(v) for k, v in ctx.items()
            }
        if isinstance(err.get("input"), bytes):
            err["input"] = err["input"].decode("utf-8", errors="replace")
        errors.append(err)
    return _unprocessable(errors)


def _status(code: int) -> Any:
    async def handler(request: Request, exc: Exception) -> JSONResponse:
        return JSONResponse(status_code=code, content={"detail": str(exc)})

    return handler


log = logging.getLogger("progvalve.server")

QUEUE_RETRY_AFTER_S = 10
"""``Retry-After`` of a 429: a few runs finish in that time."""


async def _queue_full(request: Request, exc: Exception) -> JSONResponse:
    return JSONResponse(
        status_code=429,
        content={"detail": str(exc)},
        headers={"Retry-After": str(QUEUE_RETRY_AFTER_S)},
    )


async def _busy(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, ServiceBusyError)
    return JSONResponse(
        status_code=503,
        content={"detail": str(exc)},
        headers={"Retry-After": str(exc.retry_after_s)},
    )


async def _storage(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StorageError)
    log.error("storage error on %s %s: %s", request.method, request.url.path, exc)
    headers = {} if exc.full else {"Retry-After": "5"}
    return JSONResponse(status_code=exc.status_code, content={"detail": str(exc)}, headers=headers)


async def _http_exception(request: Request, exc: Exception) -> Response:
    """Starlette's HTTP errors as ``{"detail"}``; a 405 lists every method of the path.

    FastAPI makes one route per method, and Starlette's 405 names only the first route's.
    """
    assert isinstance(exc, StarletteHTTPException)
    if exc.status_code == 400:  # FastAPI could not parse the body (not UTF-8, bad multipart)
        cause = exc.__cause__
        why = f" ({type(cause).__name__}: {cause})" if cause is not None else ""
        return _unprocessable(
            [
                {
                    "loc": ["body"],
                    "msg": f"the request body could not be parsed{why}",
                    "type": "body_parse_error",
                }
            ]
        )
    if exc.status_code == 405:
        methods = _documented_methods(request.app, request.url.path)
        if methods:
            exc.headers = {**(exc.headers or {}), "Allow": ", ".join(sorted(methods))}
    return await http_exception_handler(request, exc)


def _documented_methods(app: FastAPI, path: str) -> set[str]:
    """Methods the OpenAPI document lists for the path template that ``path`` matches; a
    path documented as it is (``/api/flowmaps/chart``) is that path, not a template's match
    (``/api/flowmaps/{flowmap_id}``)."""
    methods: set[str] = set()
    paths = app.openapi().get("paths", {})
    if path in paths:
        paths = {path: paths[path]}
    for template, item in paths.items():
        pattern = re.sub(r"\\\{[^}]+\\\}", "[^/]+", re.escape(template))
        if re.fullmatch(pattern, path):
            methods |= {m.upper() for m in item if m.upper() in _HTTP_METHODS}
    if "GET" in methods:
        methods.add("HEAD")
    return methods


_HTTP_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})


class InternalErrorGuard:
    """ASGI middleware answering an exception that no handler took with a JSON 500.

    Starlette's own last-resort handler re-raises after answering, and the server then closes
    the kept-alive connection; here the exception is logged and ends with the response, so
    the client's next request on the same connection is served. An exception after the
    response has started (a stream) cannot be answered any more and goes on to the server.
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def watched(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, watched)
        except ClientDisconnect:
            return  # nobody is left to answer (e.g. a body that took too long)
        except Exception as exc:
            if started:
                raise
            method, path = scope.get("method", "?"), scope.get("path", "?")
            log.exception("internal error on %s %s", method, path)
            response = JSONResponse(
                status_code=500,
                content={
                    "detail": f"internal error ({type(exc).__name__}) on {method} {path}; "
                    "it was logged"
                },
            )
            await response(scope, receive, send)


def install_error_handlers(app: FastAPI) -> None:
    """Register every mapping of the table above on ``app``.

    Call it after the other middleware: the JSON 500 then covers them too.
    """
    app.add_middleware(InternalErrorGuard)
    app.add_exception_handler(ConfigError, _config_error)
    app.add_exception_handler(FlowMapError, _csv_error)
    app.add_exception_handler(MeasuredLogError, _csv_error)
    app.add_exception_handler(ChartError, _chart_error)
    app.add_exception_handler(ProgvalveError, _progvalve_error)
    app.add_exception_handler(InvalidInputError, _invalid_input)
    app.add_exception_handler(RequestValidationError, _request_validation)
    app.add_exception_handler(NotFoundError, _status(404))
    app.add_exception_handler(ConflictError, _status(409))
    app.add_exception_handler(PayloadTooLargeError, _status(413))
    app.add_exception_handler(QueueFullError, _queue_full)
    app.add_exception_handler(ServiceBusyError, _busy)
    app.add_exception_handler(StorageError, _storage)
    app.add_exception_handler(StarletteHTTPException, _http_exception)


ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    404: {"description": "Unknown id"},
    409: {"description": "Conflicts with the current state"},
    413: {"description": "Upload over the size limit"},
    422: {"description": "Invalid input; detail names the field, or the CSV line and column"},
    429: {"description": "Too many runs queued; retry later (Retry-After)"},
    500: {"description": "An internal error (logged); the request changed nothing"},
    503: {
        "description": "The store is unavailable (read-only, I/O error or locked), or the "
        "server is busy sending large responses (Retry-After)"
    },
    507: {"description": "The disk of the store is full; nothing was stored"},
}


def responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` entries for the listed error codes."""
    return {c: ERROR_RESPONSES[c] for c in codes}
