"""Batches: a sweep over run-config fields (cartesian product) sharing the run queue."""

from __future__ import annotations

import csv
import io
from typing import Annotated

from fastapi import APIRouter, Body, Response

from progvalve_server import services
from progvalve_server.deps import RepoDep, RunnerDep, SettingsDep
from progvalve_server.error_responses import responses
from progvalve_server.schemas import (
    BATCH_EXAMPLES,
    BatchCreate,
    BatchOut,
    BatchSummary,
    batch_out,
    batch_summary,
    batch_table,
    table_columns,
)
from progvalve_server.security import content_disposition, safe_cell
from progvalve_server.storage import BatchRun

router = APIRouter(prefix="/batches", tags=["batches"])


@router.post(
    "",
    status_code=202,
    response_model=BatchOut,
    responses=responses(422, 429),
    summary="Start a sweep",
    description=(
        "`base` is a run config shared by all runs; `sweep` maps config paths (`payload_kg`, "
        "`gains.k1`, `valves[2].gain_error`, ...) to lists of values. Every combination is "
        "validated before anything is stored (422 naming the path). The runs share the run "
        "queue; batches and single runs are served round robin. A batch may hold at most "
        "`PROGVALVE_MAX_BATCH_RUNS` runs (422), and 429 answers a batch that would overfill "
        "the queue."
    ),
)
def create_batch(
    body: Annotated[BatchCreate, Body(openapi_examples=BATCH_EXAMPLES)],
    repo: RepoDep,
    runner: RunnerDep,
    settings: SettingsDep,
) -> BatchOut:
    batch, runs = services.create_batch(
        repo,
        runner,
        body.base,
        list(body.sweep.items()),
        max_runs=settings.max_batch_runs,
        limits=services.run_limits(settings),
        name=body.name,
    )
    return batch_out(batch, [BatchRun.of(r) for r in runs])


@router.get("", response_model=list[BatchSummary], summary="List batches, newest first")
def list_batches(repo: RepoDep) -> list[BatchSummary]:
    batches = repo.list_batches()
    counts = repo.batch_counts([b.id for b in batches])
    return [batch_summary(b, counts[b.id]) for b in batches]


@router.get(
    "/{batch_id}",
    response_model=BatchOut,
    responses=responses(404),
    summary="Batch status (runs per state) and its metrics table",
)
def get_batch(batch_id: str, repo: RepoDep) -> BatchOut:
    batch = repo.get_batch(batch_id)
    return batch_out(batch, repo.batch_runs(batch_id))


@router.post(
    "/{batch_id}/cancel",
    status_code=202,
    response_model=BatchOut,
    responses=responses(404),
    summary="Cancel the batch's queued and running runs",
)
def cancel_batch(batch_id: str, repo: RepoDep, runner: RunnerDep) -> BatchOut:
    batch = repo.get_batch(batch_id)
    for run in repo.batch_runs(batch_id):
        if not run.finished:
            runner.cancel(run.id)
    return batch_out(batch, repo.batch_runs(batch_id))


@router.get(
    "/{batch_id}/table.csv",
    response_class=Response,
    responses={
        200: {"content": {"text/csv": {}}, "description": "The metrics table"},
        **responses(404),
    },
    summary="The metrics table as CSV",
)
def get_batch_table_csv(batch_id: str, repo: RepoDep) -> Response:
    batch = repo.get_batch(batch_id)
    rows = batch_table(batch, repo.batch_runs(batch_id))
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=table_columns(batch), lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: "" if v is None else safe_cell(v) for k, v in row.items()})
    return Response(
        content=buf.getvalue(),
        media_type="text/csv",
        headers={"Content-Disposition": content_disposition(f"{batch.id}-table.csv")},
    )
