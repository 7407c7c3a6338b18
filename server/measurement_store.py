"""Stored measured logs: their metadata, the uploaded file byte for byte, the parsed series.

A measurement is one row of ``measurements`` (metadata) and one of ``measurement_data``: the
original file and the SI series as an ``npz`` archive (as a run's series are stored), so that
``GET /api/measurements/{id}/series`` reads in place without parsing the file again. Both are
written in one transaction, each copied into its blob in chunks from a file on disk (the
upload and the archive), so neither is held in memory whole. The file's SHA-256 is indexed: a
second upload of the same file is refused unless asked for (:class:`DuplicateMeasurementError`).

:class:`MeasurementRepository` is the interface; :class:`SqliteMeasurements` implements it on
the SQLite store of :class:`progvalve_server.storage.SqliteRepository`, which inherits it.
"""

from __future__ import annotations

import contextlib
import json
import sqlite3
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, BinaryIO, Protocol

from progvalve_server.exceptions import ConflictError, NotFoundError, StorageError

COPY_CHUNK_BYTES = 1024 * 1024
"""Chunk of the copy of an uploaded file (and of its series archive) into its blob."""


@dataclass(frozen=True)
class MeasurementRecord:
    """A stored measured log; ``meta`` is :meth:`progvalve.measured_log.MeasuredLog.metadata`."""

    id: str
    name: str
    sha256: str
    size_bytes: int
    created_at: str
    flowmap_id: str | None
    max_current_ma: float | None
    meta: dict[str, Any]


@dataclass(frozen=True)
class MeasurementSeries:
    """The parsed series of a measurement: an ``npz`` archive of ``fields`` × ``n_rows``,
    ``size_bytes`` bytes read from ``data`` (a file, copied into its blob in chunks)."""

    n_rows: int
    fields: tuple[str, ...]
    data: BinaryIO
    size_bytes: int
    format: str = "npz"


class DuplicateMeasurementError(ConflictError):
    """A log with the same SHA-256 is stored already (→ 409 naming it)."""

    def __init__(self, existing: MeasurementRecord) -> None:
        self.existing = existing
        super().__init__(
            f"this file is already stored as measured log {existing.name!r} ({existing.id}); "
            "send allow_duplicate=true to store it again"
        )


class MeasurementRepository(Protocol):
    """Storage of measured logs (one implementation per database backend)."""

    def add_measurement(
        self,
        rec: MeasurementRecord,
        original: BinaryIO,
        series: MeasurementSeries,
        *,
        allow_duplicate: bool = False,
    ) -> None: ...
    def measurement_by_sha256(self, sha256: str) -> MeasurementRecord | None: ...
    def get_measurement(self, measurement_id: str) -> MeasurementRecord: ...
    def list_measurements(self) -> list[MeasurementRecord]: ...
    def delete_measurement(self, measurement_id: str) -> None: ...
    def measurement_series_info(self, measurement_id: str) -> tuple[int, tuple[str, ...]]: ...
    def open_measurement_series(
        self, measurement_id: str
    ) -> contextlib.AbstractContextManager[BinaryIO | None]: ...
    def open_measurement_file(
        self, measurement_id: str
    ) -> contextlib.AbstractContextManager[BinaryIO | None]: ...


_COLUMNS = "id, name, sha256, size_bytes, created_at, flowmap_id, max_current_ma, meta_json"
_BY_SHA256 = f"SELECT {_COLUMNS} FROM measurements WHERE sha256 = ? ORDER BY rowid LIMIT 1"


