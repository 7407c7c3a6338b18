"""Persistent store of flow maps, runs, their series, batches, calibrations and tunings.

:class:`Repository` is the interface the routers and the job runner use; it speaks in the
record dataclasses below and never in SQL. :class:`SqliteRepository` implements it on a
WAL-mode SQLite file with one connection per thread. A PostgreSQL implementation would
provide the same methods.

Each method that changes state runs in one transaction, so a refused request changes nothing.
A failing store (disk full, read-only data directory, I/O error, lock timeout) raises
:class:`~progvalve_server.exceptions.StorageError` after the transaction was rolled back, so a
record is written whole or not at all.
"""

from __future__ import annotations

import contextlib
import functools
import io
import json
import os
import shutil
import sqlite3
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any, BinaryIO, Literal, Protocol

from progvalve.config import RunConfig
from progvalve_server import db
from progvalve_server.exceptions import ConflictError, NotFoundError, StorageError
from progvalve_server.measurement_store import MeasurementRepository, SqliteMeasurements
from progvalve_server.quota import StoreQuota
from progvalve_server.series_archive import archive_fields

FlowMapKind = Literal["catalogue", "calibrated"]
FlowMapSource = Literal["upload", "default", "chart"]
RunStatus = Literal["queued", "running", "done", "failed", "cancelled"]
RUN_STATUSES: tuple[RunStatus, ...] = ("queued", "running", "done", "failed", "cancelled")
ACTIVE_STATUSES: tuple[RunStatus, ...] = ("queued", "running")


def is_finished(status: str) -> bool:
    """True for a run that has reached done, failed or cancelled."""
    return status not in ACTIVE_STATUSES


INTERRUPTED = "interrupted"
"""Error of a run that was running when the service stopped."""


def utc_now() -> str:
    """Current time as an ISO 8601 UTC timestamp with milliseconds."""
    return datetime.now(UTC).isoformat(timespec="milliseconds")


@dataclass(frozen=True)
class FlowMapRecord:
    """A stored flow map; ``grid`` holds the parsed arrays in SI units (see ``FlowMap``)."""

    id: str
    name: str
    sha256: str
    source: FlowMapSource
    created_at: str
    size_bytes: int
    warnings: tuple[str, ...]
    comments: tuple[str, ...]
    max_current_ma: float | None
    grid: dict[str, Any]
    kind: FlowMapKind = "catalogue"
    """``catalogue``: a manufacturer's map (uploaded or shipped); ``calibrated``: estimated
    from logged runs by a calibration."""
    provenance: dict[str, Any] | None = None
    """Of a map digitised from a chart (source ``chart``): the chart file's SHA-256, page,
    spec and the points read off each curve. Read by :meth:`Repository.get_flowmap` only (a
    list leaves it out)."""


@dataclass(frozen=True)
class RunRecord:
    """A stored run. ``config`` is the full normalised run config (``RunConfig.to_dict``)."""

    id: str
    status: RunStatus
    progress: float
    config: dict[str, Any]
    created_at: str
    flowmap_id: str | None
    flowmap_sha256: str
    progvalve_version: str
    seed: int
    metrics: dict[str, Any] | None = None
    error: str | None = None
    started_at: str | None = None
    finished_at: str | None = None
    wall_s: float | None = None
    batch_id: str | None = None
    batch_index: int | None = None
    swept: dict[str, Any] | None = None
    name: str | None = None
    """The name given to the run when it was created, if any."""
    label: str | None = None
    """Default label composed at creation (controller, payload, map, valves, ...)."""
    attempts: int = 0
    """How many times a worker started the run."""
    note: str | None = None
    """What happened to the run besides its status, e.g. re-queued after an interruption."""
    final: dict[str, Any] | None = None
    """The last live values of the run, ``{"fraction": f, "row": {...}}``, once finished."""
    valve_flowmap_ids: tuple[str | None, ...] | None = None
    """The stored maps the controller believes, one per valve (None: the run's catalogue map
    for that valve), when they differ from the catalogue map; None for none."""
    config_json: str | None = field(default=None, repr=False, compare=False)
    """``config`` as stored (JSON text), when read from the store: the key under which
    :attr:`run_config` is kept once read."""

    @property
    def finished(self) -> bool:
        """True once the run has reached done, failed or cancelled."""
        return is_finished(self.status)

    @functools.cached_property
    def run_config(self) -> RunConfig:
        """The stored config as the library reads it (:meth:`RunConfig.from_dict`). A config
        read from the store is read once and kept (:data:`PARSED_CONFIGS` of them): every
        ``GET /api/runs/{id}`` needs it, and reading one costs about a third of a
        millisecond."""
        if self.config_json is not None:
            return _stored_config(self.config_json)
        return RunConfig.from_dict(self.config)


PARSED_CONFIGS = 1024
"""How many stored configs :attr:`RunRecord.run_config` keeps read (RunConfig is frozen)."""


@functools.lru_cache(maxsize=PARSED_CONFIGS)
def _stored_config(config_json: str) -> RunConfig:
    return RunConfig.from_dict(json.loads(config_json))


