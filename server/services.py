"""Operations behind the routers: storing flow maps, creating runs and batches.

Each function validates everything first and then stores in one repository call, so a
refused request changes nothing.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import threading
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import cache
from typing import Any

import progvalve
from progvalve import ConfigError, RunConfig, parse_flowmap_csv
from progvalve.config import DEFAULT_SUBSTEPS, duration_message
from progvalve.flowmap import default_flowmap_paths, default_flowmap_sha256
from progvalve.valves import N_VALVES
from progvalve.vocabulary import run_label
from progvalve_server.config import Settings
from progvalve_server.error_responses import config_errors
from progvalve_server.exceptions import (
    InvalidInputError,
    NotFoundError,
    PayloadTooLargeError,
    QueueFullError,
)
from progvalve_server.jobs import JobRunner
from progvalve_server.quota import run_reservation
from progvalve_server.storage import (
    BatchRecord,
    FlowMapKind,
    FlowMapRecord,
    Repository,
    RunRecord,
    utc_now,
)
from progvalve_server.sweeps import expand, field_loc

log = logging.getLogger("progvalve.server")

DEFAULTS_META_KEY = "default_flowmaps_sha256"
"""Meta entry listing the shipped maps already loaded once (so a deleted one stays deleted)."""


def new_id(prefix: str) -> str:
    """A short random id such as ``run-3f2a9c0d1e4b``."""
    return f"{prefix}-{uuid.uuid4().hex[:12]}"


# ----------------------------------------------------------------------------- flow maps


def store_flowmap(
    repo: Repository,
    data: bytes,
    *,
    name: str,
    max_current_ma: float | None,
    max_bytes: int,
    source: str = "upload",
    kind: FlowMapKind = "catalogue",
    provenance: dict[str, Any] | None = None,
    notes: Sequence[str] = (),
) -> FlowMapRecord:
    """Parse, validate and store a flow-map CSV; raises FlowMapError or PayloadTooLargeError.

    A map digitised from a chart comes with source ``chart``, its ``provenance`` and the
    reading's ``notes`` (stored after the parser's warnings)."""
    if len(data) > max_bytes:
        raise PayloadTooLargeError(
            f"the file is {len(data)} bytes, more than the limit of {max_bytes} bytes"
        )
    fm = parse_flowmap_csv(data, name=name, max_current_ma=max_current_ma, max_bytes=max_bytes)
    rec = FlowMapRecord(
        id=new_id("fm"),
        name=name,
        sha256=hashlib.sha256(data).hexdigest(),
        source="chart" if source == "chart" else "default" if source == "default" else "upload",
        created_at=utc_now(),
        size_bytes=len(data),
        warnings=(*fm.warnings, *notes),
        comments=tuple(fm.comments),
        max_current_ma=max_current_ma,
        grid={
            "command_pct": fm.command_pct.tolist(),
            "dp_pa": fm.dp_pa.tolist(),
            "q_m3_s": fm.q_m3_s.tolist(),
            "cracking_pct": fm.cracking_pct.tolist(),
        },
        kind=kind,
        provenance=provenance,
    )
    repo.add_flowmap(rec, data)
    return rec


def existing_flowmap(
    repo: Repository, data: bytes, kind: FlowMapKind = "catalogue", source: str = "upload"
) -> FlowMapRecord | None:
    """The map of ``kind`` and ``source`` (``upload``, or ``chart`` for the CSV a chart made)
    whose CSV bytes have the SHA-256 of ``data``, if any.

    The shipped maps are not compared: they are loaded once by SHA-256 themselves, and a user
    may upload a copy of one under their own name.
    """
    sha = hashlib.sha256(data).hexdigest()
    return next(
        (
            fm
            for fm in repo.list_flowmaps()
            if fm.sha256 == sha and fm.kind == kind and fm.source == source
        ),
        None,
    )


def load_default_flowmaps(repo: Repository) -> list[FlowMapRecord]:
    """Store the shipped maps not loaded before (by sha256); returns the new records."""
    seen = set(json.loads(repo.get_meta(DEFAULTS_META_KEY) or "[]"))
    stored = {fm.sha256 for fm in repo.list_flowmaps()}
    added = []
    for path in default_flowmap_paths():
        data = path.read_bytes()
        sha = hashlib.sha256(data).hexdigest()
        if sha in seen:
            continue
        seen.add(sha)
        if sha in stored:
            continue
        name = path.name.rsplit(".", 1)[0]
        added.append(
            store_flowmap(
                repo,
                data,
                name=name,
                max_current_ma=None,
                max_bytes=max(len(data), 1),
                source="default",
            )
        )
    repo.set_meta(DEFAULTS_META_KEY, json.dumps(sorted(seen)))
    return added


@cache
def library_default_sha256() -> str:
    """SHA-256 of the CSV of the library's default map (used when a run names no map)."""
    return default_flowmap_sha256()


