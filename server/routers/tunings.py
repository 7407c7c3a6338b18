"""Tunings: ``/api/tunings`` (start, list), ``/{id}`` and ``/{id}/cancel``.

A tuning searches the ARC gains of a scenario (bounded Powell on log-gains) against a cost of
tracking error, supply energy and command chattering, in a background thread of the service
(see :mod:`server.analysis`); ``GET /api/tunings/{id}`` shows its progress while it runs.
"""

from __future__ import annotations

import dataclasses
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Query
from pydantic import BaseModel, Field

from progvalve import RunConfig
from progvalve.errors import ConfigError
from progvalve.tuning import MAX_MAX_FACTOR, MIN_MAX_FACTOR, CostWeights, check_tuning
from server import analysis
from server.deps import RepoDep, SettingsDep
from server.error_responses import responses
from server.exceptions import InvalidInputError
from server.routers.calibrations import JobCreated
from server.sweeps import field_loc

router = APIRouter(prefix="/tunings", tags=["tunings"])
StoreDep = Annotated[analysis.AnalysisStore, Depends(analysis.get_store)]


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
def create_tuning(
    body: TuningIn, repo: RepoDep, store: StoreDep, settings: SettingsDep
) -> JobCreated:
    _check_request(body)
    out = analysis.create_tuning(
        store,
        repo,
        body.scenario,
        body.weights,
        body.max_evals,
        body.max_factor,
        body.validate_on,
        max_duration_s=settings.max_duration_s,
    )
    return JobCreated(**out)


def _check_request(body: TuningIn) -> None:
    """422 for a request the search could not carry out (see :func:`check_tuning`).

    A scenario or weights that do not parse are left to :func:`analysis.create_tuning`,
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


@router.get("", summary="List tunings, newest first")
def list_tunings(
    store: StoreDep, limit: Annotated[int, Query(ge=1, le=1000)] = 100
) -> list[dict[str, Any]]:
    return [analysis.tuning_out(r) for r in store.list("tunings", limit)]


@router.get("/{tuning_id}", responses=responses(404), summary="A tuning: progress and result")
def get_tuning(tuning_id: str, store: StoreDep) -> dict[str, Any]:
    return analysis.tuning_out(store.get("tunings", tuning_id, "tuning"))


@router.post(
    "/{tuning_id}/cancel",
    status_code=202,
    responses=responses(404, 409),
    summary="Stop a tuning (its best gains so far are kept)",
)
def cancel_tuning(tuning_id: str, store: StoreDep) -> dict[str, Any]:
    return analysis.cancel_tuning(store, tuning_id)
