"""The FastAPI application: ``create_app(settings)``."""

from __future__ import annotations

import asyncio
import logging
import sys
import threading
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from types import FrameType
from typing import Any

from fastapi import FastAPI

import progvalve
from progvalve.jit import refresh_cache_dir
from progvalve_server import services
from progvalve_server.calibration_jobs import CalibrationJobs
from progvalve_server.config import Settings
from progvalve_server.datalock import DataDirInUseError, lock_data_dir
from progvalve_server.deps import AppState
from progvalve_server.engine import EngineBuild
from progvalve_server.error_responses import install_error_handlers
from progvalve_server.exceptions import StorageError
from progvalve_server.jobs import JobRunner, JobTarget
from progvalve_server.limits import BodySizeLimit, Utf8JsonBody, http_protocol
from progvalve_server.quota import StoreQuota
from progvalve_server.response_cache import ListCache
from progvalve_server.routers import (
    apidocs,
    batches,
    excitation,
    flowmaps,
    health,
    measurements,
    runs,
    ui,
    validations,
    viser_proxy,
)
from progvalve_server.routers import calibrations as calibrations_router
from progvalve_server.routers import tunings as tunings_router
from progvalve_server.schemas import run_config_defs
from progvalve_server.security import WILDCARD_ADDRESSES, install_security
from progvalve_server.storage import check_store, open_repository
from progvalve_server.tuning_jobs import TuningJobs
from progvalve_server.worker import run_job

DESCRIPTION = """\
Simulate an electro-hydraulic boom on five programmable poppet valves under adaptive robust
control (ARC), using only the manufacturer's flow map. Upload flow maps, start runs, follow
their adaptive estimates live (`GET /api/runs/{id}/events`, Server-Sent Events) and sweep
run-config fields as batches.
"""

MULTIPART_OVERHEAD_BYTES = 64 * 1024


def create_app(settings: Settings | None = None, *, job_target: JobTarget = run_job) -> FastAPI:
    """Build the app; the store opens and the workers start in its lifespan."""
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        repo = open_repository(settings.resolved_database_url)
        repo.quota = StoreQuota(settings.max_store_bytes, services.config_reservation)
        if settings.load_default_flowmaps:
            services.load_default_flowmaps(repo)
        hub = ui.LiveHistoryHub()  # the event hub, keeping live rows for the dashboard
        # the kernels this process loads (the validation replay) come from the service's cache
        refresh_cache_dir(settings.resolved_cache_dir)
        # the compiled engine's build starts before the workers, which never compile
        engine = EngineBuild(
            None if settings.dask_scheduler else settings.resolved_cache_dir,
            niceness=settings.worker_niceness,
        )
        engine.start()
        runner = JobRunner(
            repo,
            hub,
            workers=settings.workers,
            progress_interval_s=settings.progress_interval_s,
            flowmap_source=lambda fm_id: services.flowmap_source(repo, fm_id),
            target=job_target,
            prestart=settings.prestart_workers,
            scheduler=settings.dask_scheduler or None,
            cache_dir=str(settings.resolved_cache_dir),
            max_attempts=settings.max_attempts,
            worker_niceness=settings.worker_niceness,
            engine=engine,
        )
        runner.start()
        if settings.prestart_workers:  # the validation replay's kernel, loaded in this process
            threading.Thread(
                target=_warm_validation,
                args=(engine,),
                name="progvalve-warm-validation",
                daemon=True,
            ).start()
        app.state.progvalve = AppState(settings=settings, repo=repo, runner=runner, hub=hub)
        app.state.calibrations = CalibrationJobs(
            repo, runner, max_upload_bytes=settings.max_upload_bytes
        )
        app.state.tunings = TuningJobs(repo, runner)
        app.state.calibrations.recover()
        app.state.tunings.recover()
        app.state.scene = None
        if settings.scene:  # viser is imported only when the 3D scene is on
            from progvalve_server.viser_scene import SceneController

            app.state.scene = await asyncio.to_thread(
                SceneController.start,
                repo,
                runner,
                port=settings.scene_port,
                token_required=settings.token is not None,
            )
        try:
            yield
        finally:
            if app.state.scene is not None:
                await asyncio.to_thread(app.state.scene.stop)
            hub.close()
            app.state.calibrations.close()
            app.state.tunings.close()
            await asyncio.to_thread(runner.stop)
            await asyncio.to_thread(engine.stop)
            repo.close()

    app = FastAPI(
        title="progvalve",
        version=progvalve.__version__,
        description=DESCRIPTION,
        lifespan=lifespan,
        docs_url=None,  # served from the package by routers.apidocs (no CDN)
        redoc_url=None,
    )
    app.add_middleware(ListCache, ttl_s=settings.list_cache_s)  # innermost: sees every write
    app.add_middleware(Utf8JsonBody)
    app.add_middleware(
        BodySizeLimit,
        max_body_bytes=settings.max_upload_bytes + MULTIPART_OVERHEAD_BYTES,
        path_limits={
            "/api/measurements": settings.max_log_bytes + MULTIPART_OVERHEAD_BYTES,
            "/api/log-channels": settings.max_log_bytes + MULTIPART_OVERHEAD_BYTES,
            "/api/flowmaps/chart": settings.max_chart_bytes + MULTIPART_OVERHEAD_BYTES,
        },
    )
    install_security(app, settings)  # token on mutating /api requests; CORS only if set
    install_error_handlers(app)
    for module in (health, flowmaps, measurements, runs, batches, excitation, validations):
        app.include_router(module.router, prefix="/api")
    app.include_router(measurements.channels_router, prefix="/api")
    app.include_router(calibrations_router.router, prefix="/api")
    app.include_router(tunings_router.router, prefix="/api")
    app.include_router(viser_proxy.api_router, prefix="/api")
    app.include_router(viser_proxy.router)
    app.include_router(apidocs.router)
    ui.install(app)  # the dashboard at / and /ui/, after the API
    _with_run_config_schemas(app)
    return app


