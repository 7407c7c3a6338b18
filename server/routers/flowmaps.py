"""Flow maps: ``/api/flowmaps`` (list, upload) and ``/api/flowmaps/{id}`` (get, delete, csv);
``/api/flowmaps/chart`` (a catalogue map digitised from a datasheet chart) and
``/api/flowmaps/chart/render`` (a chart page as PNG, for the dashboard).

A map is a ``catalogue`` map (a manufacturer's, uploaded, shipped or digitised from a chart)
or a ``calibrated`` one (estimated from logged runs by a calibration); the list can be
filtered by ``kind``. An upload whose bytes have the SHA-256 of a stored catalogue map is not
stored again: the answer is 409 with ``existing``, the stored map, so that a client can offer
it instead (for a chart: the same CSV made from it).
"""

from __future__ import annotations

import functools
from typing import Annotated, Any, Literal

from fastapi import APIRouter, File, Form, Response, UploadFile
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from progvalve.chart import ChartError, RenderedPage, file_type
from progvalve.chart.read import DEFAULT_MAX_PIXELS
from progvalve_server import charts, services
from progvalve_server.config import Settings
from progvalve_server.deps import RepoDep, SettingsDep
from progvalve_server.error_responses import responses
from progvalve_server.exceptions import PayloadTooLargeError
from progvalve_server.schemas import (
    ChartPreview,
    FlowMapDetail,
    FlowMapSummary,
    flowmap_detail,
    flowmap_grid,
    flowmap_summary,
)
from progvalve_server.security import (
    content_disposition,
    label_from_upload,
    neutralise_stored_csv,
)

router = APIRouter(prefix="/flowmaps", tags=["flowmaps"])

# Small reads are ``async def`` and run on the event loop (a WAL read never waits for a
# writer); uploads, deletes and anything large are ``def`` and run in the thread pool.


@router.get("", response_model=list[FlowMapSummary], summary="List the stored flow maps")
async def list_flowmaps(
    repo: RepoDep, kind: Literal["catalogue", "calibrated"] | None = None
) -> list[FlowMapSummary]:
    return [flowmap_summary(r) for r in repo.list_flowmaps() if kind is None or r.kind == kind]


DUPLICATE_RESPONSE: dict[int | str, dict[str, Any]] = {
    409: {
        "description": "The same file (SHA-256) is already stored as a catalogue map: "
        "`detail` says so and `existing` is that map's summary.",
        "content": {
            "application/json": {
                "example": {
                    "detail": "this file is already stored as 'vendor X' (fm-0123456789ab)",
                    "existing": {"id": "fm-0123456789ab", "name": "vendor X"},
                }
            }
        },
    }
}


@router.post(
    "",
    status_code=201,
    response_model=FlowMapDetail,
    responses={**responses(413, 422), **DUPLICATE_RESPONSE},
    summary="Upload a manufacturer flow-map CSV",
    description=(
        "Multipart upload. Long-format CSV, one point per row, header `command_pct` (or "
        "`current_ma` with `max_current_ma`), `dp_bar`/`dp_psi`/`dp_mpa`, `q_lpm`/`q_gpm`; "
        "`#` lines are comments. A rejected file gets 422 naming the line and column, and "
        "nothing is stored. A file already stored (same SHA-256) gets 409 with `existing`."
    ),
)
def upload_flowmap(
    repo: RepoDep,
    settings: SettingsDep,
    file: Annotated[UploadFile, File(description="The flow-map CSV (UTF-8).")],
    name: Annotated[
        str | None,
        Form(
            max_length=1000,
            description="Label; default: the file name. Control characters and path "
            "components are removed and it is cut to 200 characters.",
        ),
    ] = None,
    max_current_ma: Annotated[
        float | None,
        Form(
            gt=0.0, allow_inf_nan=False, description="Full-scale coil current of a current_ma map."
        ),
    ] = None,
) -> FlowMapDetail | JSONResponse:
    data = file.file.read(settings.max_upload_bytes + 1)
    label = label_from_upload(name, file.filename)  # no paths, no control characters
    same = services.existing_flowmap(repo, data)
    if same is not None:
        return JSONResponse(
            status_code=409,
            content={
                "detail": f"this file is already stored as {same.name!r} ({same.id})",
                "existing": flowmap_summary(same).model_dump(mode="json"),
            },
        )
    rec = services.store_flowmap(
        repo,
        data,
        name=label,
        max_current_ma=max_current_ma,
        max_bytes=settings.max_upload_bytes,
    )
    return flowmap_detail(rec)


# -- charts --------------------------------------------------------------------------------


@functools.lru_cache(maxsize=8)
def _reader(timeout_s: float, memory_bytes: int) -> charts.ChartReader:
    return charts.ChartReader(charts.ReaderLimits(timeout_s, memory_bytes))


