"""The browser dashboard: the static page at ``/`` and the live stream its plots read.

* ``GET /`` is ``web/index.html``; the scripts, styles and the vendored uPlot are under
  ``/ui/`` (``web/`` of the repository). Everything is sent with ``Cache-Control: no-cache``
  (revalidated through ETag/Last-Modified), so an upgrade is seen at the next load. No file
  comes from a CDN: the page works offline.
* ``GET /api/runs/{id}/live`` is the dashboard's live stream, a superset of
  ``/api/runs/{id}/events``: the same ``status``, ``progress`` and ``end`` events, and each
  ``progress`` event also carries ``row``, every logged series (``progvalve.SERIES_NAMES``,
  with ``z1``…``z3``) at that instant, in SI units. The run view plots these rows while the
  run runs and swaps in the stored series (``GET /api/runs/{id}/series?every=…``) when it ends.
* ``GET /api/runs/{id}/live/series`` is what a running run's live stream has carried so far
  (kept by :class:`LiveHistoryHub`), so a page opened or reloaded mid-run draws the whole run
  before it follows ``/live``.
* ``GET /api/runs/{id}/reference``: the bounds of θ̂ and the true θ, known from the run's config
  so the convergence plots show them from the first sample, and from its metrics once it ended.
* ``GET /api/runs/{id}/series.mat``: the stored series as a MATLAB file.
* ``GET /api/vocabulary``: mode names, valve labels, series quantities, units of the gains and
  rates, presets (:mod:`progvalve.vocabulary`), the one source of the dashboard's labels.
"""

from __future__ import annotations

import json
import threading
from collections.abc import AsyncIterable, Mapping
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from fastapi import APIRouter, FastAPI, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, StreamingResponse
from fastapi.sse import EventSourceResponse, ServerSentEvent
from pydantic import BaseModel, Field
from starlette.responses import Response
from starlette.staticfiles import StaticFiles
from starlette.types import Scope

from progvalve import SERIES_NAMES, RunConfig
from progvalve.jsonsafe import finite
from progvalve.vocabulary import theta_reference, vocabulary
from progvalve_server import series_stream
from progvalve_server.deps import HubDep, RepoDep, SettingsDep
from progvalve_server.error_responses import responses
from progvalve_server.exceptions import ConflictError
from progvalve_server.headers import DASHBOARD_CSP
from progvalve_server.jobs import EventHub, RunEvent
from progvalve_server.matfile import MEDIA_TYPE as MAT_MEDIA_TYPE
from progvalve_server.matfile import mat_chunks
from progvalve_server.routers.runs import EveryQuery, FieldsQuery, RunDep, stream_run_events
from progvalve_server.security import content_disposition
from progvalve_server.storage import RunRecord

WEB_DIR = Path(str(resources.files("progvalve_server.web")))
"""The dashboard's files: the package data :mod:`progvalve_server.web` (``web/`` of the
repository), a directory on disk whether installed from a wheel or editable."""
NO_CACHE = {"Cache-Control": "no-cache"}


class ModeWord(BaseModel):
    value: int = Field(description="The value logged in the `mode` series.")
    name: str = Field(description="Short name, e.g. HSRE.")
    title: str = Field(description="Full name, e.g. high-side regeneration extension.")


class ValveWord(BaseModel):
    index: int = Field(description="0-based index in the run config's `valves`.")
    label: str


class SeriesWord(BaseModel):
    name: str = Field(description="Logged series name; the SI unit is in the name.")
    quantity: str = Field(description="What it measures (pressure, flow, angle, …).")


class PresetOut(BaseModel):
    key: str
    label: str
    config: dict[str, Any] = Field(description="Run-config fields merged over the defaults.")


class VocabularyOut(BaseModel):
    """The words the dashboard shows, defined once in :mod:`progvalve.vocabulary`."""

    modes: list[ModeWord]
    valves: list[ValveWord]
    series: list[SeriesWord]
    field_units: dict[str, str] = Field(description="Unit of each gain and adaptation rate.")
    presets: list[PresetOut]
    fig3_valves: list[dict[str, float]] = Field(description="The paper's Fig. 3 valve errors.")


