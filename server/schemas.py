"""Wire schemas of the HTTP API (pydantic), and the one place that converts to them.

The run config itself is not redeclared here: its schema is generated from the domain's
:class:`progvalve.RunConfig` dataclass (so the defaults shown in the OpenAPI document are the
library's), and :meth:`RunConfig.from_dict` validates it, naming the offending field.
"""

from __future__ import annotations

import logging
from datetime import datetime
from typing import Any, Literal

import pydantic
from pydantic import BaseModel, ConfigDict, Field

from progvalve import RunConfig
from progvalve.jsonsafe import finite
from progvalve.units import M3_S_PER_LPM, PA_PER_BAR
from progvalve.vocabulary import fig3_valve_errors, run_label
from progvalve_server.jobs import LiveProgress, progress_event
from progvalve_server.measurement_store import MeasurementRecord
from progvalve_server.storage import (
    RUN_STATUSES,
    BatchRecord,
    BatchRun,
    CalibrationRecord,
    FlowMapRecord,
    JobStatus,
    RunRecord,
    RunStatus,
    TuningRecord,
)

log = logging.getLogger("progvalve.server")

BatchState = Literal["queued", "running", "done"]
SCALAR_METRICS = (
    "e_max_rad",
    "e_final_rad",
    "e_rms_rad",
    "energy_j",
    "pump_volume_m3",
    "duration_s",
)
"""Metrics listed as columns of a batch table (the nested θ entries are left out)."""


def run_config_schema() -> dict[str, Any]:
    """JSON schema of the run config, generated from the domain dataclass."""
    try:
        schema = pydantic.TypeAdapter(RunConfig).json_schema(
            ref_template="#/components/schemas/{model}"
        )
    except Exception:  # a field type pydantic cannot describe: document a plain object
        log.warning("could not generate the run-config schema", exc_info=True)
        return {"type": "object", "title": "RunConfig"}
    schema.pop("$defs", None)
    schema["additionalProperties"] = False  # from_dict refuses unknown fields
    schema.setdefault("properties", {})["name"] = NAME_SCHEMA
    schema["properties"]["valve_flowmap_ids"] = VALVE_FLOWMAP_IDS_SCHEMA
    return schema


NAME_SCHEMA: dict[str, Any] = {
    "anyOf": [{"type": "string", "maxLength": 200}, {"type": "null"}],
    "default": None,
    "title": "Name",
    "description": "Optional label of the run (not part of the simulation); at most 200 "
    "printable characters.",
}


VALVE_FLOWMAP_IDS_SCHEMA: dict[str, Any] = {
    "title": "Valve Flowmap Ids",
    "description": "The map the controller believes for each of the five valves (e.g. the "
    "calibrated maps of a calibration's flowmap_ids); null = the catalogue map. The true "
    "valves keep the catalogue map. A run field of the service, not of the library's config.",
    "anyOf": [
        {
            "type": "array",
            "items": {"anyOf": [{"type": "string"}, {"type": "null"}]},
            "minItems": 5,
            "maxItems": 5,
        },
        {"type": "null"},
    ],
    "default": None,
}


def run_config_defs() -> dict[str, Any]:
    """The component schemas the run-config schema refers to."""
    try:
        schema = pydantic.TypeAdapter(RunConfig).json_schema(
            ref_template="#/components/schemas/{model}"
        )
    except Exception:
        return {}
    defs: dict[str, Any] = schema.get("$defs", {})
    return defs


RUN_EXAMPLES: dict[str, dict[str, Any]] = {
    "arc_payload": {
        "summary": "ARC with a 25 kg payload, 4 s",
        "value": {"controller": "arc", "payload_kg": 25, "duration_s": 4},
    },
    "drc_valve_errors": {
        "summary": "DRC with the paper's Fig. 3 valve errors",
        "value": {
            "controller": "drc",
            "duration_s": 4,
            "valves": fig3_valve_errors(),
        },
    },
    "defaults": {"summary": "The reference run (12 s, all defaults)", "value": {}},
}

BATCH_EXAMPLES: dict[str, dict[str, Any]] = {
    "payload_controller_gain": {
        "summary": "payload × controller × valve-3 gain error (8 runs of 4 s)",
        "value": {
            "base": {"duration_s": 4},
            "sweep": {
                "payload_kg": [0, 25],
                "controller": ["arc", "drc"],
                "valves[2].gain_error": [0.0, 0.1],
            },
        },
    },
}


