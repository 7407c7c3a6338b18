"""Tunings: ``/api/tunings`` (start, list), ``/{id}``, ``/{id}/cancel`` and the deployable
parameter set ``/{id}/controller.json`` / ``/{id}/controller.h`` with the tuned gains.

A tuning searches the ARC gains of a scenario (bounded Powell on log-gains) against a cost of
tracking error, supply energy and command chattering, in a worker of the service's executor
(see :mod:`progvalve_server.tuning_jobs`); ``GET /api/tunings/{id}`` shows its progress while it
runs.
"""

from __future__ import annotations

import dataclasses
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Query, Request, Response
from pydantic import BaseModel, Field

from progvalve import RunConfig
from progvalve.deploy import controller_header
from progvalve.errors import ConfigError
from progvalve.tuning import MAX_MAX_FACTOR, MIN_MAX_FACTOR, CostWeights, check_tuning
from progvalve_server import services
from progvalve_server.controller_export import tuning_document
from progvalve_server.deps import RepoDep, SettingsDep
from progvalve_server.error_responses import responses
from progvalve_server.exceptions import InvalidInputError
from progvalve_server.schemas import JobCreated, TuningOut, tuning_out
from progvalve_server.security import content_disposition
from progvalve_server.sweeps import field_loc
from progvalve_server.tuning_jobs import TuningJobs

router = APIRouter(prefix="/tunings", tags=["tunings"])


async def get_tunings(request: Request) -> TuningJobs:
    jobs: TuningJobs = request.app.state.tunings
    return jobs


JobsDep = Annotated[TuningJobs, Depends(get_tunings)]


class TuningIn(BaseModel):
    scenario: dict[str, Any] = Field(default_factory=dict, description="A run config.")
    weights: dict[str, float] | None = Field(
        None, description="Cost weights: tracking, energy, chatter (defaults 1, 0.2, 0.2)."
    )
    max_evals: int = Field(40, ge=1, le=200, description="Most simulations of the search.")
    max_factor: float = Field(
        4.0,
        ge=MIN_MAX_FACTOR,
        le=MAX_MAX_FACTOR,
        allow_inf_nan=False,
        description="Gain bounds: default ×/÷ this.",
    )
    validate_on: dict[str, Any] | None = Field(
        None, description="A second run config on which the tuned gains are checked."
    )


@router.post(
    "",
    status_code=202,
    response_model=JobCreated,
    responses=responses(422, 429),
    summary="Tune the ARC gains of a scenario",
)
def create_tuning(body: TuningIn, jobs: JobsDep, settings: SettingsDep) -> JobCreated:
    _check_request(body)
    rec = jobs.create(
        body.scenario,
        body.weights,
        body.max_evals,
        body.max_factor,
        body.validate_on,
        max_duration_s=settings.max_duration_s,
        limits=services.run_limits(settings),
    )
    return JobCreated(id=rec.id, status=rec.status)


def _check_request(body: TuningIn) -> None:
    """422 for a request the search could not carry out (see :func:`check_tuning`).

    A scenario or weights that do not parse are left to :meth:`TuningJobs.create`,
    which names their field.
    """
    try:
        scenario: RunConfig | None = RunConfig.from_dict(body.scenario)
    except ConfigError:
        scenario = None
    known = {f.name for f in dataclasses.fields(CostWeights)}
    raw = body.weights or {}
    weights = CostWeights(**raw) if set(raw) <= known else None
    try:
        check_tuning(scenario, weights, body.max_factor)
    except ConfigError as exc:
        raise InvalidInputError(
            ("body", *field_loc(exc.field)), exc.message, field=exc.field
        ) from None


@router.get("", response_model=list[TuningOut], summary="List tunings, newest first")
def list_tunings(
    jobs: JobsDep, limit: Annotated[int, Query(ge=1, le=1000)] = 100
) -> list[TuningOut]:
    return [tuning_out(r) for r in jobs.list(limit)]


@router.get(
    "/{tuning_id}",
    response_model=TuningOut,
    responses=responses(404),
    summary="A tuning: progress and result",
)
def get_tuning(tuning_id: str, jobs: JobsDep) -> TuningOut:
    return tuning_out(jobs.get(tuning_id))


@router.post(
    "/{tuning_id}/cancel",
    status_code=202,
    response_model=TuningOut,
    responses=responses(404, 409),
    summary="Stop a tuning (its best gains so far are kept)",
)
def cancel_tuning(tuning_id: str, jobs: JobsDep) -> TuningOut:
    return tuning_out(jobs.cancel(tuning_id))


@router.get(
    "/{tuning_id}/controller.json",
    responses=responses(404, 409),
    summary="Deployable parameter set with the tuned gains",
)
def get_controller_json(tuning_id: str, repo: RepoDep) -> dict[str, Any]:
    return tuning_document(repo, tuning_id)


@router.get(
    "/{tuning_id}/controller.h",
    response_class=Response,
    responses={200: {"content": {"text/x-c": {}}}, **responses(404, 409)},
    summary="The deployable parameter set of a tuning as a C header",
)
def get_controller_h(tuning_id: str, repo: RepoDep) -> Response:
    return Response(
        content=controller_header(tuning_document(repo, tuning_id)),
        media_type="text/x-c",
        headers={"Content-Disposition": content_disposition(f"{tuning_id}-controller.h")},
    )