def flowmap_source(repo: Repository, flowmap_id: str) -> tuple[bytes, str, float | None]:
    """CSV bytes, name and max current of a stored map, for a worker."""
    rec = repo.get_flowmap(flowmap_id)
    return repo.get_flowmap_csv(flowmap_id), rec.name, rec.max_current_ma


def flowmap_sha256(repo: Repository, flowmap_id: str | None) -> str:
    """SHA-256 of a stored map's CSV, or of the library's default map for None."""
    if flowmap_id is None:
        return library_default_sha256()
    return repo.get_flowmap(flowmap_id).sha256


def check_valve_flowmap_ids(repo: Repository, ids: Any) -> list[str | None]:
    """Validate a run's ``valve_flowmap_ids``: five stored map ids or nulls (422 otherwise)."""
    loc: tuple[str | int, ...] = ("body", "valve_flowmap_ids")
    if not isinstance(ids, list) or len(ids) != N_VALVES:
        raise InvalidInputError(
            loc, f"must be a list of {N_VALVES} flow-map ids or nulls, got {ids!r}"
        )
    out: list[str | None] = []
    for i, fm_id in enumerate(ids):
        if fm_id is not None and not isinstance(fm_id, str):
            raise InvalidInputError((*loc, i), f"must be a flow-map id or null, got {fm_id!r}")
        if fm_id is not None and not repo.flowmap_exists(fm_id):
            raise InvalidInputError((*loc, i), f"unknown flow map {fm_id!r}")
        out.append(fm_id)
    return out


# ---------------------------------------------------------------------------------- runs


@dataclass(frozen=True)
class RunLimits:
    """Resource limits of runs created through the API (the service's settings).

    Parameters
    ----------
    max_duration_s:
        Longest simulated ``duration_s`` of one run, s.
    max_queued:
        Most runs waiting in the queue; a request that would exceed it is refused (429).
    max_logged_values:
        Most logged values (samples × series) of one run (422 beyond).
    max_plant_steps:
        Most plant integration steps of one run (422 beyond).
    """

    max_duration_s: float | None = None
    max_queued: int | None = None
    max_logged_values: int | None = None
    max_plant_steps: int | None = None


def run_limits(settings: Settings) -> RunLimits:
    """The limits of runs created through the API, from the service settings."""
    return RunLimits(
        max_duration_s=settings.max_duration_s,
        max_queued=settings.max_queued,
        max_logged_values=settings.max_logged_values,
        max_plant_steps=settings.max_plant_steps,
    )


N_SERIES = len(progvalve.SERIES_NAMES)
"""Series every run logs (:data:`progvalve.SERIES_NAMES`)."""
_DEFAULT_DT_S = RunConfig().dt_control_s
MAX_LOG_EVERY = 10_000
"""The library's largest ``log_every`` (:meth:`RunConfig.validate`)."""


def run_cost(cfg: RunConfig) -> tuple[int, int]:
    """(logged values, plant steps) of a run of ``cfg`` (:meth:`RunConfig.cost`)."""
    return cfg.cost(N_SERIES)


def config_reservation(config: Mapping[str, Any]) -> int:
    """Store bytes reserved for a run of a stored config (:func:`run_reservation`)."""
    plain = {k: v for k, v in config.items() if k != "valve_flowmap_ids"}
    return run_reservation(run_cost(RunConfig.from_dict(plain))[0])


def _reserve(repo: Repository, runs: Sequence[RunRecord], what: str) -> Callable[[], None]:
    """Reserve the store room of ``runs``' series (507/413 when it does not fit); returns
    the function that gives it back."""
    quota = repo.quota
    if quota is None:
        return lambda: None
    sizes = {r.id: config_reservation(r.config) for r in runs}
    return quota.admit(repo, repo.used_bytes(), sizes, what)