class Limits(BaseModel):
    """The server's resource limits (its settings), for clients that check before sending."""

    max_upload_bytes: int = Field(description="Largest flow-map CSV (bytes); larger → 413.")
    max_log_bytes: int = Field(description="Largest measured-log CSV (bytes); larger → 413.")
    max_chart_bytes: int = Field(
        0, description="Largest chart file, PDF or image (bytes); larger → 413."
    )
    max_duration_s: float = Field(description="Longest `duration_s` of a run (s); more → 422.")
    max_batch_runs: int = Field(description="Most runs in one batch; more → 422.")
    max_queued: int = Field(description="Most queued runs; a request beyond it → 429.")


class EngineStatus(BaseModel):
    """The build of the workers' compiled engine (docs/service/operations.md, §Cold start)."""

    state: Literal["missing", "compiling", "ready", "failed", "interrupted"] = Field(
        description="`compiling` on a fresh install or after an upgrade, `ready` once every "
        "kernel is compiled and cached; `failed` with `error`; `interrupted`: its process "
        "ended unfinished (the service starts it again)."
    )
    ready_for_runs: bool = Field(
        description="Runs are compiled. Before, they go on the uncompiled engine: the same "
        "results, more slowly."
    )
    kernels_done: int = Field(description="Kernels compiled (or loaded) so far.")
    kernels_total: int = Field(description="Kernels the engine compiles (0 before it starts).")
    parts_ready: list[str] = Field(description="Parts built: `runs`, then `others`.")
    elapsed_s: float = Field(description="Seconds since the build started.")
    expected_s: float | None = Field(
        None, description="How long the last build on this machine took (null: none yet)."
    )
    kernel: str | None = Field(None, description="The kernel being compiled.")
    error: str | None = None
    message: str = Field(description="What the build is doing, for people.")


class Health(BaseModel):
    status: Literal["ok"] = "ok"
    version: str
    auth: bool = Field(
        False,
        description="True when mutating requests (POST, PUT, PATCH, DELETE under /api) need "
        "`Authorization: Bearer <token>`; ask the user for the token once and send it.",
    )
    limits: Limits | None = None
    engine: EngineStatus | None = Field(
        None,
        description="The workers' compiled engine: compiling (with progress) or ready; null "
        "when a Dask cluster runs the work.",
    )


class FlowMapSummary(BaseModel):
    """A stored flow map without its grid."""

    id: str
    name: str
    sha256: str = Field(description="SHA-256 of the original CSV bytes.")
    source: Literal["upload", "default", "chart"] = Field(
        description="`upload`: a CSV; `default`: shipped; `chart`: digitised from a chart "
        "(its CSV is the one the chart made; `provenance` in the detail)."
    )
    kind: Literal["catalogue", "calibrated"] = Field(
        "catalogue",
        description="`catalogue`: a manufacturer's map (uploaded or shipped); `calibrated`: "
        "estimated from logged runs by a calibration.",
    )
    created_at: datetime
    size_bytes: int
    n_dp: int = Field(description="Number of pressure-drop curves.")
    n_u: int = Field(description="Number of commands per curve.")
    max_current_ma: float | None = None
    warnings: list[str]


class FlowMapGrid(BaseModel):
    """The parsed grid: ``q[i][j]`` is the flow at ``dp[i]`` and ``command_pct[j]``."""

    command_pct: list[float]
    dp_pa: list[float]
    dp_bar: list[float]
    q_m3_s: list[list[float]]
    q_lpm: list[list[float]]
    cracking_pct: list[float] = Field(description="Per curve: last command with zero flow.")


class ChartCurveRead(BaseModel):
    """What one curve of a chart gave: its points on the page and their values."""

    index: int = Field(description="Position of the curve in `spec.curves`.")
    held_at: str = Field(description="E.g. `Δp 14 bar`.")
    label: str | None = None
    color: str = Field(description="The colour traced, `#rrggbb`.")
    method: Literal["vector", "raster", "tracked"] = Field(
        description="`vector`: the vertices of the curve's path; `raster`: the weighted "
        "centre of each column; `tracked`: a raster line followed from the pick point."
    )
    n_points: int = Field(description="Points read (before any thinning of `page_xy`).")
    page_xy: list[list[float]] = Field(
        description="Page positions [x, y] (from the top-left corner, y downwards)."
    )
    x: list[float] = Field(description="Their x values, in `spec.x.unit`.")
    y: list[float] = Field(description="Their y values (flow), in `spec.y.unit`.")
    columns: int = Field(0, description="Raster: columns the curve spans.")
    columns_without_trace: int = Field(0, description="Raster: of them, columns without a trace.")
    gaps: list[list[float]] = Field(
        default_factory=list, description="Raster: the longest gaps, as page x ranges."
    )
    marks: int = Field(0, description="Other pieces of the colour left out (legend, labels).")