@dataclass(frozen=True)
class BatchRun:
    """What a batch's status and metrics table show of one of its runs (no config, no last
    row: a batch of a thousand runs is read in milliseconds)."""

    id: str
    status: RunStatus
    swept: dict[str, Any] | None
    metrics: dict[str, Any] | None
    error: str | None

    @property
    def finished(self) -> bool:
        """True once the run has reached done, failed or cancelled."""
        return is_finished(self.status)

    @classmethod
    def of(cls, run: RunRecord) -> BatchRun:
        return cls(run.id, run.status, run.swept, run.metrics, run.error)


@dataclass(frozen=True)
class BatchRecord:
    """A stored batch: the base config and the sweep as ordered (path, values) pairs."""

    id: str
    base: dict[str, Any]
    sweep: tuple[tuple[str, tuple[Any, ...]], ...]
    n_runs: int
    created_at: str
    name: str | None = None


@dataclass(frozen=True)
class SeriesBlob:
    """A run's logged series as stored: ``format`` 'pvs1', or 'npz' (numpy's savez_compressed)
    for runs stored before (:mod:`progvalve_server.series_archive` reads both)."""

    format: str
    n_rows: int
    data: bytes


@dataclass(frozen=True)
class SeriesInfo:
    """What a stored series holds, known without reading its data: its fields in stored
    order and its number of samples (each field is ``n_rows`` float64 values)."""

    format: str
    n_rows: int
    fields: tuple[str, ...]


def npz_fields(data: bytes | BinaryIO) -> tuple[str, ...]:
    """Field names of a stored series archive (either format), from its directory (nothing
    decompressed)."""
    return archive_fields(data)


@dataclass(frozen=True)
class RunOutcome:
    """What a finished job reports back, to be stored with its run."""

    status: RunStatus
    metrics: dict[str, Any] | None
    error: str | None
    wall_s: float | None
    series: SeriesBlob | None = None
    finished_at: str = field(default_factory=utc_now)
    final: dict[str, Any] | None = None
    """The run's last live values (see :attr:`RunRecord.final`)."""


JobStatus = Literal["queued", "running", "done", "failed", "cancelled"]
"""States of a calibration or a tuning."""


@dataclass(frozen=True)
class CalibrationRecord:
    """A stored calibration: its request (run ids, catalogue map) and, once done, its result."""

    id: str
    status: JobStatus
    request: dict[str, Any]
    created_at: str
    result: dict[str, Any] | None = None
    error: str | None = None
    finished_at: str | None = None


@dataclass(frozen=True)
class TuningRecord:
    """A stored tuning: its request, its progress while it runs and, once done, its result."""

    id: str
    status: JobStatus
    request: dict[str, Any]
    progress: dict[str, Any]
    created_at: str
    result: dict[str, Any] | None = None
    error: str | None = None
    finished_at: str | None = None


JobKind = Literal["calibrations", "tunings"]
"""The two kinds of analysis jobs; also the names of their tables."""


class Repository(MeasurementRepository, Protocol):
    """Storage interface of the service (one implementation per database backend)."""

    quota: StoreQuota | None
    """The store's quota; None: writes are limited by the disk only."""

    def close(self) -> None: ...
    def used_bytes(self) -> int: ...

    # meta
    def get_meta(self, key: str) -> str | None: ...
    def set_meta(self, key: str, value: str) -> None: ...

    # flow maps
    def add_flowmap(self, rec: FlowMapRecord, csv: bytes) -> None: ...
    def get_flowmap(self, flowmap_id: str) -> FlowMapRecord: ...
    def get_flowmap_csv(self, flowmap_id: str) -> bytes: ...
    def list_flowmaps(self) -> list[FlowMapRecord]: ...
    def flowmap_exists(self, flowmap_id: str) -> bool: ...
    def delete_flowmap(self, flowmap_id: str) -> None: ...

    # runs
    def add_runs(self, runs: Sequence[RunRecord], batch: BatchRecord | None = None) -> None: ...
    def get_run(self, run_id: str) -> RunRecord: ...
    def list_runs(
        self,
        *,
        status: RunStatus | None = None,
        batch_id: str | None = None,
        limit: int = 100,
        offset: int = 0,
    ) -> list[RunRecord]: ...
    def count_runs(self) -> int: ...
    def delete_run(self, run_id: str) -> RunRecord: ...
    def mark_running(self, run_id: str) -> bool: ...
    def set_progress(self, run_id: str, progress: float) -> None: ...
    def finish_run(self, run_id: str, outcome: RunOutcome, *, only_if: RunStatus) -> bool: ...
    def fail_running(self, error: str, run_ids: Sequence[str] | None = None) -> list[str]: ...
    def queued_runs(self) -> list[RunRecord]: ...
    def active_run_ids(self) -> set[str]: ...
    def run_config(self, run_id: str) -> dict[str, Any] | None: ...
    def get_series(self, run_id: str) -> SeriesBlob | None: ...
    def series_info(self, run_id: str) -> SeriesInfo | None: ...
    def open_series(self, run_id: str) -> contextlib.AbstractContextManager[BinaryIO | None]: ...
    def recover_interrupted(self, max_attempts: int) -> tuple[list[str], list[str]]: ...
    def requeue_running(self, run_ids: Sequence[str], note: str) -> list[str]: ...

    # calibrations and tunings
    def add_calibration(self, rec: CalibrationRecord) -> None: ...
    def get_calibration(self, calibration_id: str) -> CalibrationRecord: ...
    def list_calibrations(self, limit: int = 100) -> list[CalibrationRecord]: ...
    def add_tuning(self, rec: TuningRecord) -> None: ...
    def get_tuning(self, tuning_id: str) -> TuningRecord: ...
    def list_tunings(self, limit: int = 100) -> list[TuningRecord]: ...
    def set_tuning_progress(self, tuning_id: str, progress: dict[str, Any]) -> None: ...
    def count_active_jobs(self, kind: JobKind) -> int: ...
    def start_job(self, kind: JobKind, job_id: str) -> bool: ...
    def finish_job(
        self,
        kind: JobKind,
        job_id: str,
        status: JobStatus,
        result: dict[str, Any] | None,
        error: str | None,
    ) -> bool: ...
    def requeue_jobs(self, kind: JobKind) -> list[str]: ...

    # batches
    def get_batch(self, batch_id: str) -> BatchRecord: ...
    def list_batches(self) -> list[BatchRecord]: ...
    def batch_runs(self, batch_id: str) -> list[BatchRun]: ...
    def batch_counts(self, batch_ids: Sequence[str]) -> dict[str, dict[str, int]]: ...


