"""Measured logs from a rig: ``/api/measurements`` (list, upload), ``/api/log-channels`` (a
file's channels, stored nowhere), ``/api/measurements/{id}``
(metadata, delete), ``/api/measurements/{id}/series`` (the SI series as JSON columns) and
``/api/measurements/{id}/series.mat`` (the same as a MATLAB file).

An upload is a multipart ``file`` (the log: a CSV or a MATLAB, HDF5, Parquet, TDMS or MDF
file, docs/calibration.md, §Measured logs, §Formats) with an optional ``channels`` map,
``name``, ``max_current_ma`` (the coils' full-scale current, for commands in mA) and
``flowmap_id`` (the catalogue map of the rig's valves, which must be stored) and
``allow_duplicate``. The body arrives in a temporary file on disk (the multipart parser spools
it there in chunks) and is never read into memory whole: it is hashed in chunks, parsed in
chunks (:func:`progvalve.measured_log.read_measured_log`; a binary log channel by channel),
its series are deflated column by
column into a temporary archive, and file and archive are copied into the store in chunks in
one transaction (docs/service/api.md, §Measured logs). A refused file (422 naming the line
and the column, 413 over the size limit) stores nothing; a file already stored (same SHA-256)
gets 409 naming the stored log unless ``allow_duplicate`` is true.
"""

from __future__ import annotations

import asyncio
import hashlib
import io
import json
import tempfile
from typing import TYPE_CHECKING, Annotated, Any, BinaryIO, Literal

from fastapi import APIRouter, File, Form, Request, Response, UploadFile
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, StreamingResponse
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

from progvalve.excitation import MAX_PLAN_S, MIN_PLAN_S
from progvalve.logformats import BINARY_FORMATS, HEAD_BYTES, detect_format
from progvalve.measured_log import inspect_log, read_measured_log
from progvalve.valves import ValveDeviation
from progvalve_server import series_stream, services, worker
from progvalve_server.deps import RepoDep, RunnerDep, SettingsDep
from progvalve_server.error_responses import responses
from progvalve_server.exceptions import InvalidInputError, NotFoundError, PayloadTooLargeError
from progvalve_server.log_shape import check_log_shape
from progvalve_server.matfile import MEDIA_TYPE as MAT_MEDIA_TYPE
from progvalve_server.matfile import mat_chunks
from progvalve_server.measurement_store import (
    COPY_CHUNK_BYTES,
    DuplicateMeasurementError,
    MeasurementRecord,
    MeasurementSeries,
)
from progvalve_server.routers.runs import EveryQuery, FieldsQuery
from progvalve_server.schemas import (
    LogChannelOut,
    LogChannelsOut,
    MeasurementDetail,
    MeasurementSummary,
    SeriesOut,
    measurement_detail,
    measurement_summary,
)
from progvalve_server.security import content_disposition, label_from_upload
from progvalve_server.services import new_id
from progvalve_server.storage import Repository, utc_now
from progvalve_server.sweeps import field_loc
from progvalve_server.worker import load_series, write_series

if TYPE_CHECKING:
    from progvalve.measured_log import MeasuredLog

router = APIRouter(prefix="/measurements", tags=["measurements"])
channels_router = APIRouter(prefix="/log-channels", tags=["measurements"])
"""``POST /api/log-channels``: a log file's channels, stored nowhere."""


@router.get("", response_model=list[MeasurementSummary], summary="List the stored measured logs")
async def list_measurements(repo: RepoDep) -> list[MeasurementSummary]:
    return [measurement_summary(r) for r in repo.list_measurements()]


DUPLICATE_RESPONSE: dict[int | str, dict[str, Any]] = {
    409: {
        "description": "The same file (SHA-256) is already stored as a measured log: `detail` "
        "names it and `existing` is its summary; nothing was stored.",
        "content": {
            "application/json": {
                "example": {
                    "detail": "this file is already stored as measured log 'rig A' "
                    "(ms-0123456789ab); send allow_duplicate=true to store it again",
                    "existing": {"id": "ms-0123456789ab", "name": "rig A"},
                }
            }
        },
    }
}


def _duplicate(exc: DuplicateMeasurementError) -> JSONResponse:
    return JSONResponse(
        status_code=409,
        content={
            "detail": str(exc),
            "existing": measurement_summary(exc.existing).model_dump(mode="json"),
        },
    )


CHANNELS_FIELD_MAX = 20_000
"""Longest ``channels`` form field accepted (characters)."""


