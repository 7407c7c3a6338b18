"""Calibrations: ``/api/calibrations`` (start, list), ``/{id}`` and ``/{id}/amplifier.csv``.

A calibration fits per-valve gain errors and deadband shifts to stored runs (logged at every
sample), stores one calibrated flow map per identified valve and derives amplifier settings.
It runs in a background thread of the service (see :mod:`server.analysis`).
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, Query, Response
from pydantic import BaseModel, Field

from server import analysis
from server.deps import RepoDep, SettingsDep
from server.error_responses import responses
from server.exceptions import ConflictError
from server.security import content_disposition

router = APIRouter(prefix="/calibrations", tags=["calibrations"])
StoreDep = Annotated[analysis.AnalysisStore, Depends(analysis.get_store)]


class CalibrationIn(BaseModel):
    run_ids: list[Annotated[str, Field(max_length=200)]] = Field(
        min_length=1, max_length=50, description="Stored, finished runs (log_every = 1)."
    )
    flowmap_id: str | None = Field(
        None, max_length=200, description="Catalogue map; default: the map of the runs."
    )
    max_current_ma: float | None = Field(
        None, gt=0.0, le=1e5, allow_inf_nan=False, description="Coil current at 100 %."
    )


class JobCreated(BaseModel):
    id: str
    status: str


@router.post(
    "",
    status_code=202,
    response_model=JobCreated,
    responses=responses(404, 409, 422, 429),
    summary="Calibrate the five valves from stored runs",
)
def create_calibration(
    body: CalibrationIn, repo: RepoDep, store: StoreDep, settings: SettingsDep
) -> JobCreated:
    out = analysis.create_calibration(
        store,
        repo,
        body.run_ids,
        body.flowmap_id,
        body.max_current_ma,
        max_upload_bytes=settings.max_upload_bytes,
    )
    return JobCreated(**out)


@router.get("", summary="List calibrations, newest first")
def list_calibrations(
    store: StoreDep, limit: Annotated[int, Query(ge=1, le=1000)] = 100
) -> list[dict[str, Any]]:
    return [analysis.calibration_out(r) for r in store.list("calibrations", limit)]


@router.get(
    "/{calibration_id}",
    responses=responses(404),
    summary="A calibration: status, per-valve estimates, calibrated map ids, amplifier settings",
)
def get_calibration(calibration_id: str, store: StoreDep) -> dict[str, Any]:
    return analysis.calibration_out(store.get("calibrations", calibration_id, "calibration"))


@router.get(
    "/{calibration_id}/amplifier.csv",
    response_class=Response,
    responses={200: {"content": {"text/csv": {}}}, **responses(404, 409)},
    summary="Amplifier settings of the five valves as CSV",
)
def get_amplifier_csv(calibration_id: str, store: StoreDep) -> Response:
    rec = store.get("calibrations", calibration_id, "calibration")
    if rec["status"] != "done":
        raise ConflictError(f"calibration {calibration_id!r} is {rec['status']}")
    return Response(
        content=rec["result"]["amplifier_csv"],
        media_type="text/csv",
        headers={"Content-Disposition": content_disposition(f"{calibration_id}-amplifier.csv")},
    )