class SqliteMeasurements:
    """:class:`MeasurementRepository` for :class:`progvalve_server.storage.SqliteRepository` (a
    mixin: it uses the repository's transactions, queries and blob reads)."""

    def _tx(self) -> contextlib.AbstractContextManager[sqlite3.Connection]:
        raise NotImplementedError  # provided by SqliteRepository

    def _query(self, sql: str, params: Sequence[Any] = ()) -> list[sqlite3.Row]:
        raise NotImplementedError  # provided by SqliteRepository

    def _open_blob(
        self, table: str, key_column: str, key: str, blob_column: str
    ) -> contextlib.AbstractContextManager[BinaryIO | None]:
        raise NotImplementedError  # provided by SqliteRepository

    def _check_room(self, conn: sqlite3.Connection, what: str, nbytes: int) -> None:
        raise NotImplementedError  # provided by SqliteRepository

    def add_measurement(
        self,
        rec: MeasurementRecord,
        original: BinaryIO,
        series: MeasurementSeries,
        *,
        allow_duplicate: bool = False,
    ) -> None:
        """Store metadata, the file (read from ``original``, ``rec.size_bytes`` bytes) and the
        series archive (from ``series.data``), each copied into its blob in chunks, all or
        nothing. Unless ``allow_duplicate``, a stored log with the same SHA-256 (looked up in
        the same write transaction, so two uploads of one file cannot both pass) raises
        :class:`DuplicateMeasurementError` and nothing is stored."""
        with self._tx() as c:
            if not allow_duplicate:
                same = c.execute(_BY_SHA256, (rec.sha256,)).fetchone()
                if same is not None:
                    raise DuplicateMeasurementError(_record(same))
            size = rec.size_bytes + series.size_bytes + len(json.dumps(rec.meta))
            self._check_room(c, "the measured log", size)
            c.execute(
                f"INSERT INTO measurements ({_COLUMNS}) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    rec.id,
                    rec.name,
                    rec.sha256,
                    rec.size_bytes,
                    rec.created_at,
                    rec.flowmap_id,
                    rec.max_current_ma,
                    json.dumps(rec.meta),
                ),
            )
            # the two blobs end the row (schema 7): their zeros take no memory here
            cur = c.execute(
                "INSERT INTO measurement_data (measurement_id, format, n_rows, fields_json, "
                "series, original) VALUES (?, ?, ?, ?, zeroblob(?), zeroblob(?))",
                (
                    rec.id,
                    series.format,
                    series.n_rows,
                    json.dumps(list(series.fields)),
                    series.size_bytes,
                    rec.size_bytes,
                ),
            )
            rowid = cur.lastrowid
            assert rowid is not None
            _fill_blob(c, "original", rowid, original, rec.size_bytes, "the uploaded file")
            _fill_blob(c, "series", rowid, series.data, series.size_bytes, "the series archive")

    def measurement_by_sha256(self, sha256: str) -> MeasurementRecord | None:
        """The first stored log whose file has this SHA-256, if any (by the sha256 index)."""
        rows = self._query(_BY_SHA256, (sha256,))
        return _record(rows[0]) if rows else None

    def get_measurement(self, measurement_id: str) -> MeasurementRecord:
        rows = self._query(f"SELECT {_COLUMNS} FROM measurements WHERE id = ?", (measurement_id,))
        if not rows:
            raise NotFoundError("measurement", measurement_id)
        return _record(rows[0])

    def list_measurements(self) -> list[MeasurementRecord]:
        return [
            _record(r) for r in self._query(f"SELECT {_COLUMNS} FROM measurements ORDER BY rowid")
        ]

    def delete_measurement(self, measurement_id: str) -> None:
        with self._tx() as c:
            cur = c.execute("DELETE FROM measurements WHERE id = ?", (measurement_id,))
            if cur.rowcount == 0:
                raise NotFoundError("measurement", measurement_id)

    def measurement_series_info(self, measurement_id: str) -> tuple[int, tuple[str, ...]]:
        """(n_rows, fields) of the stored series, from the metadata alone."""
        rows = self._query(
            "SELECT n_rows, fields_json FROM measurement_data WHERE measurement_id = ?",
            (measurement_id,),
        )
        if not rows:
            raise NotFoundError("measurement", measurement_id)
        return int(rows[0]["n_rows"]), tuple(json.loads(rows[0]["fields_json"]))

    def open_measurement_series(
        self, measurement_id: str
    ) -> contextlib.AbstractContextManager[BinaryIO | None]:
        """The stored series archive as a read-only file (None once deleted), read in place
        under one read snapshot of a connection of its own."""
        return self._open_blob("measurement_data", "measurement_id", measurement_id, "series")

    def open_measurement_file(
        self, measurement_id: str
    ) -> contextlib.AbstractContextManager[BinaryIO | None]:
        """The stored file, byte for byte as uploaded (or made), read in place the same way."""
        return self._open_blob("measurement_data", "measurement_id", measurement_id, "original")


def _fill_blob(
    c: sqlite3.Connection, column: str, rowid: int, src: BinaryIO, size: int, what: str
) -> None:
    """Copy ``size`` bytes of ``src`` into the (zero-filled) blob, a chunk at a time."""
    written = 0
    with c.blobopen("measurement_data", column, rowid) as blob:
        while written < size:
            chunk = src.read(min(COPY_CHUNK_BYTES, size - written))
            if not chunk:
                raise StorageError(f"{what} ended after {written} of {size} bytes")
            blob.write(chunk)
            written += len(chunk)


def _record(r: sqlite3.Row) -> MeasurementRecord:
    return MeasurementRecord(
        id=r["id"],
        name=r["name"],
        sha256=r["sha256"],
        size_bytes=int(r["size_bytes"]),
        created_at=r["created_at"],
        flowmap_id=r["flowmap_id"],
        max_current_ma=r["max_current_ma"],
        meta=json.loads(r["meta_json"]),
    )