class ThetaTruth(BaseModel):
    """The values that make the controller's model equal to the run's plant (docs/model/rig.md,
    §True parameters); null while only the finished run can tell."""

    theta1: float
    theta2: float | None = Field(description="rad/s²; null on the rig until the run has ended.")
    theta3: float | None = Field(description="m³/s; null until the run has ended (or undefined).")
    theta4: float | None = Field(description="m³/s; null until the run has ended (or undefined).")
    thetaq: float | None = Field(
        None, description="θ_Q of the off-side regulator, m³/s; null as θ4."
    )


class ReferenceOut(BaseModel):
    """What the estimates should converge to, and the machine's constant pressures."""

    lo: list[float] = Field(description="θ_min of θ1…θ4 (θ3, θ4 in m³/s).")
    hi: list[float] = Field(description="θ_max of θ1…θ4.")
    q_lo: float = Field(description="Lower bound of θ̂_Q (m³/s).")
    q_hi: float = Field(description="Upper bound of θ̂_Q (m³/s).")
    true: ThetaTruth
    p_supply_pa: float
    p_tank_pa: float
    p0_pa: float = Field(description="Set-point of the off-side chamber pressure.")


class LiveSeriesOut(BaseModel):
    """The rows a running run's live stream has carried, as columns (SI units)."""

    id: str
    length: int
    fields: list[str]
    columns: dict[str, list[float | None]]


router = APIRouter(include_in_schema=False)
api_router = APIRouter(prefix="/runs", tags=["runs"])
vocabulary_router = APIRouter(tags=["dashboard"])

MAX_LIVE_ROWS = 10_000
"""Most live rows kept per running run; beyond it every second row is dropped."""


class LiveHistoryHub(EventHub):
    """The event hub, also keeping the rows each running run's live stream has carried.

    A ``progress`` event's row is the logged values at its instant (:attr:`RunEvent.row`); the
    rows of a run are dropped at its ``end`` (its stored series replace them).
    """

    def __init__(self) -> None:
        super().__init__()
        self._rows: dict[str, list[tuple[float, ...]]] = {}
        self._rows_lock = threading.Lock()

    def publish(self, run_id: str, event: RunEvent) -> None:
        if event.kind == "progress" and event.row is not None:
            values = event.row
            row = tuple(float(values.get(n, np.nan)) for n in SERIES_NAMES)
            with self._rows_lock:
                rows = self._rows.setdefault(run_id, [])
                if not rows or row[0] > rows[-1][0]:
                    rows.append(row)
                if len(rows) > MAX_LIVE_ROWS:
                    del rows[1::2]
        elif event.kind == "end":
            with self._rows_lock:
                self._rows.pop(run_id, None)
        super().publish(run_id, event)

    def rows(self, run_id: str) -> list[tuple[float, ...]]:
        """The live rows of a run so far (values in :data:`progvalve.SERIES_NAMES` order)."""
        with self._rows_lock:
            return list(self._rows.get(run_id, ()))


class _NoCacheStatic(StaticFiles):
    """Static files that the browser revalidates on every load."""

    def file_response(
        self, full_path: Any, stat_result: Any, scope: Scope, status_code: int = 200
    ) -> Response:
        response = super().file_response(full_path, stat_result, scope, status_code)
        response.headers.update(NO_CACHE)
        if str(full_path).endswith(".html"):
            response.headers["Content-Security-Policy"] = DASHBOARD_CSP
        return response


def install(app: FastAPI) -> None:
    """Serve the dashboard: ``/`` and ``/ui/...`` (call after the API routers)."""
    app.include_router(api_router, prefix="/api")
    app.include_router(vocabulary_router, prefix="/api")
    app.include_router(router)
    app.mount("/ui", _NoCacheStatic(directory=WEB_DIR), name="ui")


@router.get("/")
async def dashboard() -> FileResponse:
    return FileResponse(
        WEB_DIR / "index.html", headers={**NO_CACHE, "Content-Security-Policy": DASHBOARD_CSP}
    )


@api_router.get(
    "/{run_id}/live",
    response_class=EventSourceResponse,
    responses=responses(404),
    summary="Live stream with every logged series (Server-Sent Events)",
    description=(
        "The events of `GET /api/runs/{id}/events` (`status`, `progress`, `end`); each "
        "`progress` event also holds `row`: every logged series (the names of "
        "`/api/vocabulary`, SI units) at that instant, or null. About 50 events per second "
        "of wall time while the run runs; the stored series are complete once `end` has come."
    ),
)
async def run_live(
    run: RunDep,
    repo: RepoDep,
    hub: HubDep,
) -> AsyncIterable[ServerSentEvent]:
    def add_row(data: dict[str, Any], row: Mapping[str, float] | None) -> dict[str, Any]:
        return {**data, "row": finite(dict(row)) if row is not None else None}

    async for ev in stream_run_events(run.id, repo, hub, enrich=add_row):
        yield ev


