"""Model validation: ``POST /api/validations`` replays a stored measured log through the valve
and chamber model (:func:`progvalve.validation.validate_log`) and answers with predicted
against measured chamber pressures and a fit per chamber.

The maps are a calibration's (its calibrated map per identified valve, the catalogue map for
the others) when ``calibration_id`` is given, a stored catalogue map for all five valves when
``flowmap_id`` is given, else the catalogue map of the log (its ``flowmap_id``, or the
library's default). The plant is the rig's chamber side
(:class:`progvalve.validation.ReplayPlant`): with the effective bulk modulus, entrained air,
leakage and sensor delay a calibration from a measured log fitted, else the nominal ones;
``profile: "ideal"`` replays through the ideal model instead. The replay of a 60 s log at
500 Hz takes well under a second, so the answer is synchronous and nothing is stored. The
answer says how the replay started (``initial_state``: the log's first sample). The replay's
kernel is compiled, or loaded from the cache, once per process: :func:`warm_up` does it at the
service's start (in the background) so that the first validation does not wait for it.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter
from pydantic import BaseModel, Field

from progvalve.errors import ConfigError
from progvalve.jsonsafe import finite
from progvalve.validation import (
    replay_description,
    replay_plant,
    replay_start,
    validate_log,
)
from progvalve.validation import warm_up as warm_up  # the service warms it at start
from progvalve_server.controller_export import calibration_maps, stored_flowmap
from progvalve_server.deps import RepoDep
from progvalve_server.error_responses import responses
from progvalve_server.exceptions import InvalidInputError
from progvalve_server.routers.measurements import measurement_series

router = APIRouter(prefix="/validations", tags=["validations"])


class ValidationIn(BaseModel):
    measurement_id: Annotated[str, Field(max_length=200, description="A stored measured log.")]
    calibration_id: str | None = Field(
        None, max_length=200, description="Use this calibration's maps; default the catalogue."
    )
    flowmap_id: str | None = Field(
        None,
        max_length=200,
        description="Or this stored catalogue map for every valve; default the log's map.",
    )
    profile: Literal["rig", "ideal"] = Field(
        "rig",
        description="`rig`: the rig's chamber side (valve lag, air, leakage, reliefs, voids) "
        "with the calibration's fitted plant where it has one; `ideal`: eq. (2)-(3) alone.",
    )
    every: int = Field(1, ge=1, le=100000, description="Thin the returned series.")


class InitialState(BaseModel):
    """Where the replay started: the log's first sample.

    See docs/calibration.md, §Model validation.
    """

    t_s: float = Field(description="Time of the log's first sample.")
    q_rad: float = Field(description="The logged angle there.")
    p1_pa: float = Field(description="P1 the model starts from: the measured one.")
    p2_pa: float = Field(description="P2 the model starts from: the measured one.")
    ps_pa: float | None = Field(description="The logged supply pressure there (rig; null: ideal).")
    method: str = Field(description="How the model's state was set from that sample, in words.")


class ValidationOut(BaseModel):
    measurement_id: str
    calibration_id: str | None
    maps: list[dict[str, Any]] = Field(description="Per valve: the map used and its source.")
    plant: dict[str, Any] = Field(
        description="The plant replayed: profile, β_e, air, leakage, sensor delay, valve lag "
        "and play (null: the nominal value), and `source` (`calibration` or `nominal`)."
    )
    n_samples: int
    fit_p1_pct: float | None = Field(description="100 (1 − ‖y − ŷ‖ / ‖y − mean y‖), head side.")
    fit_p2_pct: float | None = Field(description="The same for the rod side.")
    rmse_p1_pa: float
    rmse_p2_pa: float
    initial_state: InitialState
    fields: list[str]
    columns: dict[str, list[float | None]]


@router.post(
    "",
    response_model=ValidationOut,
    responses=responses(404, 409, 422),
    summary="Replay a measured log through the model: predicted vs measured chamber pressures",
)
def create_validation(body: ValidationIn, repo: RepoDep) -> ValidationOut:
    rec = repo.get_measurement(body.measurement_id)
    series = measurement_series(repo, rec.id)
    fitted: dict[str, float] | None = None
    if body.calibration_id is not None and body.flowmap_id is not None:
        raise InvalidInputError(
            ("body", "flowmap_id"), "give calibration_id or flowmap_id, not both"
        )
    if body.flowmap_id is not None and not repo.flowmap_exists(body.flowmap_id):
        raise InvalidInputError(("body", "flowmap_id"), f"unknown flow map {body.flowmap_id!r}")
    if body.calibration_id is not None:
        maps, sources = calibration_maps(repo, body.calibration_id)
        fitted = (repo.get_calibration(body.calibration_id).result or {}).get("plant")
    else:
        cat = stored_flowmap(repo, body.flowmap_id or rec.flowmap_id)
        maps, sources = [cat] * 5, ["catalogue"] * 5
    plant = replay_plant(body.profile, fitted)
    try:
        res = validate_log(series, maps, plant=plant)
    except ConfigError as exc:
        raise InvalidInputError(("body", "measurement_id"), exc.message, field=exc.field) from None
    cols = {k: finite(v[:: body.every].tolist()) for k, v in res.series.items()}
    return ValidationOut(
        measurement_id=rec.id,
        calibration_id=body.calibration_id,
        **replay_description(maps, sources, plant, fitted is not None),
        n_samples=int(res.t_s.size),
        fit_p1_pct=finite(res.fit_p1_pct),
        fit_p2_pct=finite(res.fit_p2_pct),
        rmse_p1_pa=res.rmse_p1_pa,
        rmse_p2_pa=res.rmse_p2_pa,
        initial_state=InitialState(**replay_start(res, series, plant)),
        fields=list(cols),
        columns=cols,
    )