class ChartProvenance(BaseModel):
    """Where a map digitised from a chart came from, and what was read off it."""

    file_sha256: str = Field(description="SHA-256 of the chart file.")
    file_type: Literal["pdf", "png", "jpeg"]
    page: int
    n_pages: int
    page_size: list[float] = Field(description="Width and height in page units.")
    page_unit: Literal["pt", "px"] = Field(description="PDF points, or image pixels.")
    mode: Literal["vector", "raster"] = Field(description="How the page was read.")
    dpi: float | None = Field(description="Rendering of a PDF page read as a raster.")
    spec: dict[str, Any] = Field(description="The chart spec as sent.")
    x_grid: list[float] = Field(description="The resampled x values, in `spec.x.unit`.")
    curves: list[ChartCurveRead]


class FlowMapDetail(FlowMapSummary):
    comments: list[str]
    grid: FlowMapGrid
    provenance: ChartProvenance | None = Field(
        None, description="Of a map digitised from a chart (source `chart`); else null."
    )


class ChartPreview(BaseModel):
    """The map a chart makes, not stored (`dry_run`)."""

    name: str
    dry_run: Literal[True] = True
    n_dp: int
    n_u: int
    warnings: list[str]
    comments: list[str]
    grid: FlowMapGrid
    provenance: ChartProvenance


class Provenance(BaseModel):
    """What is needed to re-run exactly: the map's bytes, the library version, the seed."""

    flowmap_id: str | None
    flowmap_sha256: str
    progvalve_version: str
    seed: int


class RunCreated(BaseModel):
    id: str
    status: RunStatus


class RunSummary(BaseModel):
    id: str
    name: str | None = Field(None, description="The name given when the run was created.")
    label: str = Field(
        description="Default label: controller, payload, map, valve errors, profile, "
        "calibrated maps (a client adds the time)."
    )
    status: RunStatus
    progress: float = Field(ge=0.0, le=1.0)
    controller: str
    payload_kg: float
    flowmap_id: str | None
    batch_id: str | None
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    error: str | None
    metrics: dict[str, Any] | None
    engine: EngineStatus | None = Field(
        None,
        description="While the run is queued or running and the compiled engine is still "
        "being built: how far it has got (the run goes on uncompiled meanwhile); else null.",
    )


class RunOut(RunSummary):
    """A run: status, progress, the full config, metrics and provenance."""

    config: dict[str, Any]
    valve_flowmap_ids: list[str | None] | None = Field(
        None,
        description="The stored map the controller believed for each valve, as given when the "
        "run was created (null: the catalogue map); null when none was given.",
    )
    wall_s: float | None = Field(description="Seconds the worker spent on the run.")
    waited_s: float | None = Field(
        None,
        description="Seconds from the run's creation to its end: what its user waited "
        "(queue, engine build and run); null while it is active.",
    )
    provenance: Provenance
    live: dict[str, Any] | None = Field(
        None, description="Latest live values (t_s, θ̂, z1, mode) while running."
    )
    attempts: int = Field(0, description="How many times a worker started the run.")
    note: str | None = Field(
        None,
        description="The run's history besides its status, e.g. queued again after the "
        "service stopped during it.",
    )


class SeriesOut(BaseModel):
    """Logged series as columns; names carry their SI unit
    (docs/model/simulation.md, §Simulation)."""

    id: str
    every: int
    length: int
    fields: list[str]
    columns: dict[str, list[float | None]]


class MeasurementSummary(BaseModel):
    """A stored measured log without its series (docs/calibration.md, §Measured logs)."""

    id: str
    name: str
    sha256: str = Field(description="SHA-256 of the uploaded file's bytes.")
    size_bytes: int
    created_at: datetime
    flowmap_id: str | None = Field(description="The catalogue map of the rig's valves.")
    max_current_ma: float | None = None
    n_rows: int
    duration_s: float = Field(description="Time from the first to the last sample.")
    sample_rate_hz: float = Field(description="1 / the median sampling interval.")
    uniform: bool = Field(description="Every interval within 1 % of the median.")
    has_mode: bool = Field(description="The log gives the working mode per sample.")
    warnings: list[str]


