"""``GET /api/excitation.csv``: the excitation plan for valve calibration
(docs/calibration.md, §Excitation plan), in the units and at the rate asked for."""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, Query
from fastapi.responses import Response

from progvalve.excitation import (
    MAX_PLAN_RATE_HZ,
    MAX_PLAN_S,
    MIN_PLAN_RATE_HZ,
    MIN_PLAN_S,
    excitation_plan,
)

router = APIRouter(tags=["calibrations"])


@router.get(
    "/excitation.csv",
    response_class=Response,
    responses={200: {"content": {"text/csv": {}}, "description": "The plan as CSV"}},
    summary="Excitation plan (t_s, q_d_rad, qd_dot_rad_s, mode) on the reference boom, as CSV",
)
async def excitation_csv(
    duration_s: float = Query(40.0, ge=MIN_PLAN_S, le=MAX_PLAN_S, description="Plan length [s]"),
    rate_hz: float = Query(
        100.0,
        ge=MIN_PLAN_RATE_HZ,
        le=MAX_PLAN_RATE_HZ,
        allow_inf_nan=False,
        description="Samples per second",
    ),
    time_unit: Literal["s", "ms"] = Query("s", description="Unit of the time column"),
    angle_unit: Literal["rad", "deg", "m", "mm"] = Query(
        "rad", description="The reference as the angle, or the cylinder's pin-to-pin length"
    ),
) -> Response:
    plan = excitation_plan(duration_s, dt_s=1.0 / rate_hz)
    return Response(
        plan.to_csv(time=time_unit, angle=angle_unit),
        media_type="text/csv",
        headers={"Content-Disposition": 'attachment; filename="excitation.csv"'},
    )