def check_cost(
    cfg: RunConfig,
    limits: RunLimits | None,
    loc: Callable[[str], tuple[str | int, ...]] = lambda f: ("body", f),
    where: str = "",
) -> None:
    """Refuse a run whose logged values or plant steps are over the server's limits (422
    naming the fields, the figure and the limit), before anything is stored.

    ``loc(field)`` locates a run-config field in the request; ``where`` is added to the
    message (which run of a batch).
    """
    if limits is None:
        return
    values, steps = run_cost(cfg)
    n = cfg.n_samples
    cause = "dt_control_s" if cfg.dt_control_s < _DEFAULT_DT_S else "duration_s"
    most = limits.max_logged_values
    if most is not None and values > most:
        samples = values // N_SERIES
        need = n // max(most // N_SERIES, 1) + 1
        remedy = (
            f"raise log_every to at least {need}, or shorten duration_s"
            if need <= MAX_LOG_EVERY
            else "shorten duration_s or raise dt_control_s"
        )
        raise InvalidInputError(
            loc(cause),
            f"the run would log {values:,} values ({N_SERIES} series × {samples:,} samples "
            f"of duration_s {cfg.duration_s:g} s / dt_control_s {cfg.dt_control_s:g} s / "
            f"log_every {cfg.log_every}), more than this server's limit of {most:,} "
            f"(PROGVALVE_MAX_LOGGED_VALUES){where}; {remedy}",
            field=cause,
            kind="config_error",
        )
    most = limits.max_plant_steps
    if most is not None and steps > most:
        integrator, substeps = cfg.plant_steps()
        if substeps > DEFAULT_SUBSTEPS[integrator] and cause == "duration_s":
            cause = "plant_substeps"
        raise InvalidInputError(
            loc(cause),
            f"the run would take {steps:,} plant steps ({n:,} controller samples of "
            f"duration_s {cfg.duration_s:g} s / dt_control_s {cfg.dt_control_s:g} s × "
            f"plant_substeps {substeps}), more than this server's limit of "
            f"{most:,} (PROGVALVE_MAX_PLANT_STEPS){where}; use fewer plant_substeps, a "
            "larger dt_control_s or a shorter duration_s",
            field=cause,
            kind="config_error",
        )


_admission = threading.Lock()
"""Serialises the queue-length check with the store and enqueue of new runs."""


def _check_duration(value: Any, limits: RunLimits | None, loc: tuple[str | int, ...]) -> None:
    """Refuse a ``duration_s`` over the server's limit, in the library's wording.

    Called on the raw request values, so a duration over both the server's and the
    library's limit, or one not above 0, is refused naming the server's (the smaller) one.
    """
    if limits is None or limits.max_duration_s is None:
        return
    number = isinstance(value, int | float) and not isinstance(value, bool)
    if number and not 0.0 < value <= limits.max_duration_s:
        raise InvalidInputError(
            loc,
            duration_message(value, limits.max_duration_s),
            field="duration_s",
            kind="config_error",
        )


MAX_NAME_CHARS = 200
"""Longest name of a run or batch."""


def check_name(value: Any, loc: tuple[str | int, ...]) -> str | None:
    """A run's or batch's optional ``name``: a string of at most 200 printable characters."""
    if value is None:
        return None
    if not isinstance(value, str):
        raise InvalidInputError(loc, f"must be a string, got {value!r}", field="name")
    name = value.strip()
    if len(name) > MAX_NAME_CHARS:
        raise InvalidInputError(
            loc, f"must be at most {MAX_NAME_CHARS} characters, got {len(name)}", field="name"
        )
    if any(not c.isprintable() for c in name):
        raise InvalidInputError(loc, "must not contain control characters", field="name")
    return name or None


def _check_queue(runner: JobRunner, n_new: int, limits: RunLimits | None) -> None:
    if limits is None or limits.max_queued is None:
        return
    queued = runner.queued_count()
    if queued + n_new > limits.max_queued:
        raise QueueFullError(
            f"{queued} runs are queued and this request adds {n_new}, more than the limit of "
            f"{limits.max_queued} queued runs; retry when some have finished"
        )


def _run_record(
    repo: Repository,
    cfg: RunConfig,
    *,
    flowmap_loc: tuple[str | int, ...],
    batch_id: str | None = None,
    batch_index: int | None = None,
    swept: dict[str, Any] | None = None,
    name: str | None = None,
) -> RunRecord:
    if cfg.flowmap_id is not None:
        try:
            fm = repo.get_flowmap(cfg.flowmap_id)
        except NotFoundError:
            raise InvalidInputError(
                flowmap_loc, f"unknown flow map {cfg.flowmap_id!r}", field="flowmap_id"
            ) from None
        sha, map_name = fm.sha256, fm.name
    else:
        sha, map_name = library_default_sha256(), None
    config = cfg.to_dict()
    return RunRecord(
        id=new_id("run"),
        status="queued",
        progress=0.0,
        config=config,
        label=run_label(cfg, map_name),
        created_at=utc_now(),
        flowmap_id=cfg.flowmap_id,
        flowmap_sha256=sha,
        progvalve_version=progvalve.__version__,
        seed=cfg.seed,
        batch_id=batch_id,
        batch_index=batch_index,
        swept=swept,
        name=name,
    )