class MeasurementDetail(MeasurementSummary):
    """A measured log's metadata: columns, where each series came from, ranges."""

    dt_min_s: float
    dt_max_s: float
    columns: list[str] = Field(description="The file's columns that were read, as written.")
    sources: dict[str, str] = Field(
        description="Per SI series, the file column it came from, or `default` (the boom's "
        "supply or tank pressure)."
    )
    ranges: dict[str, list[float]] = Field(description="[min, max] of each SI series.")
    fields: list[str] = Field(description="The SI series served by `/series`.")
    comments: list[str]
    ignored_columns: list[str]
    format: str = Field(
        "csv", description="The file's format: csv, mat5, mat73, hdf5, parquet, tdms or mdf."
    )
    channel_map: dict[str, str] = Field(
        default_factory=dict,
        description="The channel map the file was read with (project name → the log's own "
        "name), as given; `sources` says where each series came from.",
    )
    practice: dict[str, Any] | None = Field(
        None,
        description="A practice log (POST /api/measurements/practice): what made it, with "
        "`valves`, the true valves a calibration of it should find; null for an upload.",
    )


class LogChannelOut(BaseModel):
    """One column or channel of a log file."""

    name: str = Field(description="Its name in the file (`group/channel`, `rig/p1_bar`, …).")
    n_samples: int
    unit: str | None = Field(description="The unit the file gives it, if any.")
    time_base: str | None = Field(
        description="Its own time base (TDMS waveform, MDF channel group), if any."
    )
    text: bool = Field(description="Text samples (such as a mode's names).")


class LogChannelsOut(BaseModel):
    """What a log file holds (docs/calibration.md, §Channel maps)."""

    format: str
    format_name: str
    channels: list[LogChannelOut]
    n_channels: int = Field(description="All the file's channels (the list stops at 2000).")
    guess: dict[str, str] = Field(
        description="A guessed `channels` map: project name with its unit → channel name."
    )


class BatchCreate(BaseModel):
    """A sweep: every combination of the listed values applied to ``base``."""

    model_config = ConfigDict(
        json_schema_extra={"examples": [BATCH_EXAMPLES["payload_controller_gain"]["value"]]}
    )

    name: str | None = Field(None, max_length=200, description="Optional label of the batch.")
    base: dict[str, Any] = Field(default_factory=dict, description="Run config shared by all runs.")
    sweep: dict[str, list[Any]] = Field(
        default_factory=dict,
        description="Config path → values, e.g. payload_kg, gains.k1, valves[2].gain_error.",
    )


class BatchSummary(BaseModel):
    id: str
    name: str | None = None
    created_at: datetime
    n_runs: int
    status: BatchState = Field(description="done once no run is queued or running.")
    counts: dict[str, int] = Field(description="Runs per state.")


class BatchOut(BatchSummary):
    base: dict[str, Any]
    sweep: dict[str, list[Any]]
    run_ids: list[str]
    table: list[dict[str, Any]] = Field(
        description="One row per run: run_id, status, the swept values, metrics and error."
    )


# -------------------------------------------------------------------------- conversions


def measurement_summary(rec: MeasurementRecord) -> MeasurementSummary:
    m = rec.meta
    return MeasurementSummary(
        id=rec.id,
        name=rec.name,
        sha256=rec.sha256,
        size_bytes=rec.size_bytes,
        created_at=datetime.fromisoformat(rec.created_at),
        flowmap_id=rec.flowmap_id,
        max_current_ma=rec.max_current_ma,
        n_rows=m["n_rows"],
        duration_s=m["duration_s"],
        sample_rate_hz=m["sample_rate_hz"],
        uniform=m["uniform"],
        has_mode=m["has_mode"],
        warnings=m["warnings"],
    )