def chart_reader(settings: Settings) -> charts.ChartReader:
    """The chart reader of these settings' limits (one per set of limits)."""
    return _reader(settings.chart_timeout_s, settings.chart_memory_bytes)


def _read_chart_file(file: UploadFile, settings: Settings) -> bytes:
    data = file.file.read(settings.max_chart_bytes + 1)
    if len(data) > settings.max_chart_bytes:
        raise PayloadTooLargeError(
            f"the file is more than the limit of {settings.max_chart_bytes} bytes"
        )
    return data


CHART_SPEC_DOC = (
    "The chart spec, a JSON object (docs/chart-digitising.md): `page` (1-based), `x` and `y` "
    "axes (`quantity` command/dp and flow, `unit` pct/ma, bar/psi/mpa, lpm/gpm, `scale` "
    "linear/log, `ref`: two `{at: [x, y], value}` page points, PDF points or image pixels "
    "from the top-left corner), `curves` (each `{fixed: {quantity, value, unit}, pick: "
    "{color: '#rrggbb', point: [x, y]}}`), optional `mode` (auto/vector/raster), `dpi`, "
    "`grid` ({step} or {values}), `closed_below`, `cracking`, `max_current_ma`."
)
CHART_EXAMPLE = (
    '{"page": 1, "x": {"quantity": "command", "unit": "pct", "scale": "linear", "ref": '
    '[{"at": [112.3, 380.1], "value": 10}, {"at": [420.8, 380.1], "value": 90}]}, "y": '
    '{"quantity": "flow", "unit": "lpm", "scale": "linear", "ref": [{"at": [60.5, 310.0], '
    '"value": 10}, {"at": [60.5, 98.2], "value": 50}]}, "curves": [{"fixed": {"quantity": '
    '"dp", "value": 14, "unit": "bar"}, "pick": {"color": "#d62728"}}]}'
)


@router.post(
    "/chart",
    status_code=201,
    response_model=FlowMapDetail,
    responses={
        200: {"model": ChartPreview, "description": "`dry_run`: the map and points, not stored"},
        **responses(413, 422, 503),
        **DUPLICATE_RESPONSE,
    },
    summary="Digitise a catalogue map from a datasheet chart (PDF, PNG or JPEG)",
    description=(
        "Multipart: `file` (a PDF page, vector or scanned, or a PNG/JPEG), `spec` (JSON, see "
        "below), optional `name` and `dry_run`. Each curve is read off the page (a vector "
        "PDF's paths exactly, a raster traced by colour column by column), resampled and "
        "validated as an uploaded CSV is; the map is stored as a `catalogue` map with source "
        "`chart` and its `provenance` (the file's SHA-256, page, spec and the points read). "
        '`dry_run` (or `"dry_run": true` in the spec) answers 200 with the map and points, '
        "storing nothing. A spec that cannot work gets 422 naming the field and, for a curve, "
        "its index and the `region` of the page at fault; nothing is stored. The same map "
        "again gets 409 with `existing`."
    ),
)
def chart_flowmap(
    repo: RepoDep,
    settings: SettingsDep,
    file: Annotated[UploadFile, File(description="The chart: a PDF, PNG or JPEG.")],
    spec: Annotated[
        str, Form(max_length=200_000, description=CHART_SPEC_DOC, examples=[CHART_EXAMPLE])
    ],
    name: Annotated[
        str | None,
        Form(
            max_length=1000,
            description="Label; default: the file name (cleaned as for an upload).",
        ),
    ] = None,
    dry_run: Annotated[
        bool, Form(description="Answer with the map and the points; store nothing.")
    ] = False,
) -> FlowMapDetail | JSONResponse:
    data = _read_chart_file(file, settings)
    file_type(data)  # the file first: a text file is refused as such, whatever the spec
    chart_spec = charts.parse_spec(spec)
    label = label_from_upload(name, file.filename)
    done = charts.digitise(
        chart_reader(settings), data, chart_spec, name=label, max_pixels=DEFAULT_MAX_PIXELS
    )
    fm = done.chart_map.flowmap
    if dry_run or (chart_spec.source or {}).get("dry_run") is True:
        preview = ChartPreview(
            name=label,
            n_dp=int(fm.dp_pa.size),
            n_u=int(fm.command_pct.size),
            warnings=list(fm.warnings),
            comments=list(fm.comments),
            grid=flowmap_grid(
                {
                    "command_pct": fm.command_pct.tolist(),
                    "dp_pa": fm.dp_pa.tolist(),
                    "q_m3_s": fm.q_m3_s.tolist(),
                    "cracking_pct": fm.cracking_pct.tolist(),
                }
            ),
            provenance=done.provenance,  # type: ignore[arg-type]
        )
        return JSONResponse(status_code=200, content=preview.model_dump(mode="json"))
    csv = done.chart_map.csv.encode()
    same = services.existing_flowmap(repo, csv, source="chart")
    if same is not None:
        return JSONResponse(
            status_code=409,
            content={
                "detail": f"this chart's map is already stored as {same.name!r} ({same.id})",
                "existing": flowmap_summary(same).model_dump(mode="json"),
            },
        )
    rec = services.store_flowmap(
        repo,
        csv,
        name=label,
        max_current_ma=None,
        max_bytes=len(csv),
        source="chart",
        provenance=done.provenance,
        notes=done.chart_map.notes,
    )
    return flowmap_detail(rec)