def parse_config(config: Mapping[str, Any]) -> RunConfig:
    """Validate a run config; its bad fields become one InvalidInputError located in the body
    that names every one of them (:func:`~progvalve_server.error_responses.config_errors`)."""
    try:
        return RunConfig.from_dict(config)
    except ConfigError as exc:
        first, *more = (
            InvalidInputError(
                ("body", *field_loc(e.field)), e.message, field=e.field, kind="config_error"
            )
            for e in config_errors(config, exc)
        )
        raise InvalidInputError(
            first.loc, first.message, field=first.field, kind=first.kind, also=tuple(more)
        ) from None


def create_run(
    repo: Repository,
    runner: JobRunner,
    config: Mapping[str, Any],
    *,
    limits: RunLimits | None = None,
) -> RunRecord:
    """Validate, store and queue one run (422 beyond ``limits.max_duration_s``, 429 when the
    queue is full)."""
    config = dict(config)
    valve_ids = config.pop("valve_flowmap_ids", None)  # per-valve maps the controller uses
    name = check_name(config.pop("name", None), ("body", "name"))
    _check_duration(config.get("duration_s"), limits, ("body", "duration_s"))
    cfg = parse_config(config)
    check_cost(cfg, limits)
    rec = _run_record(repo, cfg, flowmap_loc=("body", "flowmap_id"), name=name)
    if valve_ids is not None:
        ids = tuple(check_valve_flowmap_ids(repo, valve_ids))
        map_name = None if rec.flowmap_id is None else repo.get_flowmap(rec.flowmap_id).name
        rec = dataclasses.replace(
            rec,
            valve_flowmap_ids=ids,
            label=run_label(cfg, map_name, calibrated_maps=any(ids)),
        )
    with _admission:
        _check_queue(runner, 1, limits)
        undo = _reserve(repo, [rec], "the run's series")
        try:
            repo.add_runs([rec])
        except NotFoundError as exc:  # the map was deleted in between
            undo()
            raise InvalidInputError(("body", "flowmap_id"), str(exc), field="flowmap_id") from None
        except BaseException:
            undo()
            raise
        runner.enqueue([rec])
    return rec


def create_batch(
    repo: Repository,
    runner: JobRunner,
    base: dict[str, Any],
    sweep: Sequence[tuple[str, Sequence[Any]]],
    *,
    max_runs: int,
    limits: RunLimits | None = None,
    name: str | None = None,
) -> tuple[BatchRecord, list[RunRecord]]:
    """Expand, validate, store and queue a batch (all or nothing)."""
    name = check_name(name, ("body", "name"))
    swept_duration = any(p == "duration_s" for p, _ in sweep)
    duration_loc: tuple[str | int, ...] = (
        ("body", "sweep", "duration_s") if swept_duration else ("body", "base", "duration_s")
    )
    for p, values in sweep:
        for v in values if p == "duration_s" else ():
            _check_duration(v, limits, duration_loc)
    if not swept_duration:
        _check_duration(base.get("duration_s"), limits, duration_loc)
    combos = expand(base, sweep, max_runs=max_runs)
    batch = BatchRecord(
        id=new_id("batch"),
        base=dict(base),
        sweep=tuple((p, tuple(v)) for p, v in sweep),
        n_runs=len(combos),
        created_at=utc_now(),
        name=name,
    )
    runs = []
    swept_flowmap = any(p == "flowmap_id" for p, _ in sweep)
    loc: tuple[str | int, ...] = (
        ("body", "sweep", "flowmap_id") if swept_flowmap else ("body", "base", "flowmap_id")
    )
    swept_paths = {p for p, _ in sweep}

    def cost_loc(field: str) -> tuple[str | int, ...]:
        return ("body", "sweep", field) if field in swept_paths else ("body", "base", field)

    for i, (swept, cfg) in enumerate(combos):
        at = f" (run {i} of the batch: {', '.join(f'{p} = {v!r}' for p, v in swept.items())})"
        check_cost(cfg, limits, cost_loc, at if swept else "")
    for i, (swept, cfg) in enumerate(combos):
        runs.append(
            _run_record(repo, cfg, flowmap_loc=loc, batch_id=batch.id, batch_index=i, swept=swept)
        )
    with _admission:
        _check_queue(runner, len(runs), limits)
        undo = _reserve(repo, runs, f"the series of the batch's {len(runs)} runs")
        try:
            repo.add_runs(runs, batch)
        except NotFoundError as exc:
            undo()
            raise InvalidInputError(loc, str(exc), field="flowmap_id") from None
        except BaseException:
            undo()
            raise
        runner.enqueue(runs)
    return batch, runs