def measurement_detail(rec: MeasurementRecord) -> MeasurementDetail:
    m = rec.meta
    return MeasurementDetail(
        **measurement_summary(rec).model_dump(),
        dt_min_s=m["dt_min_s"],
        dt_max_s=m["dt_max_s"],
        columns=m["columns"],
        sources=m["sources"],
        ranges=m["ranges"],
        fields=m["fields"],
        comments=m["comments"],
        ignored_columns=m["ignored_columns"],
        format=m.get("format", "csv"),
        channel_map=m.get("channel_map", {}),
        practice=m.get("practice"),
    )


def flowmap_summary(rec: FlowMapRecord) -> FlowMapSummary:
    grid = rec.grid
    return FlowMapSummary(
        id=rec.id,
        name=rec.name,
        sha256=rec.sha256,
        source=rec.source,
        kind=rec.kind,
        created_at=datetime.fromisoformat(rec.created_at),
        size_bytes=rec.size_bytes,
        n_dp=len(grid["dp_pa"]),
        n_u=len(grid["command_pct"]),
        max_current_ma=rec.max_current_ma,
        warnings=list(rec.warnings),
    )


def flowmap_grid(g: dict[str, Any]) -> FlowMapGrid:
    """The wire form of a stored grid (SI arrays), with bar and L/min beside."""
    return FlowMapGrid(
        command_pct=g["command_pct"],
        dp_pa=g["dp_pa"],
        dp_bar=[p / PA_PER_BAR for p in g["dp_pa"]],
        q_m3_s=g["q_m3_s"],
        q_lpm=[[q / M3_S_PER_LPM for q in row] for row in g["q_m3_s"]],
        cracking_pct=g["cracking_pct"],
    )


def flowmap_detail(rec: FlowMapRecord) -> FlowMapDetail:
    provenance = None if rec.provenance is None else ChartProvenance.model_validate(rec.provenance)
    return FlowMapDetail(
        **flowmap_summary(rec).model_dump(),
        comments=list(rec.comments),
        grid=flowmap_grid(rec.grid),
        provenance=provenance,
    )


def _ts(value: str | None) -> datetime | None:
    return None if value is None else datetime.fromisoformat(value)


def run_summary(
    rec: RunRecord, live: LiveProgress | None = None, engine: dict[str, Any] | None = None
) -> RunSummary:
    """``engine``: the build of the compiled engine while runs are not compiled yet
    (:meth:`~progvalve_server.jobs.JobRunner.engine_pending`), shown on active runs."""
    return RunSummary(**_summary_fields(rec, live, engine))


def _summary_fields(
    rec: RunRecord, live: LiveProgress | None, engine: dict[str, Any] | None = None
) -> dict[str, Any]:
    progress = rec.progress
    if live is not None and rec.status == "running":
        progress = live.fraction
    return {
        "id": rec.id,
        "name": rec.name,
        "label": rec.label or run_label(rec.run_config),
        "status": rec.status,
        "progress": min(max(progress, 0.0), 1.0),
        "controller": rec.run_config.controller,
        "payload_kg": rec.run_config.payload_kg,
        "flowmap_id": rec.flowmap_id,
        "batch_id": rec.batch_id,
        "created_at": _ts(rec.created_at),
        "started_at": _ts(rec.started_at),
        "finished_at": _ts(rec.finished_at),
        "error": rec.error,
        "metrics": finite(rec.metrics),
        "engine": engine if engine is not None and not rec.finished else None,
    }


def waited_s(rec: RunRecord) -> float | None:
    """Seconds from the run's creation to its end (queue, engine build and run)."""
    created, finished = _ts(rec.created_at), _ts(rec.finished_at)
    if created is None or finished is None:
        return None
    return max((finished - created).total_seconds(), 0.0)


def run_out(
    rec: RunRecord, live: LiveProgress | None = None, engine: dict[str, Any] | None = None
) -> RunOut:
    live_values = None
    if live is not None and rec.status == "running":
        live_values = progress_event(rec.id, live.fraction, live.row)
    return RunOut(
        **_summary_fields(rec, live, engine),
        waited_s=waited_s(rec),
        config=rec.config,
        valve_flowmap_ids=None if rec.valve_flowmap_ids is None else list(rec.valve_flowmap_ids),
        wall_s=rec.wall_s,
        live=live_values,
        attempts=rec.attempts,
        note=rec.note,
        provenance=Provenance(
            flowmap_id=rec.flowmap_id,
            flowmap_sha256=rec.flowmap_sha256,
            progvalve_version=rec.progvalve_version,
            seed=rec.seed,
        ),
    )


