"""``GET /api/health``."""

from __future__ import annotations

from fastapi import APIRouter

import progvalve
from progvalve_server.deps import RunnerDep, SettingsDep
from progvalve_server.schemas import EngineStatus, Health, Limits

router = APIRouter(tags=["health"])


@router.get(
    "/health",
    response_model=Health,
    summary="Liveness, version, whether writes need a token, the limits, the compiled engine",
)
async def health(settings: SettingsDep, runner: RunnerDep) -> Health:
    engine = runner.engine_state()
    return Health(
        status="ok",
        version=progvalve.__version__,
        auth=settings.token is not None,
        limits=Limits(
            max_upload_bytes=settings.max_upload_bytes,
            max_log_bytes=settings.max_log_bytes,
            max_chart_bytes=settings.max_chart_bytes,
            max_duration_s=settings.max_duration_s,
            max_batch_runs=settings.max_batch_runs,
            max_queued=settings.max_queued,
        ),
        engine=None if engine is None else EngineStatus.model_validate(engine),
    )