def open_repository(url: str) -> Repository:
    """The repository of a database URL (only ``sqlite:///`` is implemented).

    Raises :class:`StorageError` naming the file when the store cannot be created, opened,
    migrated or written (e.g. a read-only or full data directory).
    """
    return SqliteRepository(url)


def check_store(url: str) -> None:
    """Open the store of ``url``, migrate it and write to it once, then close it.

    Run before the service starts listening, so a read-only, full or unreachable data
    directory is a clear error at start rather than at the first write. Raises
    :class:`StorageError`.
    """
    repo = SqliteRepository(url)
    try:
        repo.set_meta("last_start_at", utc_now())
    finally:
        repo.close()


SQLITE_FULL = 13
"""SQLite's result code of a full disk (``database or disk is full``)."""


def storage_error(exc: BaseException, doing: str) -> StorageError:
    """A :class:`StorageError` for a failed SQLite or file-system operation."""
    code = getattr(exc, "sqlite_errorcode", None)
    text = str(exc) or type(exc).__name__
    full = (code is not None and code & 0xFF == SQLITE_FULL) or "disk is full" in text
    if full or "No space left" in text:
        return StorageError(f"{doing}: the disk is full ({text}); nothing was stored", full=True)
    if "readonly" in text or "read-only" in text.lower():
        return StorageError(f"{doing}: the store is read-only ({text})")
    return StorageError(f"{doing}: {text}")


MIN_FREE_BYTES = 1024 * 1024
"""Less free space than this on the store's disk is reported as a full disk."""


def _hint(path: str) -> str:
    """Why a store file may not open: its directory is read-only, or its disk is full."""
    directory = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(directory):
        return ""
    if not os.access(directory, os.W_OK):
        return (
            f" (the directory {directory} is not writable: a read-only file system or "
            "no permission)"
        )
    with contextlib.suppress(OSError):
        if shutil.disk_usage(directory).free < MIN_FREE_BYTES:
            return f" (the disk holding {directory} is full)"
    return ""


def _is_storage_failure(exc: BaseException) -> bool:
    """An error of the store itself (I/O, full, read-only, locked, corrupt), not of the SQL."""
    if isinstance(exc, sqlite3.IntegrityError | sqlite3.ProgrammingError | sqlite3.InterfaceError):
        return False
    return isinstance(exc, sqlite3.OperationalError | sqlite3.DatabaseError | OSError)


_RUN_COLUMNS = (
    "id, status, progress, config_json, metrics_json, error, created_at, started_at, "
    "finished_at, wall_s, flowmap_id, flowmap_sha256, progvalve_version, seed, batch_id, "
    "batch_index, swept_json, name, label, attempts, note, final_json, valve_flowmap_ids_json"
)
_FLOWMAP_COLUMNS = (
    "id, name, sha256, source, length(csv) AS size_bytes, grid_json, warnings_json, "
    "comments_json, max_current_ma, created_at, kind"
)


