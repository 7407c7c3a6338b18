"""Runs: create, list, inspect, cancel, delete, series (JSON and CSV) and the live stream.

Live stream: ``GET /api/runs/{id}/events`` is a Server-Sent Events stream.

* ``event: status`` first, with ``{id, status, progress}``, and again when the run starts;
* ``event: progress`` while it runs, about every 20 ms of wall time:
  ``{id, progress, t_s, theta_hat: [θ̂1..θ̂4], thetaq_hat, z1, e_rad, q_rad, qd_rad, mode,
  mode_name}``;
* ``event: end`` once, with ``{id, status, progress, error, metrics}``; then the stream closes.

A client that connects to a finished run gets ``status`` and ``end`` at once. When the
server stops, open streams close without ``end`` (an ``EventSource`` reconnects by itself).
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterable, AsyncIterator, Callable, Generator, Mapping
from typing import Annotated, Any

from fastapi import APIRouter, Body, Depends, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import StreamingResponse
from fastapi.sse import EventSourceResponse, ServerSentEvent

from progvalve_server import series_stream, services
from progvalve_server.config import Settings
from progvalve_server.deps import HubDep, RepoDep, RunnerDep, SettingsDep
from progvalve_server.error_responses import responses
from progvalve_server.exceptions import ConflictError, NotFoundError
from progvalve_server.jobs import EventHub, end_event, progress_event
from progvalve_server.schemas import (
    RUN_EXAMPLES,
    RunCreated,
    RunOut,
    RunSummary,
    SeriesOut,
    run_config_schema,
    run_out,
    run_summary,
)
from progvalve_server.security import content_disposition
from progvalve_server.storage import Repository, RunRecord, RunStatus

router = APIRouter(prefix="/runs", tags=["runs"])

STREAM_RECHECK_S = 1.0
"""Without events for this long, the stream looks at the stored status again."""


async def existing_run(run_id: str, repo: RepoDep) -> RunRecord:
    """The run of the path, or 404 (a one-row read: done on the event loop)."""
    return repo.get_run(run_id)


RunDep = Annotated[RunRecord, Depends(existing_run)]
MAX_OFFSET = 1_000_000_000
"""Largest ``offset`` of the run list (SQLite integers are 64-bit)."""


@router.get("", response_model=list[RunSummary], summary="List runs, newest first")
def list_runs(
    repo: RepoDep,
    runner: RunnerDep,
    status: RunStatus | None = None,
    batch_id: str | None = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0, le=MAX_OFFSET)] = 0,
) -> list[RunSummary]:
    runs = repo.list_runs(status=status, batch_id=batch_id, limit=limit, offset=offset)
    engine = runner.engine_pending()
    return [run_summary(r, runner.live(r.id), engine) for r in runs]


@router.post(
    "",
    status_code=202,
    response_model=RunCreated,
    responses=responses(422, 429),
    summary="Start a run from a run config",
    description=(
        "The body is a run config; every field is optional and defaults to the reference "
        "case (the reference boom, trajectory and ARC controller). The run is queued and "
        "executes in the background; poll `GET /api/runs/{id}` or follow "
        "`GET /api/runs/{id}/events`. Invalid values get 422 with `detail[0].field` naming "
        "the field, e.g. `valves[2].gain_error`; `duration_s` is limited by the server "
        "(`PROGVALVE_MAX_DURATION_S`, 600 s by default). A full queue gets 429."
    ),
    openapi_extra={
        "requestBody": {"content": {"application/json": {"schema": run_config_schema()}}}
    },
)
def create_run(
    repo: RepoDep,
    runner: RunnerDep,
    settings: SettingsDep,
    config: Annotated[dict[str, Any], Body(openapi_examples=RUN_EXAMPLES)],
) -> RunCreated:
    rec = services.create_run(repo, runner, config, limits=services.run_limits(settings))
    return RunCreated(id=rec.id, status=rec.status)


@router.get(
    "/{run_id}",
    response_model=RunOut,
    responses=responses(404),
    summary="A run: status, progress, config, metrics, error, provenance",
)
async def get_run(run: RunDep, runner: RunnerDep) -> RunOut:
    return run_out(run, runner.live(run.id), runner.engine_pending())


@router.delete(
    "/{run_id}",
    status_code=204,
    responses=responses(404),
    summary="Delete a run and its series (a running run is cancelled first)",
)
def delete_run(run: RunDep, repo: RepoDep, runner: RunnerDep) -> Response:
    if not run.finished:
        runner.cancel(run.id)
    repo.delete_run(run.id)
    return Response(status_code=204)


@router.post(
    "/{run_id}/cancel",
    status_code=202,
    response_model=RunOut,
    responses=responses(404, 409),
    summary="Stop a queued or running run",
)
def cancel_run(run: RunDep, repo: RepoDep, runner: RunnerDep) -> RunOut:
    if run.finished:
        raise ConflictError(f"run {run.id!r} has already finished ({run.status})")
    runner.cancel(run.id)
    current = repo.get_run(run.id)
    return run_out(current, runner.live(run.id), runner.engine_pending())


FieldsQuery = Annotated[
    str | None,
    Query(
        description="Comma-separated series names (default: all), e.g. `t_s,e_rad,theta1_hat`.",
    ),
]
EveryQuery = Annotated[int, Query(ge=1, le=1_000_000, description="Keep every n-th sample.")]
SERIES_NOTE = (
    " Sized from the stored metadata first: more than 5,000,000 values get 422 before any "
    "data is read. The response is streamed one series at a time; a large one (over "
    "250,000 values) gets 503 with `Retry-After` while the server already sends as many as "
    "`PROGVALVE_MAX_LARGE_SERIES` allows."
)


async def _series_response(
    request: Request,
    run: RunRecord,
    repo: Repository,
    settings: Settings,
    fields: str | None,
    every: int,
    produce: Callable[[Repository, series_stream.SeriesRequest], Generator[bytes, None, None]],
    media_type: str,
    headers: dict[str, str] | None = None,
) -> StreamingResponse:
    req = await run_in_threadpool(series_stream.check_request, run, repo, fields, every)
    return series_stream.response(
        request.app.state, settings.max_large_series, req, produce(repo, req), media_type, headers
    )


@router.get(
    "/{run_id}/series",
    response_model=SeriesOut,
    responses=responses(404, 409, 422, 503),
    summary="Logged series as JSON columns",
    description="Columns of the logged series (SI units in the names)." + SERIES_NOTE,
)
async def get_series(
    request: Request,
    run: RunDep,
    repo: RepoDep,
    settings: SettingsDep,
    fields: FieldsQuery = None,
    every: EveryQuery = 1,
) -> StreamingResponse:
    return await _series_response(
        request, run, repo, settings, fields, every, series_stream.json_chunks, "application/json"
    )


@router.get(
    "/{run_id}/series.csv",
    response_class=Response,
    responses={
        200: {
            "content": {"text/csv": {}},
            "description": "One column per series, SI units in the column names",
        },
        **responses(404, 409, 422, 503),
    },
    summary="Logged series as CSV",
    description="One row per kept sample, one column per series." + SERIES_NOTE,
)
async def get_series_csv(
    request: Request,
    run: RunDep,
    repo: RepoDep,
    settings: SettingsDep,
    fields: FieldsQuery = None,
    every: EveryQuery = 1,
) -> StreamingResponse:
    return await _series_response(
        request,
        run,
        repo,
        settings,
        fields,
        every,
        series_stream.csv_chunks,
        "text/csv",
        {"Content-Disposition": content_disposition(f"{run.id}-series.csv")},
    )


def _status_event(run: RunRecord) -> ServerSentEvent:
    return ServerSentEvent(
        event="status", data={"id": run.id, "status": run.status, "progress": run.progress}
    )


@router.get(
    "/{run_id}/events",
    response_class=EventSourceResponse,
    responses=responses(404),
    summary="Live stream of a run (Server-Sent Events)",
    description=(
        "`event: status` ({id, status, progress}) first and when the run starts; "
        "`event: progress` ({id, progress, t_s, theta_hat[4], thetaq_hat, z1, e_rad, q_rad, "
        "qd_rad, mode, mode_name}) at about 50 Hz while it runs; one `event: end` ({id, "
        "status, progress, error, metrics}) when it finishes, then the stream closes."
    ),
)
async def run_events(run: RunDep, repo: RepoDep, hub: HubDep) -> AsyncIterable[ServerSentEvent]:
    async for ev in stream_run_events(run.id, repo, hub):
        yield ev


ProgressEnricher = Callable[[dict[str, Any], Mapping[str, float] | None], dict[str, Any]]
"""Adds fields to each ``progress`` event's data from the event's row of logged values (the
dashboard's stream adds the row)."""


async def stream_run_events(
    run_id: str, repo: Repository, hub: EventHub, enrich: ProgressEnricher | None = None
) -> AsyncIterator[ServerSentEvent]:
    """``status``, then ``progress`` events, then one ``end`` of a run, as published."""
    sub = hub.subscribe(run_id, asyncio.get_running_loop())
    try:
        # subscribed first, then read: an end published in between is queued, not lost
        current = await run_in_threadpool(_fresh, repo, run_id)
        if current is None:
            return
        yield _status_event(current)
        if current.finished:
            if current.final is not None:  # the last live values, for a run already over
                data = progress_event(
                    run_id, float(current.final["fraction"]), current.final["row"]
                )
                row = current.final["row"]
                yield ServerSentEvent(event="progress", data=enrich(data, row) if enrich else data)
            yield ServerSentEvent(event="end", data=end_event(current))
            return
        while True:
            try:
                ev = await asyncio.wait_for(sub.queue.get(), timeout=STREAM_RECHECK_S)
            except TimeoutError:
                current = await run_in_threadpool(_fresh, repo, run_id)
                if current is None:
                    return
                if current.finished:
                    yield ServerSentEvent(event="end", data=end_event(current))
                    return
                continue
            if ev.kind == "shutdown":
                return
            data = ev.data
            if enrich is not None and ev.kind == "progress":
                data = enrich(data, ev.row)
            yield ServerSentEvent(event=ev.kind, data=data)
            if ev.kind == "end":
                return
    finally:
        hub.unsubscribe(sub)


def _fresh(repo: Repository, run_id: str) -> RunRecord | None:
    try:
        return repo.get_run(run_id)
    except NotFoundError:
        return None