def batch_state(counts: dict[str, int]) -> BatchState:
    active = counts.get("queued", 0) + counts.get("running", 0)
    if active == 0:
        return "done"
    if counts.get("queued", 0) == sum(counts.values()):
        return "queued"
    return "running"


def batch_summary(rec: BatchRecord, counts: dict[str, int]) -> BatchSummary:
    return BatchSummary(
        id=rec.id,
        name=rec.name,
        created_at=datetime.fromisoformat(rec.created_at),
        n_runs=rec.n_runs,
        status=batch_state(counts),
        counts=counts,
    )


def batch_table(rec: BatchRecord, runs: list[BatchRun]) -> list[dict[str, Any]]:
    """Rows of the metrics table: run_id, status, swept values, scalar metrics, error."""
    rows = []
    for run in runs:
        row: dict[str, Any] = {"run_id": run.id, "status": run.status}
        swept = run.swept or {}
        for path, _ in rec.sweep:
            row[path] = swept.get(path)
        metrics = run.metrics or {}
        for name in SCALAR_METRICS:
            row[name] = finite(metrics.get(name))
        row["error"] = run.error
        rows.append(row)
    return rows


def table_columns(rec: BatchRecord) -> list[str]:
    return ["run_id", "status", *(p for p, _ in rec.sweep), *SCALAR_METRICS, "error"]


def batch_out(rec: BatchRecord, runs: list[BatchRun]) -> BatchOut:
    counts: dict[str, int] = dict.fromkeys(RUN_STATUSES, 0)
    for run in runs:
        counts[run.status] += 1
    return BatchOut(
        **batch_summary(rec, counts).model_dump(),
        base=rec.base,
        sweep={p: list(v) for p, v in rec.sweep},
        run_ids=[r.id for r in runs],
        table=batch_table(rec, runs),
    )


# ------------------------------------------------------------- calibrations and tunings


class JobCreated(BaseModel):
    """A calibration or tuning accepted and queued."""

    id: str
    status: JobStatus


class TrueValve(BaseModel):
    gain_error: float
    deadband_shift_pct: float


class ValveEstimateOut(BaseModel):
    """One valve's estimated deviation from the catalogue map, and how well the data showed it."""

    valve: int = Field(description="Valve number, 1 to 5.")
    identified: bool
    gain_error: float
    deadband_shift_pct: float
    gain_error_std: float
    deadband_shift_std_pct: float
    n_open_samples: int
    dp_range_bar: list[float]
    command_range_pct: list[float]
    reason: str | None = Field(None, description="Why the valve could not be identified.")


class AmplifierSettingsOut(BaseModel):
    """What to set on a valve amplifier, from the (calibrated) map; mA with a coil current."""

    valve: int
    threshold_pct: float
    max_pct: float
    rated_flow_lpm: float
    rated_dp_bar: float
    rated_command_pct: float
    threshold_ma: float | None = None
    max_ma: float | None = None
    rated_command_ma: float | None = None


class _JobOut(BaseModel):
    """The fields every calibration and tuning has (they come first in each)."""

    id: str
    status: JobStatus
    error: str | None
    created_at: datetime
    finished_at: datetime | None


class IdentifiedPlantOut(BaseModel):
    """The plant parameters a calibration from a measured log fitted with the valves (SI),
    with standard errors (0 for one it did not fit), and the valves' assumed lag and play."""

    beta_e_pa: float | None
    beta_e_std_pa: float | None
    air_fraction: float | None
    air_fraction_std: float | None
    leakage_m3_s_pa: float | None
    leakage_std_m3_s_pa: float | None
    sensor_delay_s: float | None
    sensor_delay_std_s: float | None
    lag_s: float | None
    hysteresis_pct: float | None


class LogValveCoverageOut(BaseModel):
    """What one log alone showed of one valve."""

    valve: int
    identifiable: bool = Field(description="This log alone would identify the valve.")
    n_open_samples: int
    dp_range_bar: list[float | None]
    command_range_pct: list[float | None]
    reason: str | None = Field(None, description="Why this log alone would not identify it.")


class CalibrationLogOut(BaseModel):
    """One measured log of a calibration: its windows, modes and per-valve coverage."""

    measurement_id: str
    n_samples: int
    n_windows: int = Field(description="The balance windows kept from this log.")
    mode_source: str
    mode_samples: dict[str, int]
    valves: list[LogValveCoverageOut]