class SqliteRepository(SqliteMeasurements):
    """:class:`Repository` on a SQLite file, one connection per thread.

    In WAL mode readers never wait for the writer, so the event loop can read while a worker
    thread stores a series; writers take SQLite's write lock with ``BEGIN IMMEDIATE``.
    """

    def __init__(self, url: str) -> None:
        self._url = url
        self.quota: StoreQuota | None = None
        self._local = threading.local()
        self._lock = threading.Lock()
        self._connections: list[sqlite3.Connection] = []
        self._closed = False
        where = url[len(db.SQLITE_PREFIX) :] if url.startswith(db.SQLITE_PREFIX) else url
        try:
            conn = db.connect(url)  # creates and migrates the store
        except (sqlite3.Error, OSError) as exc:
            if not _is_storage_failure(exc):
                raise
            raise storage_error(exc, f"cannot open the store {where}{_hint(where)}") from exc
        self._adopt(conn)

    def _adopt(self, conn: sqlite3.Connection) -> None:
        with self._lock:
            if self._closed:
                conn.close()
                raise RuntimeError("the repository is closed")
            self._connections.append(conn)
        self._local.conn = conn

    @property
    def _conn(self) -> sqlite3.Connection:
        conn: sqlite3.Connection | None = getattr(self._local, "conn", None)
        if conn is None:
            try:
                conn = db.open_connection(self._url)
            except (sqlite3.Error, OSError) as exc:
                if not _is_storage_failure(exc):
                    raise
                raise storage_error(exc, "cannot open the store") from exc
            self._adopt(conn)
        return conn

    def close(self) -> None:
        with self._lock:
            self._closed = True
            connections, self._connections = self._connections, []
        for conn in connections:
            conn.close()

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        """One write transaction: all of it is committed, or none of it (rolled back)."""
        conn = self._conn
        try:
            conn.execute("BEGIN IMMEDIATE")
        except sqlite3.Error as exc:
            if not _is_storage_failure(exc):
                raise
            raise storage_error(exc, "cannot write to the store") from exc
        try:
            yield conn
            conn.execute("COMMIT")
        except BaseException as exc:
            # after a failed COMMIT (disk full, I/O error) SQLite may already have rolled back
            if conn.in_transaction:
                with contextlib.suppress(sqlite3.Error):
                    conn.execute("ROLLBACK")
            if isinstance(exc, sqlite3.Error) and _is_storage_failure(exc):
                raise storage_error(exc, "cannot write to the store") from exc
            raise

    def used_bytes(self) -> int:
        """Bytes of live data in the store: its pages less the free ones."""
        return _used_bytes(self._conn)

    def _check_room(
        self, conn: sqlite3.Connection, what: str, nbytes: int, *, pending: bool = True
    ) -> None:
        """Refuse a write of ``nbytes`` that the quota has no room for (inside its
        transaction, so the size seen is the one written to); ``pending``: count the
        reservations of the queued and running runs too."""
        quota = self.quota
        if quota is None:
            return
        reserved = quota.pending(self) if pending else 0
        quota.check(what, nbytes, _used_bytes(conn), reserved)

    def _query(self, sql: str, params: Sequence[Any] = ()) -> list[sqlite3.Row]:
        try:
            return self._conn.execute(sql, params).fetchall()
        except sqlite3.Error as exc:
            if not _is_storage_failure(exc):
                raise
            raise storage_error(exc, "cannot read the store") from exc

    # ------------------------------------------------------------------------------ meta

    def get_meta(self, key: str) -> str | None:
        rows = self._query("SELECT value FROM meta WHERE key = ?", (key,))
        return str(rows[0]["value"]) if rows else None

    def set_meta(self, key: str, value: str) -> None:
        with self._tx() as c:
            c.execute(
                "INSERT INTO meta (key, value) VALUES (?, ?) "
                "ON CONFLICT(key) DO UPDATE SET value = excluded.value",
                (key, value),
            )

    # ------------------------------------------------------------------------- flow maps

    def add_flowmap(self, rec: FlowMapRecord, csv: bytes) -> None:
        with self._tx() as c:
            self._check_room(c, "the flow map", len(csv) + len(json.dumps(rec.grid)))
            c.execute(
                "INSERT INTO flowmaps (id, name, sha256, source, csv, grid_json, warnings_json, "
                "comments_json, max_current_ma, created_at, kind, provenance_json) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    rec.id,
                    rec.name,
                    rec.sha256,
                    rec.source,
                    csv,
                    json.dumps(rec.grid),
                    json.dumps(list(rec.warnings)),
                    json.dumps(list(rec.comments)),
                    rec.max_current_ma,
                    rec.created_at,
                    rec.kind,
                    None if rec.provenance is None else json.dumps(rec.provenance),
                ),
            )

    def get_flowmap(self, flowmap_id: str) -> FlowMapRecord:
        rows = self._query(
            f"SELECT {_FLOWMAP_COLUMNS}, provenance_json FROM flowmaps WHERE id = ?", (flowmap_id,)
        )
        if not rows:
            raise NotFoundError("flow map", flowmap_id)
        return _flowmap(rows[0], rows[0]["provenance_json"])

    def get_flowmap_csv(self, flowmap_id: str) -> bytes:
        rows = self._query("SELECT csv FROM flowmaps WHERE id = ?", (flowmap_id,))
        if not rows:
            raise NotFoundError("flow map", flowmap_id)
        return bytes(rows[0]["csv"])

    def list_flowmaps(self) -> list[FlowMapRecord]:
        rows = self._query(f"SELECT {_FLOWMAP_COLUMNS} FROM flowmaps ORDER BY rowid")
        return [_flowmap(r) for r in rows]

    def flowmap_exists(self, flowmap_id: str) -> bool:
        return bool(self._query("SELECT 1 FROM flowmaps WHERE id = ?", (flowmap_id,)))

    def delete_flowmap(self, flowmap_id: str) -> None:
        with self._tx() as c:
            if c.execute("SELECT 1 FROM flowmaps WHERE id = ?", (flowmap_id,)).fetchone() is None:
                raise NotFoundError("flow map", flowmap_id)
            users = c.execute(
                "SELECT id FROM runs WHERE status IN ('queued', 'running') AND (flowmap_id = ? "
                "OR EXISTS (SELECT 1 FROM json_each(runs.valve_flowmap_ids_json) "
                "WHERE value = ?)) ORDER BY rowid LIMIT 5",
                (flowmap_id, flowmap_id),
            ).fetchall()
            if users:
                ids = ", ".join(r["id"] for r in users)
                raise ConflictError(
                    f"flow map {flowmap_id!r} is used by queued or running runs ({ids}); "
                    "cancel them or wait until they finish"
                )
            c.execute("DELETE FROM flowmaps WHERE id = ?", (flowmap_id,))

    # ------------------------------------------------------------------------------ runs

    def add_runs(self, runs: Sequence[RunRecord], batch: BatchRecord | None = None) -> None:
        """Insert runs (and their batch) atomically; every referenced map must exist.

        Raises :class:`NotFoundError` naming the first missing map, with nothing stored.
        """
        with self._tx() as c:
            for fm in sorted({r.flowmap_id for r in runs if r.flowmap_id is not None}):
                if c.execute("SELECT 1 FROM flowmaps WHERE id = ?", (fm,)).fetchone() is None:
                    raise NotFoundError("flow map", fm)
            if batch is not None:
                c.execute(
                    "INSERT INTO batches (id, base_json, sweep_json, n_runs, created_at, name) "
                    "VALUES (?, ?, ?, ?, ?, ?)",
                    (
                        batch.id,
                        json.dumps(batch.base),
                        json.dumps([[p, list(v)] for p, v in batch.sweep]),
                        batch.n_runs,
                        batch.created_at,
                        batch.name,
                    ),
                )
            c.executemany(
                f"INSERT INTO runs ({_RUN_COLUMNS}) VALUES ({', '.join('?' * 23)})",
                [
                    (
                        r.id,
                        r.status,
                        r.progress,
                        json.dumps(r.config),
                        None if r.metrics is None else json.dumps(r.metrics),
                        r.error,
                        r.created_at,
                        r.started_at,
                        r.finished_at,
                        r.wall_s,
                        r.flowmap_id,
                        r.flowmap_sha256,
                        r.progvalve_version,
                        r.seed,
                        r.batch_id,
                        r.batch_index,
                        None if r.swept is None else json.dumps(r.swept),
                        r.name,
                        r.label,
                        r.attempts,
                        r.note,
                        None if r.final is None else json.dumps(r.final),
                        None
                        if r.valve_flowmap_ids is None
                        else json.dumps(list(r.valve_flowmap_ids)),
                    )
                    for r in runs
                ],
            )

    def get_run(self, run_id: str) -> RunRecord:
        rows = self._query(f"SELECT {_RUN_COLUMNS} FROM runs WHERE id = ?", (run_id,))
        if not rows:
            raise NotFoundError("run", run_id)
        return _run(rows[0])

    def list_runs(
        self,
        *,
        status: RunStatus | None = None,
        batch_id: str | None = None,
        limit: int = 100,
        offset: int = 0,
    ) -> list[RunRecord]:
        where: list[str] = []
        params: list[Any] = []
        if status is not None:
            where.append("status = ?")
            params.append(status)
        if batch_id is not None:
            where.append("batch_id = ?")
            params.append(batch_id)
        clause = f"WHERE {' AND '.join(where)}" if where else ""
        rows = self._query(
            f"SELECT {_RUN_COLUMNS} FROM runs {clause} ORDER BY rowid DESC LIMIT ? OFFSET ?",
            (*params, limit, offset),
        )
        return [_run(r) for r in rows]

    def count_runs(self) -> int:
        return int(self._query("SELECT count(*) FROM runs")[0][0])

    def delete_run(self, run_id: str) -> RunRecord:
        with self._tx() as c:
            row = c.execute(f"SELECT {_RUN_COLUMNS} FROM runs WHERE id = ?", (run_id,)).fetchone()
            if row is None:
                raise NotFoundError("run", run_id)
            c.execute("DELETE FROM runs WHERE id = ?", (run_id,))
        return _run(row)

    def mark_running(self, run_id: str) -> bool:
        with self._tx() as c:
            cur = c.execute(
                "UPDATE runs SET status = 'running', started_at = ?, progress = 0, "
                "attempts = attempts + 1 WHERE id = ? AND status = 'queued'",
                (utc_now(), run_id),
            )
            return cur.rowcount == 1

    def set_progress(self, run_id: str, progress: float) -> None:
        with self._tx() as c:
            c.execute(
                "UPDATE runs SET progress = ? WHERE id = ? AND status = 'running'",
                (progress, run_id),
            )

    def finish_run(self, run_id: str, outcome: RunOutcome, *, only_if: RunStatus) -> bool:
        """Store a run's outcome if it is still in status ``only_if``; False otherwise."""
        with self._tx() as c:
            cur = c.execute(
                "UPDATE runs SET status = ?, metrics_json = ?, error = ?, wall_s = ?, "
                "finished_at = ?, final_json = ?, "
                "progress = CASE WHEN ? = 'done' THEN 1.0 ELSE progress END "
                "WHERE id = ? AND status = ?",
                (
                    outcome.status,
                    None if outcome.metrics is None else json.dumps(outcome.metrics),
                    outcome.error,
                    outcome.wall_s,
                    outcome.finished_at,
                    None if outcome.final is None else json.dumps(outcome.final),
                    outcome.status,
                    run_id,
                    only_if,
                ),
            )
            if cur.rowcount != 1:
                return False
            if outcome.series is not None:
                s = outcome.series
                # its own reservation ends with this write: only what is stored counts
                self._check_room(c, "the run's series", len(s.data), pending=False)
                fields = json.dumps(list(npz_fields(s.data)))
                c.execute(
                    "INSERT OR REPLACE INTO series (run_id, format, n_rows, data, fields_json) "
                    "VALUES (?, ?, ?, ?, ?)",
                    (run_id, s.format, s.n_rows, s.data, fields),
                )
            return True

    def fail_running(self, error: str, run_ids: Sequence[str] | None = None) -> list[str]:
        """Mark running runs (all, or those of ``run_ids``) failed with ``error``."""
        with self._tx() as c:
            if run_ids is None:
                rows = c.execute("SELECT id FROM runs WHERE status = 'running'").fetchall()
                ids = [str(r["id"]) for r in rows]
            else:
                ids = list(run_ids)
            now = utc_now()
            done = []
            for rid in ids:
                cur = c.execute(
                    "UPDATE runs SET status = 'failed', error = ?, finished_at = ? "
                    "WHERE id = ? AND status = 'running'",
                    (error, now, rid),
                )
                if cur.rowcount:
                    done.append(rid)
            return done

    def queued_runs(self) -> list[RunRecord]:
        rows = self._query(
            f"SELECT {_RUN_COLUMNS} FROM runs WHERE status = 'queued' ORDER BY rowid"
        )
        return [_run(r) for r in rows]

    def active_run_ids(self) -> set[str]:
        rows = self._query("SELECT id FROM runs WHERE status IN ('queued', 'running')")
        return {str(r["id"]) for r in rows}

    def run_config(self, run_id: str) -> dict[str, Any] | None:
        rows = self._query("SELECT config_json FROM runs WHERE id = ?", (run_id,))
        return json.loads(rows[0]["config_json"]) if rows else None

    def get_series(self, run_id: str) -> SeriesBlob | None:
        rows = self._query("SELECT format, n_rows, data FROM series WHERE run_id = ?", (run_id,))
        if not rows:
            return None
        r = rows[0]
        return SeriesBlob(str(r["format"]), int(r["n_rows"]), bytes(r["data"]))

    def series_info(self, run_id: str) -> SeriesInfo | None:
        """The series' fields and length from their metadata (the data is read only for a
        series stored before the metadata existed, and then only its directory)."""
        rows = self._query(
            "SELECT format, n_rows, fields_json FROM series WHERE run_id = ?", (run_id,)
        )
        if not rows:
            return None
        r = rows[0]
        if r["fields_json"] is not None:
            fields = tuple(str(f) for f in json.loads(r["fields_json"]))
        else:
            with self.open_series(run_id) as blob:
                fields = () if blob is None else npz_fields(blob)
        return SeriesInfo(str(r["format"]), int(r["n_rows"]), fields)

    @contextmanager
    def open_series(self, run_id: str) -> Iterator[BinaryIO | None]:
        """The stored series data as a read-only file (None without a series), read in place.

        A connection of its own holds one read snapshot for as long as the file is open, so
        a long response neither loads the whole blob into memory nor sees it change.
        """
        with self._open_blob("series", "run_id", run_id, "data") as blob:
            yield blob

    @contextmanager
    def _open_blob(
        self, table: str, key_column: str, key: str, blob_column: str
    ) -> Iterator[BinaryIO | None]:
        """The blob ``blob_column`` of the row of ``table`` whose ``key_column`` is ``key``,
        as a read-only file under a read snapshot of its own (None without the row)."""
        try:
            conn = db.open_connection(self._url)
        except (sqlite3.Error, OSError) as exc:
            if not _is_storage_failure(exc):
                raise
            raise storage_error(exc, "cannot open the store") from exc
        try:
            conn.execute("BEGIN")
            row = conn.execute(
                f"SELECT rowid FROM {table} WHERE {key_column} = ?", (key,)
            ).fetchone()
            if row is None:
                yield None
                return
            with conn.blobopen(table, blob_column, int(row[0]), readonly=True) as blob:
                yield io.BufferedReader(_BlobFile(blob), buffer_size=256 * 1024)
        except sqlite3.Error as exc:
            if not _is_storage_failure(exc):
                raise
            raise storage_error(exc, "cannot read the store") from exc
        finally:
            conn.close()

    # ------------------------------------------------------------- interrupted runs

    def recover_interrupted(self, max_attempts: int) -> tuple[list[str], list[str]]:
        """Runs left ``running`` by a process that died: queue each again while it has been
        started fewer than ``max_attempts`` times, else fail it ``interrupted``.

        Returns (re-queued ids, failed ids); the note of each run says which and why.
        """
        with self._tx() as c:
            rows = c.execute(
                "SELECT id, attempts FROM runs WHERE status = 'running' ORDER BY rowid"
            ).fetchall()
            now = utc_now()
            requeued, failed = [], []
            for r in rows:
                n = int(r["attempts"])
                if n < max_attempts:
                    note = (
                        f"interrupted during attempt {n} (the service stopped unexpectedly); "
                        f"queued again at {now}"
                    )
                    c.execute(
                        "UPDATE runs SET status = 'queued', progress = 0, started_at = NULL, "
                        "note = ? WHERE id = ?",
                        (note, r["id"]),
                    )
                    requeued.append(str(r["id"]))
                else:
                    note = f"interrupted {n} times, the limit is {max_attempts}: not queued again"
                    c.execute(
                        "UPDATE runs SET status = 'failed', error = ?, finished_at = ?, "
                        "note = ? WHERE id = ?",
                        (INTERRUPTED, now, note, r["id"]),
                    )
                    failed.append(str(r["id"]))
            return requeued, failed

    def requeue_running(self, run_ids: Sequence[str], note: str) -> list[str]:
        """Put running runs back in the queue (the service stops), with ``note``."""
        with self._tx() as c:
            done = []
            for rid in run_ids:
                cur = c.execute(
                    "UPDATE runs SET status = 'queued', progress = 0, started_at = NULL, "
                    "note = ? WHERE id = ? AND status = 'running'",
                    (note, rid),
                )
                if cur.rowcount:
                    done.append(rid)
            return done

    # ----------------------------------------------------------- calibrations, tunings

    def add_calibration(self, rec: CalibrationRecord) -> None:
        self._add_job("calibrations", rec)

    def get_calibration(self, calibration_id: str) -> CalibrationRecord:
        return _calibration(self._job_row("calibrations", calibration_id))

    def list_calibrations(self, limit: int = 100) -> list[CalibrationRecord]:
        return [_calibration(r) for r in self._job_rows("calibrations", limit)]

    def add_tuning(self, rec: TuningRecord) -> None:
        self._add_job("tunings", rec)

    def get_tuning(self, tuning_id: str) -> TuningRecord:
        return _tuning(self._job_row("tunings", tuning_id))

    def list_tunings(self, limit: int = 100) -> list[TuningRecord]:
        return [_tuning(r) for r in self._job_rows("tunings", limit)]

    def _add_job(self, kind: JobKind, rec: CalibrationRecord | TuningRecord) -> None:
        columns: dict[str, Any] = {
            "id": rec.id,
            "status": rec.status,
            "request_json": json.dumps(rec.request),
        }
        if isinstance(rec, TuningRecord):
            columns["progress_json"] = json.dumps(rec.progress)
        columns.update(
            result_json=None if rec.result is None else json.dumps(rec.result),
            error=rec.error,
            created_at=rec.created_at,
            finished_at=rec.finished_at,
        )
        names = ", ".join(columns)
        marks = ", ".join("?" * len(columns))
        with self._tx() as c:
            c.execute(
                f"INSERT INTO {_job_table(kind)} ({names}) VALUES ({marks})",
                tuple(columns.values()),
            )

    def _job_row(self, kind: JobKind, job_id: str) -> sqlite3.Row:
        rows = self._query(f"SELECT * FROM {_job_table(kind)} WHERE id = ?", (job_id,))
        if not rows:
            raise NotFoundError(JOB_NOUNS[kind], job_id)
        return rows[0]

    def _job_rows(self, kind: JobKind, limit: int) -> list[sqlite3.Row]:
        return self._query(
            f"SELECT * FROM {_job_table(kind)} ORDER BY rowid DESC LIMIT ?", (limit,)
        )

    def set_tuning_progress(self, tuning_id: str, progress: dict[str, Any]) -> None:
        with self._tx() as c:
            c.execute(
                "UPDATE tunings SET progress_json = ? WHERE id = ? AND status = 'running'",
                (json.dumps(progress), tuning_id),
            )

    def count_active_jobs(self, kind: JobKind) -> int:
        table = _job_table(kind)
        rows = self._query(f"SELECT count(*) FROM {table} WHERE status IN ('queued', 'running')")
        return int(rows[0][0])

    def start_job(self, kind: JobKind, job_id: str) -> bool:
        """queued → running; False if the job is no longer queued."""
        with self._tx() as c:
            cur = c.execute(
                f"UPDATE {_job_table(kind)} SET status = 'running' "
                "WHERE id = ? AND status = 'queued'",
                (job_id,),
            )
            return cur.rowcount == 1

    def finish_job(
        self,
        kind: JobKind,
        job_id: str,
        status: JobStatus,
        result: dict[str, Any] | None,
        error: str | None,
    ) -> bool:
        """Store the outcome of a queued or running job; False if it had already finished."""
        with self._tx() as c:
            cur = c.execute(
                f"UPDATE {_job_table(kind)} SET status = ?, result_json = ?, error = ?, "
                "finished_at = ? WHERE id = ? AND status IN ('queued', 'running')",
                (
                    status,
                    None if result is None else json.dumps(result),
                    error,
                    utc_now(),
                    job_id,
                ),
            )
            return cur.rowcount == 1

    def requeue_jobs(self, kind: JobKind) -> list[str]:
        """Jobs a previous process left queued or running, all queued again, oldest first."""
        with self._tx() as c:
            table = _job_table(kind)
            c.execute(f"UPDATE {table} SET status = 'queued' WHERE status = 'running'")
            rows = c.execute(
                f"SELECT id FROM {table} WHERE status = 'queued' ORDER BY rowid"
            ).fetchall()
            return [str(r["id"]) for r in rows]

    # --------------------------------------------------------------------------- batches

    def get_batch(self, batch_id: str) -> BatchRecord:
        rows = self._query("SELECT * FROM batches WHERE id = ?", (batch_id,))
        if not rows:
            raise NotFoundError("batch", batch_id)
        return _batch(rows[0])

    def list_batches(self) -> list[BatchRecord]:
        return [_batch(r) for r in self._query("SELECT * FROM batches ORDER BY rowid DESC")]

    def batch_runs(self, batch_id: str) -> list[BatchRun]:
        rows = self._query(
            "SELECT id, status, swept_json, metrics_json, error FROM runs WHERE batch_id = ? "
            "ORDER BY batch_index",
            (batch_id,),
        )
        return [
            BatchRun(
                run_id,
                status,
                None if swept is None else json.loads(swept),
                None if metrics is None else json.loads(metrics),
                error,
            )
            for run_id, status, swept, metrics, error in rows
        ]

    def batch_counts(self, batch_ids: Sequence[str]) -> dict[str, dict[str, int]]:
        out: dict[str, dict[str, int]] = {b: dict.fromkeys(RUN_STATUSES, 0) for b in batch_ids}
        if not batch_ids:
            return out
        marks = ", ".join("?" * len(batch_ids))
        rows = self._query(
            f"SELECT batch_id, status, count(*) AS n FROM runs WHERE batch_id IN ({marks}) "
            "GROUP BY batch_id, status",
            tuple(batch_ids),
        )
        for r in rows:
            out[str(r["batch_id"])][str(r["status"])] = int(r["n"])
        return out


