"""``GET /api/excitation.csv``: the excitation plan for valve calibration
(docs/calibration.md, §Excitation plan)."""

from __future__ import annotations

from fastapi import APIRouter, Query
from fastapi.responses import Response

from progvalve.excitation import MAX_PLAN_S, MIN_PLAN_S, excitation_plan

router = APIRouter(tags=["calibrations"])


@router.get(
    "/excitation.csv",
    response_class=Response,
    responses={200: {"content": {"text/csv": {}}, "description": "The plan as CSV"}},
    summary="Excitation plan (t_s, q_d_rad, qd_dot_rad_s, mode) on the reference boom, as CSV",
)
async def excitation_csv(
    duration_s: float = Query(40.0, ge=MIN_PLAN_S, le=MAX_PLAN_S, description="Plan length [s]"),
) -> Response:
    plan = excitation_plan(duration_s)
    return Response(
        plan.to_csv(),
        media_type="text/csv",
        headers={"Content-Disposition": 'attachment; filename="excitation.csv"'},
    )