class CalibrationOut(_JobOut):
    """A calibration: its request, status and, once done, estimates, maps and settings."""

    run_ids: list[str]
    measurement_ids: list[str] = Field(
        default_factory=list,
        description="The measured logs it was fitted to, together (instead of runs).",
    )
    flowmap_id: str | None = Field(description="The catalogue map (None: the library default).")
    flowmap_sha256: str | None
    true_valves: list[TrueValve] | None = Field(
        description="The runs' simulated valve errors, when they all share them."
    )
    valves: list[ValveEstimateOut] | None
    flowmap_ids: list[str | None] | None = Field(
        description="Calibrated map per valve (None where the valve was not identified); "
        "use them as a run's valve_flowmap_ids."
    )
    amplifier_settings: list[AmplifierSettingsOut] | None
    n_samples: int | None
    rms_residual_lpm: float | None
    plant: IdentifiedPlantOut | None = Field(
        None,
        description="From measured logs: effective bulk modulus, entrained air, leakage and "
        "sensor delay fitted with the valves; model validations with this calibration use them.",
    )
    logs: list[CalibrationLogOut] | None = Field(
        None,
        description="From measured logs: per log, what it alone showed of each valve (which "
        "log identified which valve).",
    )


class TuningProgress(BaseModel):
    evaluation: int = Field(description="Simulations done so far.")
    n: int | None = Field(description="Most simulations of the search.")
    best_cost: float | None


class TuningValidation(BaseModel):
    cost_tuned: float
    cost_default: float
    improvement: float | None


class TuningOut(_JobOut):
    """A tuning: progress while it runs; gains, costs and validation once done."""

    progress: TuningProgress
    history: list[float | None] = Field(description="Cost of every evaluation, in order.")
    weights: dict[str, float] | None
    max_evals: int | None
    max_factor: float | None
    gains: dict[str, float] | None
    adaptation: dict[str, Any] | None
    cost: float | None
    default_cost: float | None
    improvement: float | None
    validation: TuningValidation | None
    best_metrics: dict[str, float | None] | None
    default_metrics: dict[str, float | None] | None


def _job_fields(rec: CalibrationRecord | TuningRecord) -> dict[str, Any]:
    """The :class:`_JobOut` fields of a stored calibration or tuning."""
    return {
        "id": rec.id,
        "status": rec.status,
        "error": rec.error,
        "created_at": datetime.fromisoformat(rec.created_at),
        "finished_at": _ts(rec.finished_at),
    }


def calibration_out(rec: CalibrationRecord) -> CalibrationOut:
    req = rec.request
    res = rec.result or {}
    return CalibrationOut(
        **_job_fields(rec),
        run_ids=req.get("run_ids", []),
        measurement_ids=req.get("measurement_ids") or [],
        flowmap_id=req.get("flowmap_id"),
        flowmap_sha256=req.get("flowmap_sha256"),
        true_valves=req.get("true_valves"),
        valves=res.get("valves"),
        flowmap_ids=res.get("flowmap_ids"),
        amplifier_settings=res.get("amplifier_settings"),
        n_samples=res.get("n_samples"),
        rms_residual_lpm=finite(res.get("rms_residual_lpm")),
        plant=None
        if res.get("plant") is None
        else IdentifiedPlantOut(**{k: finite(v) for k, v in res["plant"].items()}),
        logs=None if res.get("logs") is None else finite(res["logs"]),
    )


def tuning_out(rec: TuningRecord) -> TuningOut:
    req = rec.request
    res = rec.result or {}
    prog = rec.progress
    history = [h["cost"] for h in res["history"]] if res.get("history") else prog.get("history")
    return TuningOut(
        **_job_fields(rec),
        progress=TuningProgress(
            evaluation=prog.get("evaluation", 0),
            n=prog.get("n", req.get("max_evals")),
            best_cost=finite(prog.get("best_cost")),
        ),
        history=finite(history or []),
        weights=req.get("weights"),
        max_evals=req.get("max_evals"),
        max_factor=req.get("max_factor"),
        gains=res.get("gains"),
        adaptation=res.get("adaptation"),
        cost=finite(res.get("cost")),
        default_cost=finite(res.get("default_cost")),
        improvement=finite(res.get("improvement")),
        validation=res.get("validation"),
        best_metrics=finite(res.get("best_metrics")),
        default_metrics=finite(res.get("default_metrics")),
    )
