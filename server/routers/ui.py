"""The browser dashboard: the static page at ``/`` and the live stream its plots read.

* ``GET /`` is ``web/index.html``; the scripts, styles and the vendored uPlot are under
  ``/ui/`` (``web/`` of the repository). Everything is sent with ``Cache-Control: no-cache``
  (revalidated through ETag/Last-Modified), so an upgrade is seen at the next load. No file
  comes from a CDN: the page works offline.
* ``GET /api/runs/{id}/live`` is the dashboard's live stream, a superset of
  ``/api/runs/{id}/events``: the same ``status``, ``progress`` and ``end`` events, and each
  ``progress`` event also carries ``row``, every logged series of SPEC §6 (plus ``z1``…``z3``)
  at that instant, in SI units. The run view plots these rows while the run runs and swaps in
  the stored series (``GET /api/runs/{id}/series?every=…``) when it ends.
"""

from __future__ import annotations

from collections.abc import AsyncIterable
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Depends, FastAPI
from fastapi.responses import FileResponse
from fastapi.sse import EventSourceResponse, ServerSentEvent
from starlette.responses import Response
from starlette.staticfiles import StaticFiles
from starlette.types import Scope

from server.deps import HubDep, RepoDep, RunnerDep
from server.errors import responses
from server.jsonsafe import finite
from server.routers.runs import stream_run_events
from server.storage import RunRecord

WEB_DIR = Path(__file__).resolve().parents[2] / "web"
"""The dashboard's files (``web/`` next to ``server/``)."""
NO_CACHE = {"Cache-Control": "no-cache"}

router = APIRouter(include_in_schema=False)
api_router = APIRouter(prefix="/runs", tags=["runs"])


class _NoCacheStatic(StaticFiles):
    """Static files that the browser revalidates on every load."""

    def file_response(
        self, full_path: Any, stat_result: Any, scope: Scope, status_code: int = 200
    ) -> Response:
        response = super().file_response(full_path, stat_result, scope, status_code)
        response.headers.update(NO_CACHE)
        return response


def install(app: FastAPI) -> None:
    """Serve the dashboard: ``/`` and ``/ui/...`` (call after the API routers)."""
    app.include_router(api_router, prefix="/api")
    app.include_router(router)
    if WEB_DIR.is_dir():
        app.mount("/ui", _NoCacheStatic(directory=WEB_DIR), name="ui")


@router.get("/")
async def dashboard() -> FileResponse:
    return FileResponse(WEB_DIR / "index.html", headers=NO_CACHE)


async def existing_run(run_id: str, repo: RepoDep) -> RunRecord:
    """The run of the path, or 404 before the stream starts."""
    return repo.get_run(run_id)


@api_router.get(
    "/{run_id}/live",
    response_class=EventSourceResponse,
    responses=responses(404),
    summary="Live stream with every logged series (Server-Sent Events)",
    description=(
        "The events of `GET /api/runs/{id}/events` (`status`, `progress`, `end`); each "
        "`progress` event also holds `row`: every logged series (SPEC §6 names, SI units, "
        "plus z1, z2, z3) at that instant, or null. About 50 events per second of wall time "
        "while the run runs; the stored series are complete once `end` has come."
    ),
)
async def run_live(
    run: Annotated[RunRecord, Depends(existing_run)],
    repo: RepoDep,
    hub: HubDep,
    runner: RunnerDep,
) -> AsyncIterable[ServerSentEvent]:
    run_id = run.id

    def add_row(data: dict[str, Any]) -> dict[str, Any]:
        live = runner.latest(run_id)  # a run of milliseconds is over by now
        return {**data, "row": finite(dict(live.row)) if live is not None else None}

    async for ev in stream_run_events(run_id, repo, hub, enrich=add_row):
        yield ev