@vocabulary_router.get(
    "/vocabulary",
    response_model=VocabularyOut,
    summary="Mode names, valve labels, series quantities, units of gains and rates, presets",
)
async def get_vocabulary() -> VocabularyOut:
    return VocabularyOut.model_validate(vocabulary())


def _config_of(run: RunRecord) -> RunConfig:
    return run.run_config


@api_router.get(
    "/{run_id}/reference",
    response_model=ReferenceOut,
    responses=responses(404),
    summary="Bounds of θ̂, the true θ and the machine's pressures, from the run's config",
    description=(
        "`lo`, `hi`: θ_min and θ_max of θ1…θ4 (θ3, θ4 in m³/s); `q_lo`, `q_hi`: bounds of "
        "θ̂_Q; `true`: θ1…θ4 and θ_Q (`thetaq`), the values that make the controller's model "
        "equal to the run's plant: before the run ends, θ1 and what else the config fixes "
        "(θ2 on the ideal profile, θ3, θ4, θ_Q with exact valves there), the rest null; once "
        "it has ended, the run's `metrics.theta_true` fills them in. `p_supply_pa`, "
        "`p_tank_pa`, `p0_pa`: the machine's supply and tank pressures and the off-side "
        "set-point."
    ),
)
async def get_reference(run: RunDep) -> ReferenceOut:
    theta_true = (run.metrics or {}).get("theta_true")
    ref = theta_reference(_config_of(run), theta_true=theta_true or None)
    return ReferenceOut.model_validate(finite(ref))


@api_router.get(
    "/{run_id}/live/series",
    response_model=LiveSeriesOut,
    responses=responses(404, 409),
    summary="The rows the live stream of a running run has carried so far",
    description=(
        "Same shape as `GET /api/runs/{id}/series` (`fields`, `columns`, `length`), every "
        "logged series at the instants of the live `progress` events so far. 409 once the run "
        "has finished: its stored series are then complete."
    ),
)
async def get_live_series(run: RunDep, hub: HubDep) -> LiveSeriesOut:
    if run.finished:
        raise ConflictError(f"run {run.id!r} is {run.status}; read its stored series")
    rows = hub.rows(run.id) if isinstance(hub, LiveHistoryHub) else []
    values = np.array(rows, dtype=float).reshape(len(rows), len(SERIES_NAMES))
    columns = {
        name: [float(v) if np.isfinite(v) else None for v in values[:, j]]
        for j, name in enumerate(SERIES_NAMES)
    }
    return LiveSeriesOut(id=run.id, length=len(rows), fields=list(SERIES_NAMES), columns=columns)


@api_router.get(
    "/{run_id}/series.mat",
    response_class=Response,
    responses={
        200: {
            "content": {MAT_MEDIA_TYPE: {}},
            "description": "MATLAB 5 file: one variable per series (SI units in the names), "
            "`run_id` and `config_json`",
        },
        **responses(404, 409, 422, 503),
    },
    summary="Logged series as a MATLAB .mat file",
    description="Every stored series (or `fields`, every `every`-th sample) as a column "
    "vector. Sized from the stored metadata first (more than 50,000,000 values get 422) and "
    "written one variable at a time from the store, so the server holds one compressed series "
    "at a time; a large file (over 250,000 values) takes one of the "
    "`PROGVALVE_MAX_LARGE_SERIES` slots of the series routes (503 with `Retry-After` when "
    "they are all in use).",
)
async def get_series_mat(
    request: Request,
    run: RunDep,
    repo: RepoDep,
    settings: SettingsDep,
    fields: FieldsQuery = None,
    every: EveryQuery = 1,
) -> StreamingResponse:
    req = await run_in_threadpool(
        series_stream.check_request, run, repo, fields, every, series_stream.MAX_MAT_VALUES
    )
    text = {"run_id": run.id, "config_json": json.dumps(run.config)}
    return series_stream.response(
        request.app.state,
        settings.max_large_series,
        req,
        mat_chunks(req, lambda: repo.open_series(run.id), text),
        MAT_MEDIA_TYPE,
        {"Content-Disposition": content_disposition(f"{run.id}-series.mat")},
    )