def _channel_map(text: str | None) -> dict[str, str] | None:
    """The ``channels`` form field: a JSON object of project names → the log's own names."""
    if text is None or not text.strip():
        return None
    where = ("body", "channels")
    try:
        value = json.loads(text)
    except ValueError as exc:
        raise InvalidInputError(where, f"not JSON: {exc}") from None
    if not isinstance(value, dict) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in value.items()
    ):
        raise InvalidInputError(
            where, 'must be a JSON object of names, e.g. {"t_s": "Zeit", "p1_bar": "rig/P_head"}'
        )
    if len(value) > 50:
        raise InvalidInputError(where, f"maps {len(value)} channels; a log has at most 13")
    return value


def _size_and_sha256(f: BinaryIO, limit: int) -> tuple[int, str]:
    """Size and SHA-256 of the spooled upload, read in chunks (413 over ``limit``)."""
    f.seek(0)
    digest, size = hashlib.sha256(), 0
    while chunk := f.read(COPY_CHUNK_BYTES):
        size += len(chunk)
        if size > limit:
            raise PayloadTooLargeError(f"the file is over the limit of {limit} bytes")
        digest.update(chunk)
    return size, digest.hexdigest()


@router.post(
    "",
    status_code=201,
    response_model=MeasurementDetail,
    responses={**responses(413, 422), **DUPLICATE_RESPONSE},
    summary="Upload a measured log from a rig",
    description=(
        "Multipart upload of a log: a CSV, one row per sample, `t_s`/`t_ms`, `q_rad`/`q_deg` "
        "or `x_m`/`x_mm`, `p1_*` and `p2_*` (`_pa`, `_bar`, `_psi`, `_mpa`), optional `ps_*`, "
        "`pr_*`, `u1_pct … u5_pct` or `u1_ma … u5_ma` (with `max_current_ma`), optional "
        "`mode`; or a MATLAB (v5, v7.3), HDF5, Parquet, TDMS or MDF file with channels of "
        "those names, or any names mapped by `channels` (recognised from the file's bytes). "
        "A refused file gets 422 naming the line (or the channel) and the column, and nothing is "
        "stored; a CSV line longer than `PROGVALVE_MAX_LOG_LINE_BYTES` (64 KiB) or a header of "
        "more than `PROGVALVE_MAX_LOG_COLUMNS` (1024) columns is refused before the file is "
        "parsed; a file over the size limit (`PROGVALVE_MAX_LOG_BYTES`, 50 MiB) gets 413. "
        "A file whose SHA-256 equals a stored log's gets 409 naming that log (`existing`) and "
        "is not stored, unless `allow_duplicate` is true: then it is stored again. The file "
        "is read in chunks, never whole: a 50 MB log needs about twice its size in memory."
    ),
)
def upload_measurement(
    repo: RepoDep,
    settings: SettingsDep,
    file: Annotated[UploadFile, File(description="The log CSV.")],
    name: Annotated[
        str | None,
        Form(max_length=1000, description="Label; default: the file name (sanitised)."),
    ] = None,
    max_current_ma: Annotated[
        float | None,
        Form(
            gt=0.0,
            allow_inf_nan=False,
            description="Full-scale coil current, for commands given in mA.",
        ),
    ] = None,
    flowmap_id: Annotated[
        str | None,
        Form(max_length=200, description="The stored catalogue map of the rig's valves."),
    ] = None,
    allow_duplicate: Annotated[
        bool,
        Form(
            description="Store the file even when a log with the same SHA-256 is stored "
            "(default: 409 naming that log)."
        ),
    ] = False,
    channels: Annotated[
        str | None,
        Form(
            max_length=CHANNELS_FIELD_MAX,
            description="The channel map, a JSON object: project name with its unit → the "
            'log\'s own channel or column name, e.g. `{"t_s": "Zeit", "q_deg": "BoomAngle", '
            '"p1_bar": "rig/P_head"}`. Quantities it leaves out are found by name.',
        ),
    ] = None,
) -> MeasurementDetail | JSONResponse:
    limit = settings.max_log_bytes
    channel_map = _channel_map(channels)
    if flowmap_id is not None and not repo.flowmap_exists(flowmap_id):
        raise InvalidInputError(("body", "flowmap_id"), f"unknown flow map {flowmap_id!r}")
    upload = file.file  # on disk; read in chunks from here on
    size, sha256 = _size_and_sha256(upload, limit)
    upload.seek(0)
    if detect_format(upload.read(HEAD_BYTES)) == "csv":  # a text log: its lines and header
        check_log_shape(  # before the parser holds a line whole
            upload,
            max_line_bytes=settings.max_log_line_bytes,
            max_columns=settings.max_log_columns,
        )
    upload.seek(0)
    if not allow_duplicate:
        same = repo.measurement_by_sha256(sha256)
        if same is not None:  # answered before the parse; checked again when storing
            return _duplicate(DuplicateMeasurementError(same))
    log = read_measured_log(
        upload, max_current_ma=max_current_ma, channels=channel_map, max_bytes=limit
    )
    rec = MeasurementRecord(
        id=new_id("ms"),
        name=label_from_upload(name, file.filename),
        sha256=sha256,
        size_bytes=size,
        created_at=utc_now(),
        flowmap_id=flowmap_id,
        max_current_ma=max_current_ma,
        meta=log.metadata(),
    )
    return _store(repo, rec, upload, log, allow_duplicate)


