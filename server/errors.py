"""The one place that turns errors into HTTP responses (SPEC §7: 4xx for bad input, never 500).

==============================  ======  ======================================================
error                           status  ``detail``
==============================  ======  ======================================================
``ConfigError`` (run config)    422     ``[{loc, msg, type: "config_error", field}]``
``FlowMapError`` (CSV)          422     ``[{loc, msg, type: "flowmap_error", line, column}]``
other ``ProgvalveError``        422     ``[{loc, msg, type: "value_error"}]``
``InvalidInputError``           422     ``[{loc, msg, type, field}]`` (type config_error for
                                        a run-config value, else value_error)
``RequestValidationError``      422     FastAPI's list of ``{loc, msg, type, input, ...}``
``NotFoundError``               404     ``"run 'run-…' not found"``
``ConflictError``               409     a sentence saying what clashes
``PayloadTooLargeError``        413     the size and the limit
==============================  ======  ======================================================

422 details are always a list of objects with ``loc`` and ``msg`` (FastAPI's shape), extended
with ``field`` (the run-config path such as ``valves[2].gain_error``) or ``line`` and
``column`` (of an uploaded CSV).
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from progvalve.errors import ConfigError, FlowMapError, ProgvalveError
from server.exceptions import ConflictError, InvalidInputError, NotFoundError, PayloadTooLargeError
from server.jsonsafe import finite
from server.sweeps import field_loc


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


async def _flowmap_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, FlowMapError)
    return _unprocessable(
        [
            {
                "loc": ["body", "file"],
                "msg": str(exc),
                "type": "flowmap_error",
                "line": exc.line,
                "column": exc.column,
            }
        ]
    )


async def _progvalve_error(request: Request, exc: Exception) -> JSONResponse:
    return _unprocessable([{"loc": ["body"], "msg": str(exc), "type": "value_error"}])


async def _invalid_input(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, InvalidInputError)
    item: dict[str, Any] = {"loc": list(exc.loc), "msg": exc.message, "type": exc.kind}
    if exc.field is not None:
        item["field"] = exc.field
    return _unprocessable([item])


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


def install_error_handlers(app: FastAPI) -> None:
    """Register every mapping of the table above on ``app``."""
    app.add_exception_handler(ConfigError, _config_error)
    app.add_exception_handler(FlowMapError, _flowmap_error)
    app.add_exception_handler(ProgvalveError, _progvalve_error)
    app.add_exception_handler(InvalidInputError, _invalid_input)
    app.add_exception_handler(RequestValidationError, _request_validation)
    app.add_exception_handler(NotFoundError, _status(404))
    app.add_exception_handler(ConflictError, _status(409))
    app.add_exception_handler(PayloadTooLargeError, _status(413))


ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    404: {"description": "Unknown id"},
    409: {"description": "Conflicts with the current state"},
    413: {"description": "Upload over the size limit"},
    422: {"description": "Invalid input; detail names the field, or the CSV line and column"},
}


def responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` entries for the listed error codes."""
    return {c: ERROR_RESPONSES[c] for c in codes}