@router.api_route("/chart", methods=["GET", "PUT", "PATCH", "DELETE"], include_in_schema=False)
def chart_other_methods() -> Response:
    """405 for the methods ``/chart`` lacks (not a lookup of a map whose id is "chart")."""
    raise StarletteHTTPException(status_code=405)


RENDER_HEADERS = {
    "X-Page-Width": {"description": "Page width in page units", "schema": {"type": "number"}},
    "X-Page-Height": {"description": "Page height in page units", "schema": {"type": "number"}},
    "X-Page-Unit": {"description": "`pt` (PDF points) or `px`", "schema": {"type": "string"}},
    "X-Page-Scale": {"description": "PNG pixels per page unit", "schema": {"type": "number"}},
    "X-Page-Count": {"description": "Pages of the file", "schema": {"type": "integer"}},
    "X-File-Type": {"description": "`pdf`, `png` or `jpeg`", "schema": {"type": "string"}},
}


@router.post(
    "/chart/render",
    response_class=Response,
    responses={
        200: {
            "content": {"image/png": {}},
            "description": "The page as PNG; a click at PNG pixel (i, j) is the page position "
            "(i / X-Page-Scale, j / X-Page-Scale), the position a chart spec uses.",
            "headers": RENDER_HEADERS,
        },
        **responses(413, 422, 503),
    },
    summary="A chart page as PNG, with its size, for picking points in a browser",
)
def render_chart(
    settings: SettingsDep,
    file: Annotated[UploadFile, File(description="The chart: a PDF, PNG or JPEG.")],
    page: Annotated[int, Form(ge=1, le=10_000, description="1-based page of a PDF.")] = 1,
    dpi: Annotated[
        float, Form(ge=36.0, le=300.0, allow_inf_nan=False, description="Rendering of a PDF.")
    ] = 110.0,
) -> Response:
    data = _read_chart_file(file, settings)
    file_type(data)
    try:
        out: RenderedPage = chart_reader(settings).call("render_chart_page", data, page, dpi)
    except ChartError as exc:  # the page and dpi are form fields here, not the spec's
        field = {"spec.page": "page", "spec.dpi": "dpi"}.get(exc.field or "", exc.field)
        raise ChartError(exc.message, field=field, region=exc.region) from None
    return Response(
        content=out.png,
        media_type="image/png",
        headers={
            "X-Page-Width": f"{out.width:.6g}",
            "X-Page-Height": f"{out.height:.6g}",
            "X-Page-Unit": out.unit,
            "X-Page-Scale": f"{out.scale:.9g}",
            "X-Page-Count": str(out.n_pages),
            "X-File-Type": out.file_type,
            "Cache-Control": "no-store",
        },
    )


@router.get(
    "/{flowmap_id}",
    response_model=FlowMapDetail,
    responses=responses(404),
    summary="A flow map with its grid (SI and engineering units)",
)
async def get_flowmap(flowmap_id: str, repo: RepoDep) -> FlowMapDetail:
    return flowmap_detail(repo.get_flowmap(flowmap_id))


@router.delete(
    "/{flowmap_id}",
    status_code=204,
    responses=responses(404, 409),
    summary="Delete a flow map (409 while a queued or running run uses it)",
)
def delete_flowmap(flowmap_id: str, repo: RepoDep) -> Response:
    repo.delete_flowmap(flowmap_id)
    return Response(status_code=204)


@router.get(
    "/{flowmap_id}/csv",
    response_class=Response,
    responses={
        200: {
            "content": {"text/csv": {}},
            "description": "The CSV as uploaded, in its own encoding and dialect, except that a "
            "text cell a spreadsheet would run as a formula (starting with =, +, -, @) gets a "
            "leading '",
        },
        **responses(404),
    },
    summary="The stored CSV, with formula-like text cells neutralised",
    description="The store keeps the upload byte for byte (its SHA-256 is the map's); on the "
    "way out every text cell that starts like a spreadsheet formula, in the data, the header "
    "and the comments, after any `,`, `;` or tab, gets a leading `'`. Numbers such as -1.5 "
    "stay numbers; a file without such a cell is sent byte for byte.",
)
def get_flowmap_csv(flowmap_id: str, repo: RepoDep) -> Response:
    rec = repo.get_flowmap(flowmap_id)
    data = neutralise_stored_csv(repo.get_flowmap_csv(flowmap_id))
    return Response(
        content=data,
        media_type="text/csv",
        headers={"Content-Disposition": content_disposition(f"{rec.name}.csv")},
    )
