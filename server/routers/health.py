"""``GET /api/health``."""

from __future__ import annotations

from fastapi import APIRouter

import progvalve
from server.schemas import Health

router = APIRouter(tags=["health"])


@router.get("/health", response_model=Health, summary="Liveness and version")
async def health() -> Health:
    return Health(status="ok", version=progvalve.__version__)