log = logging.getLogger("progvalve.server")


def _warm_validation(engine: EngineBuild) -> None:
    """Load the validation replay's kernel once the engine's build has compiled it (this
    process compiles nothing while the build runs), so the first validation need not."""
    try:
        if engine.wait_ready():
            validations.warm_up()
    except Exception:  # warming is an optimisation only
        log.exception("could not warm up the validation replay")


def _log_to_stderr() -> None:
    """The service's own log lines (how far the engine's build has got, runs queued again
    at start) on stderr, beside uvicorn's."""
    logger = logging.getLogger("progvalve")
    if not logger.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(levelname)s:     progvalve: %(message)s"))
        logger.addHandler(handler)
        logger.setLevel(logging.INFO)


def _with_run_config_schemas(app: FastAPI) -> None:
    """Add the run config's nested schemas (Gains, ValveDeviation, ...) to the OpenAPI document."""
    build = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = build()
            components = schema.setdefault("components", {}).setdefault("schemas", {})
            for name, sub in run_config_defs().items():
                components.setdefault(name, sub)
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


def serve(settings: Settings) -> None:
    """Run the app under uvicorn with one worker (the process owns the job runner).

    Exits with a message (status 1) when another server holds the data directory
    (:mod:`progvalve_server.datalock`), or the store cannot be opened and written, e.g. a
    read-only or full data directory.
    """
    import uvicorn

    lock_error: OSError | None = None
    try:
        lock = lock_data_dir(settings.data_dir, host=settings.host, port=settings.port)
    except DataDirInUseError as exc:
        raise SystemExit(f"progvalve: cannot start: {exc}") from None
    except OSError as exc:  # the store's own check says more about an unwritable directory
        lock_error = exc
    try:
        check_store(settings.resolved_database_url)
    except StorageError as exc:
        raise SystemExit(f"progvalve: cannot start: {exc}") from None
    if lock_error is not None:
        raise SystemExit(
            f"progvalve: cannot start: cannot lock the data directory {settings.data_dir}: "
            f"{lock_error}"
        )
    _log_to_stderr()
    app = create_app(settings)

    class Server(uvicorn.Server):
        def handle_exit(self, sig: int, frame: FrameType | None) -> None:
            # uvicorn waits for open responses before the lifespan ends: close live streams
            state = getattr(app.state, "progvalve", None)
            if state is not None:
                state.hub.close()
            super().handle_exit(sig, frame)

    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        workers=1,
        log_level="info",
        timeout_graceful_shutdown=5,
        timeout_keep_alive=settings.keep_alive_s,
        http=http_protocol(
            settings.request_head_timeout_s,
            settings.request_body_timeout_s,
            settings.send_timeout_s,
        ),
    )
    print(
        f"progvalve serving on http://{settings.host}:{settings.port}/ "
        f"(API docs at /docs; data in {settings.data_dir.resolve()})",
        flush=True,
    )
    if settings.host.strip() in WILDCARD_ADDRESSES and not settings.allowed_host_list:
        print(
            f"progvalve: listening on every interface ({settings.host}), but only loopback "
            "names are accepted in Host: list the names clients use in "
            "PROGVALVE_ALLOWED_HOSTS",
            file=sys.stderr,
            flush=True,
        )
    try:
        Server(config).run()
    finally:
        lock.release()