def _store(
    repo: Repository,
    rec: MeasurementRecord,
    original: BinaryIO,
    log: MeasuredLog,
    allow_duplicate: bool,
) -> MeasurementDetail | JSONResponse:
    """Store a read log: its file (``original``, at 0) and its series, deflated column by
    column onto disk first, in one transaction (409 naming a stored copy of the same file)."""
    with tempfile.TemporaryFile() as archive:
        write_series(log.series, archive)  # deflated column by column, onto disk
        series = MeasurementSeries(
            n_rows=log.n_rows,
            fields=tuple(log.series),
            data=archive,
            size_bytes=archive.tell(),
        )
        del log  # only the files on disk from here on
        archive.seek(0)
        original.seek(0)
        try:
            repo.add_measurement(rec, original, series, allow_duplicate=allow_duplicate)
        except DuplicateMeasurementError as exc:  # stored meanwhile by another upload
            return _duplicate(exc)
    return measurement_detail(rec)


# ------------------------------------------------------------------------- practice


class PracticeValveIn(BaseModel):
    gain_error: float = Field(0.0, allow_inf_nan=False, description="Fraction: +0.1 = 10 % more.")
    deadband_shift_pct: float = Field(0.0, allow_inf_nan=False, description="Command shift, %.")


class PracticeUnitsIn(BaseModel):
    """The log's units: ``angle`` is the angle, or the cylinder's pin-to-pin length in m or
    mm; ``command`` ``ma`` needs ``max_current_ma``."""

    time: Literal["s", "ms"] = "s"
    angle: Literal["rad", "deg", "m", "mm"] = "deg"
    pressure: Literal["pa", "bar", "psi", "mpa"] = "bar"
    command: Literal["pct", "ma"] = "pct"


class PracticeIn(BaseModel):
    """A practice log: the excitation plan run on the simulated rig (docs/calibration.md,
    §Practice without a machine)."""

    name: str | None = Field(None, max_length=1000, description="Label; default from the seeds.")
    duration_s: float = Field(
        40.0, ge=MIN_PLAN_S, le=MAX_PLAN_S, allow_inf_nan=False, description="Plan length."
    )
    valves: list[PracticeValveIn] | None = Field(
        None,
        min_length=5,
        max_length=5,
        description="The five true valves; null: random ones of `valve_seed`.",
    )
    valve_seed: int = Field(1, ge=0, le=2**31, description="Which random valves (the machine).")
    payload_kg: float = Field(0.0, allow_inf_nan=False, description="Payload on the boom.")
    seed: int = Field(1, ge=0, le=2**31, description="Seed of the sensor noise.")
    profile: Literal["rig", "ideal"] = "rig"
    units: PracticeUnitsIn = PracticeUnitsIn()
    rate_hz: float = Field(
        500.0, ge=1.0, le=1000.0, allow_inf_nan=False, description="1 kHz / a whole number."
    )
    max_current_ma: float | None = Field(None, gt=0.0, le=1e5, allow_inf_nan=False)
    mode: bool = Field(False, description="Write the working-mode column.")
    delimiter: Literal["comma", "semicolon", "tab"] = "comma"
    flowmap_id: str | None = Field(
        None, max_length=200, description="The catalogue map the valves deviate from."
    )
    allow_duplicate: bool = Field(
        False, description="Store it even when the same log (same options) is stored."
    )


DELIMITERS = {"comma": ",", "semicolon": ";", "tab": "\t"}