def _used_bytes(conn: sqlite3.Connection) -> int:
    pages = int(conn.execute("PRAGMA page_count").fetchone()[0])
    free = int(conn.execute("PRAGMA freelist_count").fetchone()[0])
    size = int(conn.execute("PRAGMA page_size").fetchone()[0])
    return (pages - free) * size


class _BlobFile(io.RawIOBase):
    """A read-only, seekable file over an open SQLite blob (what ``zipfile`` needs)."""

    def __init__(self, blob: sqlite3.Blob) -> None:
        self._blob = blob

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def readinto(self, buffer: Any) -> int:
        data = self._blob.read(len(buffer))
        buffer[: len(data)] = data
        return len(data)

    def seek(self, offset: int, whence: int = os.SEEK_SET) -> int:
        self._blob.seek(offset, whence)
        return self._blob.tell()

    def tell(self) -> int:
        return self._blob.tell()


def _flowmap(r: sqlite3.Row, provenance_json: str | None = None) -> FlowMapRecord:
    return FlowMapRecord(
        id=r["id"],
        name=r["name"],
        sha256=r["sha256"],
        source=r["source"],
        created_at=r["created_at"],
        size_bytes=int(r["size_bytes"]),
        warnings=tuple(json.loads(r["warnings_json"])),
        comments=tuple(json.loads(r["comments_json"])),
        max_current_ma=r["max_current_ma"],
        grid=json.loads(r["grid_json"]),
        kind=r["kind"],
        provenance=None if provenance_json is None else json.loads(provenance_json),
    )


