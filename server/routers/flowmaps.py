"""Flow maps: ``/api/flowmaps`` (list, upload) and ``/api/flowmaps/{id}`` (get, delete, csv).

A map is a ``catalogue`` map (a manufacturer's, uploaded or shipped) or a ``calibrated`` one
(estimated from logged runs by a calibration); the list can be filtered by ``kind``. An upload
whose bytes have the SHA-256 of a stored catalogue map is not stored again: the answer is 409
with ``existing``, the stored map, so that a client can offer it instead.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, File, Form, Response, UploadFile
from fastapi.responses import JSONResponse

from progvalve_server import services
from progvalve_server.deps import RepoDep, SettingsDep
from progvalve_server.error_responses import responses
from progvalve_server.schemas import FlowMapDetail, FlowMapSummary, flowmap_detail, flowmap_summary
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