@router.post(
    "/practice",
    status_code=201,
    response_model=MeasurementDetail,
    responses={**responses(413, 422), **DUPLICATE_RESPONSE},
    summary="Practise without a machine: run the excitation plan on the simulated rig and "
    "store what its sensors saw as a measured log",
    description="Runs the excitation plan (5 … 60 s) on the simulated rig with the chosen "
    "valve errors (or random ones of `valve_seed`), payload and noise seed in a worker, "
    "writes the log as a rig logger would (units, rate, delimiter, mode column) and stores "
    "it as a measured log, with its true valves in `practice`. Bounded: at most 60 s of "
    "simulation and 60,001 rows. The same options give the same file: 409 naming the stored "
    "log unless `allow_duplicate`.",
)
async def create_practice_log(
    body: PracticeIn,
    repo: RepoDep,
    runner: RunnerDep,
    settings: SettingsDep,
) -> MeasurementDetail | JSONResponse:
    if body.flowmap_id is not None and not await run_in_threadpool(
        repo.flowmap_exists, body.flowmap_id
    ):
        raise InvalidInputError(("body", "flowmap_id"), f"unknown flow map {body.flowmap_id!r}")
    options: dict[str, Any] = {
        "duration_s": body.duration_s,
        "valves": None
        if body.valves is None
        else [ValveDeviation(v.gain_error, v.deadband_shift_pct) for v in body.valves],
        "valve_seed": body.valve_seed,
        "payload_kg": body.payload_kg,
        "seed": body.seed,
        "profile": body.profile,
        "units": body.units.model_dump(),
        "rate_hz": body.rate_hz,
        "max_current_ma": body.max_current_ma,
        "mode": body.mode,
        "delimiter": DELIMITERS[body.delimiter],
    }
    catalogue = (
        None
        if body.flowmap_id is None
        else await run_in_threadpool(services.flowmap_source, repo, body.flowmap_id)
    )
    inputs = worker.PracticeInputs(options=options, catalogue=catalogue)
    out: worker.PracticeOutput = await asyncio.wrap_future(
        runner.submit_task(worker.practice_job, inputs)
    )
    if out.error is not None or out.text is None:
        field = out.error_field or "body"
        loc = ("body", *field_loc(field)) if out.error_field else ("body",)
        raise InvalidInputError(loc, out.error or "the practice run failed", field=field)
    data = out.text.encode("utf-8")
    if len(data) > settings.max_log_bytes:
        raise PayloadTooLargeError(
            f"the log would be {len(data)} bytes, over the limit of {settings.max_log_bytes}"
        )
    truth = out.truth or {}
    rec = MeasurementRecord(
        id=new_id("ms"),
        name=label_from_upload(
            body.name or f"practice, valve seed {body.valve_seed}, noise seed {body.seed}", None
        ),
        sha256=hashlib.sha256(data).hexdigest(),
        size_bytes=len(data),
        created_at=utc_now(),
        flowmap_id=body.flowmap_id,
        max_current_ma=body.max_current_ma,
        meta={**out.log.metadata(), "practice": truth},
    )
    return await run_in_threadpool(
        _store, repo, rec, io.BytesIO(data), out.log, body.allow_duplicate
    )


@router.api_route("/practice", methods=["GET", "PUT", "PATCH", "DELETE"], include_in_schema=False)
def practice_other_methods() -> Response:
    """405 for the methods ``/practice`` lacks (not a lookup of a log whose id is
    "practice")."""
    raise StarletteHTTPException(status_code=405)


@channels_router.post(
    "",
    response_model=LogChannelsOut,
    responses=responses(413, 422),
    summary="The channels of a log file and a guess of their map, without storing it",
    description="Multipart `file` (any format an upload takes). Answers the file's format, "
    "its columns or channels (samples, unit and time base where the file gives them) and a "
    "guessed `channels` map from their names and units; nothing is stored.",
)
def inspect_measurement(
    settings: SettingsDep,
    file: Annotated[UploadFile, File(description="The log file.")],
) -> LogChannelsOut:
    limit = settings.max_log_bytes
    _size_and_sha256(file.file, limit)  # 413 over the limit
    file.file.seek(0)
    found = inspect_log(file.file, max_bytes=limit)
    return LogChannelsOut(
        format=found.format,
        format_name=BINARY_FORMATS.get(found.format, "CSV"),
        channels=[
            LogChannelOut(
                name=c.name, n_samples=c.n_samples, unit=c.unit, time_base=c.time_base, text=c.text
            )
            for c in found.channels[:MAX_LISTED_CHANNELS]
        ],
        n_channels=len(found.channels),
        guess=found.guess,
    )


MAX_LISTED_CHANNELS = 2000
"""Most channels an inspection lists (a logger's file may hold thousands)."""