def _run(r: sqlite3.Row) -> RunRecord:
    return RunRecord(
        id=r["id"],
        status=r["status"],
        progress=float(r["progress"]),
        config=json.loads(r["config_json"]),
        metrics=None if r["metrics_json"] is None else json.loads(r["metrics_json"]),
        error=r["error"],
        created_at=r["created_at"],
        started_at=r["started_at"],
        finished_at=r["finished_at"],
        wall_s=r["wall_s"],
        flowmap_id=r["flowmap_id"],
        flowmap_sha256=r["flowmap_sha256"],
        progvalve_version=r["progvalve_version"],
        seed=int(r["seed"]),
        batch_id=r["batch_id"],
        batch_index=r["batch_index"],
        swept=None if r["swept_json"] is None else json.loads(r["swept_json"]),
        name=r["name"],
        label=r["label"],
        attempts=int(r["attempts"]),
        note=r["note"],
        final=_json_or_none(r["final_json"]),
        valve_flowmap_ids=_ids_or_none(r["valve_flowmap_ids_json"]),
        config_json=r["config_json"],
    )


def _ids_or_none(raw: str | None) -> tuple[str | None, ...] | None:
    return None if raw is None else tuple(json.loads(raw))


JOB_NOUNS: dict[JobKind, str] = {"calibrations": "calibration", "tunings": "tuning"}
"""What one job of each kind is called (in errors and logs)."""


