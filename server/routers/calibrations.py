"""Calibrations: ``/api/calibrations`` (start, list), ``/{id}``, ``/{id}/amplifier.csv`` and the
deployable parameter set ``/{id}/controller.json`` / ``/{id}/controller.h``.

A calibration fits per-valve gain errors and deadband shifts to stored runs (logged at every
sample) or to stored measured logs of one machine, fitted together, stores one calibrated flow
map per identified valve and derives amplifier settings.
It runs in a worker of the service's executor (see :mod:`progvalve_server.calibration_jobs`).
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, Query, Request, Response
from pydantic import BaseModel, Field

from progvalve.deploy import controller_header
from progvalve.valves import RIG_HYSTERESIS_PCT, RIG_LAG_S
from progvalve_server.calibration_jobs import CalibrationJobs
from progvalve_server.controller_export import calibration_document
from progvalve_server.deps import RepoDep
from progvalve_server.error_responses import responses
from progvalve_server.schemas import CalibrationOut, JobCreated, calibration_out
from progvalve_server.security import content_disposition

router = APIRouter(prefix="/calibrations", tags=["calibrations"])


async def get_calibrations(request: Request) -> CalibrationJobs:
    jobs: CalibrationJobs = request.app.state.calibrations
    return jobs


JobsDep = Annotated[CalibrationJobs, Depends(get_calibrations)]


MAX_LOGS = 10
"""Most measured logs one calibration fits together (each up to the upload limit)."""


class CalibrationIn(BaseModel):
    run_ids: list[Annotated[str, Field(max_length=200)]] = Field(
        default_factory=list,
        max_length=50,
        description="Stored, finished runs (log_every = 1).",
    )
    measurement_ids: list[Annotated[str, Field(max_length=200)]] = Field(
        default_factory=list,
        max_length=MAX_LOGS,
        description="Or stored measured logs of one machine, fitted together (instead of "
        "run_ids): one set of valves and plant parameters, each log with its own windows.",
    )
    lag_s: float = Field(
        RIG_LAG_S, ge=0.0, le=1.0, allow_inf_nan=False, description="Valve lag of a measured log."
    )
    hysteresis_pct: float = Field(
        RIG_HYSTERESIS_PCT,
        ge=0.0,
        le=50.0,
        allow_inf_nan=False,
        description="Valve play (full width) of a measured log.",
    )
    flowmap_id: str | None = Field(
        None, max_length=200, description="Catalogue map; default: the map of the runs."
    )
    max_current_ma: float | None = Field(
        None, gt=0.0, le=1e5, allow_inf_nan=False, description="Coil current at 100 %."
    )


@router.post(
    "",
    status_code=202,
    response_model=JobCreated,
    responses=responses(404, 409, 422, 429),
    summary="Calibrate the five valves from stored runs or stored measured logs",
)
def create_calibration(body: CalibrationIn, jobs: JobsDep) -> JobCreated:
    rec = jobs.create(
        body.run_ids,
        body.flowmap_id,
        body.max_current_ma,
        body.measurement_ids,
        body.lag_s,
        body.hysteresis_pct,
    )
    return JobCreated(id=rec.id, status=rec.status)


@router.get("", response_model=list[CalibrationOut], summary="List calibrations, newest first")
def list_calibrations(
    jobs: JobsDep, limit: Annotated[int, Query(ge=1, le=1000)] = 100
) -> list[CalibrationOut]:
    return [calibration_out(r) for r in jobs.list(limit)]


@router.get(
    "/{calibration_id}",
    response_model=CalibrationOut,
    responses=responses(404),
    summary="A calibration: status, per-valve estimates, calibrated map ids, amplifier settings",
)
def get_calibration(calibration_id: str, jobs: JobsDep) -> CalibrationOut:
    return calibration_out(jobs.get(calibration_id))


@router.get(
    "/{calibration_id}/amplifier.csv",
    response_class=Response,
    responses={200: {"content": {"text/csv": {}}}, **responses(404, 409)},
    summary="Amplifier settings of the five valves as CSV",
)
def get_amplifier_csv(calibration_id: str, jobs: JobsDep) -> Response:
    return Response(
        content=jobs.amplifier_csv(calibration_id),
        media_type="text/csv",
        headers={"Content-Disposition": content_disposition(f"{calibration_id}-amplifier.csv")},
    )


@router.get(
    "/{calibration_id}/controller.json",
    responses=responses(404, 409),
    summary="Deployable parameter set: calibrated maps, amplifier settings, gains, bounds",
)
def get_controller_json(calibration_id: str, repo: RepoDep) -> dict[str, Any]:
    return calibration_document(repo, calibration_id)


@router.get(
    "/{calibration_id}/controller.h",
    response_class=Response,
    responses={200: {"content": {"text/x-c": {}}}, **responses(404, 409)},
    summary="The deployable parameter set as a C header",
)
def get_controller_h(calibration_id: str, repo: RepoDep) -> Response:
    return Response(
        content=controller_header(calibration_document(repo, calibration_id)),
        media_type="text/x-c",
        headers={"Content-Disposition": content_disposition(f"{calibration_id}-controller.h")},
    )