@router.get(
    "/{measurement_id}",
    response_model=MeasurementDetail,
    responses=responses(404),
    summary="A measured log's metadata: duration, sample rate, columns, ranges, warnings",
)
async def get_measurement(measurement_id: str, repo: RepoDep) -> MeasurementDetail:
    return measurement_detail(repo.get_measurement(measurement_id))


@router.delete(
    "/{measurement_id}",
    status_code=204,
    responses=responses(404),
    summary="Delete a measured log, its file and its series",
)
def delete_measurement(measurement_id: str, repo: RepoDep) -> Response:
    repo.delete_measurement(measurement_id)
    return Response(status_code=204)


def _check(
    repo: Repository,
    measurement_id: str,
    fields: str | None,
    every: int,
    max_values: int | None = None,
) -> series_stream.SeriesRequest:
    n_rows, stored = repo.measurement_series_info(measurement_id)
    return series_stream.check_fields(measurement_id, stored, n_rows, fields, every, max_values)


@router.get(
    "/{measurement_id}/series",
    response_model=SeriesOut,
    responses=responses(404, 422, 503),
    summary="The log's series as JSON columns (SI names, as a run's series)",
    description="`t_s, q_rad, p1_pa, p2_pa, ps_pa, pr_pa, u1_pct … u5_pct` and `mode` when the "
    "log gives it; `fields` and `every` as for a run's series.",
)
async def get_measurement_series(
    request: Request,
    measurement_id: str,
    repo: RepoDep,
    settings: SettingsDep,
    fields: FieldsQuery = None,
    every: EveryQuery = 1,
) -> StreamingResponse:
    req = await run_in_threadpool(_check, repo, measurement_id, fields, every)
    chunks = series_stream.json_columns(req, lambda: repo.open_measurement_series(req.run_id))
    return series_stream.response(
        request.app.state, settings.max_large_series, req, chunks, "application/json"
    )


@router.get(
    "/{measurement_id}/file",
    response_class=Response,
    responses={
        200: {
            "content": {"text/csv": {}, "application/octet-stream": {}},
            "description": "A CSV log as text/csv, a binary one as application/octet-stream",
        },
        **responses(404),
    },
    summary="The log's file, byte for byte as it was uploaded (or made by a practice run)",
)
def get_measurement_file(measurement_id: str, repo: RepoDep) -> Response:
    rec = repo.get_measurement(measurement_id)
    with repo.open_measurement_file(measurement_id) as f:
        if f is None:
            raise NotFoundError("file of measurement", measurement_id)
        data = f.read()  # at most the upload limit
    fmt = rec.meta.get("format", "csv")
    ext = {
        "csv": "csv",
        "mat5": "mat",
        "mat73": "mat",
        "hdf5": "h5",
        "parquet": "parquet",
        "tdms": "tdms",
        "mdf": "mf4",
    }.get(fmt, "bin")
    return Response(
        content=data,
        media_type="text/csv" if fmt == "csv" else "application/octet-stream",
        headers={"Content-Disposition": content_disposition(f"{rec.id}.{ext}")},
    )


def measurement_series(repo: Repository, measurement_id: str) -> dict[str, Any]:
    """The stored SI series of a measurement (404 when there is none)."""
    with repo.open_measurement_series(measurement_id) as f:
        if f is None:
            raise NotFoundError("series of measurement", measurement_id)
        return load_series(f.read())


@router.get(
    "/{measurement_id}/series.mat",
    response_class=Response,
    responses={
        200: {
            "content": {MAT_MEDIA_TYPE: {}},
            "description": "MATLAB 5 file: one variable per series (SI names), "
            "`measurement_id` and `name`",
        },
        **responses(404, 422, 503),
    },
    summary="The log's series as a MATLAB .mat file",
    description="`fields` and `every` as for the JSON series; written one variable at a "
    "time from the store, inside the large-response slots of the series routes.",
)
async def get_measurement_series_mat(
    request: Request,
    measurement_id: str,
    repo: RepoDep,
    settings: SettingsDep,
    fields: FieldsQuery = None,
    every: EveryQuery = 1,
) -> StreamingResponse:
    rec = await run_in_threadpool(repo.get_measurement, measurement_id)
    req = await run_in_threadpool(
        _check, repo, measurement_id, fields, every, series_stream.MAX_MAT_VALUES
    )
    text = {"measurement_id": rec.id, "name": rec.name}
    return series_stream.response(
        request.app.state,
        settings.max_large_series,
        req,
        mat_chunks(req, lambda: repo.open_measurement_series(rec.id), text),
        MAT_MEDIA_TYPE,
        {"Content-Disposition": content_disposition(f"{rec.id}-series.mat")},
    )