def _job_table(kind: JobKind) -> str:
    if kind not in ("calibrations", "tunings"):
        raise ValueError(f"unknown job kind {kind!r}")
    return kind


def _json_or_none(raw: str | None) -> Any:
    return None if raw is None else json.loads(raw)


def _job_fields(r: sqlite3.Row) -> dict[str, Any]:
    """The fields a calibration and a tuning row have in common."""
    return {
        "id": r["id"],
        "status": r["status"],
        "request": json.loads(r["request_json"]),
        "created_at": r["created_at"],
        "result": _json_or_none(r["result_json"]),
        "error": r["error"],
        "finished_at": r["finished_at"],
    }


def _calibration(r: sqlite3.Row) -> CalibrationRecord:
    return CalibrationRecord(**_job_fields(r))


def _tuning(r: sqlite3.Row) -> TuningRecord:
    return TuningRecord(progress=json.loads(r["progress_json"]), **_job_fields(r))


def _batch(r: sqlite3.Row) -> BatchRecord:
    sweep = tuple((str(p), tuple(v)) for p, v in json.loads(r["sweep_json"]))
    return BatchRecord(
        id=r["id"],
        base=json.loads(r["base_json"]),
        sweep=sweep,
        n_runs=int(r["n_runs"]),
        created_at=r["created_at"],
        name=r["name"],
    )
