"""Database connection and schema migrations (SQLite, WAL mode).

The store is addressed by a URL. ``sqlite:///relative/path`` and ``sqlite:////absolute/path``
are implemented with the standard library's :mod:`sqlite3`; any other scheme is refused with
:class:`UnsupportedDatabaseError`, so that a PostgreSQL repository can be added behind the same
URL setting without touching the routers.

The schema carries its version in ``schema_version``; :func:`migrate` applies the missing steps
of :data:`MIGRATIONS` in order inside one transaction, so a newer release opens an older store.
A store written by a newer release than this one is refused rather than guessed at.
"""

from __future__ import annotations

import contextlib
import sqlite3
from pathlib import Path

SQLITE_PREFIX = "sqlite:///"

MIGRATIONS: tuple[str, ...] = (
    # 1: tables
    """
    CREATE TABLE meta (
        key TEXT PRIMARY KEY,
        value TEXT NOT NULL
    );
    CREATE TABLE flowmaps (
        id TEXT PRIMARY KEY,
        name TEXT NOT NULL,
        sha256 TEXT NOT NULL,
        source TEXT NOT NULL,            -- 'upload' or 'default' (later also 'chart')
        csv BLOB NOT NULL,               -- the original bytes
        grid_json TEXT NOT NULL,         -- parsed grid in SI units
        warnings_json TEXT NOT NULL,
        comments_json TEXT NOT NULL,
        max_current_ma REAL,
        created_at TEXT NOT NULL
    );
    CREATE TABLE batches (
        id TEXT PRIMARY KEY,
        base_json TEXT NOT NULL,
        sweep_json TEXT NOT NULL,        -- [[path, [values...]], ...] in request order
        n_runs INTEGER NOT NULL,
        created_at TEXT NOT NULL
    );
    CREATE TABLE runs (
        id TEXT PRIMARY KEY,
        status TEXT NOT NULL,
        progress REAL NOT NULL DEFAULT 0,
        config_json TEXT NOT NULL,       -- the full normalised run config
        metrics_json TEXT,
        error TEXT,
        created_at TEXT NOT NULL,
        started_at TEXT,
        finished_at TEXT,
        wall_s REAL,
        flowmap_id TEXT,                 -- not a foreign key: a run outlives its map
        flowmap_sha256 TEXT NOT NULL,
        progvalve_version TEXT NOT NULL,
        seed INTEGER NOT NULL,
        batch_id TEXT REFERENCES batches(id) ON DELETE CASCADE,
        batch_index INTEGER,
        swept_json TEXT                  -- {path: value} of a batch run
    );
    CREATE TABLE series (
        run_id TEXT PRIMARY KEY REFERENCES runs(id) ON DELETE CASCADE,
        format TEXT NOT NULL,            -- 'npz': numpy savez_compressed
        n_rows INTEGER NOT NULL,
        data BLOB NOT NULL
    );
    """,
    # 2: indexes for the queue, the batch tables and the in-use check of a map
    """
    CREATE INDEX runs_status ON runs(status);
    CREATE INDEX runs_batch ON runs(batch_id, batch_index);
    CREATE INDEX runs_flowmap ON runs(flowmap_id, status);
    CREATE INDEX flowmaps_sha256 ON flowmaps(sha256);
    """,
    # 3: the series' field names, written with the data, so that the size of a series
    # response is known (fields x n_rows) before any data is read or decompressed
    """
    ALTER TABLE series ADD COLUMN fields_json TEXT  -- ["t_s", ...], or NULL: read the data
    """,
    # 4: names of runs and batches; catalogue maps apart from calibrated ones
    """
    ALTER TABLE runs ADD COLUMN name TEXT;
    ALTER TABLE runs ADD COLUMN label TEXT;
    ALTER TABLE batches ADD COLUMN name TEXT;
    ALTER TABLE flowmaps ADD COLUMN kind TEXT NOT NULL DEFAULT 'catalogue';
    """,
    # 5: calibrations and tunings join the store (older releases created these two tables
    # outside the migrations, with these columns: kept as they are); runs record how often
    # they were started, a note on their history and their final live values
    """
    CREATE TABLE IF NOT EXISTS calibrations (
        id TEXT PRIMARY KEY,
        status TEXT NOT NULL,            -- queued, running, done, failed
        request_json TEXT NOT NULL,      -- run ids, catalogue map id/sha256, max current
        result_json TEXT,
        error TEXT,
        created_at TEXT NOT NULL,
        finished_at TEXT
    );
    CREATE TABLE IF NOT EXISTS tunings (
        id TEXT PRIMARY KEY,
        status TEXT NOT NULL,            -- queued, running, done, failed, cancelled
        request_json TEXT NOT NULL,
        progress_json TEXT NOT NULL,
        result_json TEXT,
        error TEXT,
        created_at TEXT NOT NULL,
        finished_at TEXT
    );
    CREATE INDEX IF NOT EXISTS calibrations_status ON calibrations(status);
    CREATE INDEX IF NOT EXISTS tunings_status ON tunings(status);
    ALTER TABLE runs ADD COLUMN attempts INTEGER NOT NULL DEFAULT 0;
    ALTER TABLE runs ADD COLUMN note TEXT;
    ALTER TABLE runs ADD COLUMN final_json TEXT  -- {fraction, row}: the last live values
    """,
    # 6: measured logs from a rig: metadata, and apart from it the uploaded file and the
    # parsed series (so that listing reads no blob)
    """
    CREATE TABLE measurements (
        id TEXT PRIMARY KEY,
        name TEXT NOT NULL,
        sha256 TEXT NOT NULL,            -- of the uploaded bytes
        size_bytes INTEGER NOT NULL,
        created_at TEXT NOT NULL,
        flowmap_id TEXT,                 -- the rig's catalogue map, not a foreign key
        max_current_ma REAL,
        meta_json TEXT NOT NULL          -- duration, sample rate, columns, ranges, warnings
    );
    CREATE TABLE measurement_data (
        measurement_id TEXT PRIMARY KEY REFERENCES measurements(id) ON DELETE CASCADE,
        original BLOB NOT NULL,          -- the uploaded file, byte for byte
        format TEXT NOT NULL,            -- 'npz': numpy savez_compressed of the SI series
        n_rows INTEGER NOT NULL,
        fields_json TEXT NOT NULL,       -- ["t_s", "q_rad", ...]
        series BLOB NOT NULL
    );
    CREATE INDEX measurements_sha256 ON measurements(sha256)
    """,
    # 7: the two blobs of a measurement last, series then original: a row inserted with both
    # as zeroblob() then needs no buffer of their size (SQLite builds a record in memory,
    # but keeps a run of zeros at its end implicit), and each is filled in chunks
    """
    CREATE TABLE measurement_data_7 (
        measurement_id TEXT PRIMARY KEY REFERENCES measurements(id) ON DELETE CASCADE,
        format TEXT NOT NULL,            -- 'npz': numpy savez_compressed of the SI series
        n_rows INTEGER NOT NULL,
        fields_json TEXT NOT NULL,       -- ["t_s", "q_rad", ...]
        series BLOB NOT NULL,
        original BLOB NOT NULL           -- the uploaded file, byte for byte
    );
    INSERT INTO measurement_data_7 (measurement_id, format, n_rows, fields_json, series, original)
        SELECT measurement_id, format, n_rows, fields_json, series, original
        FROM measurement_data;
    DROP TABLE measurement_data;
    ALTER TABLE measurement_data_7 RENAME TO measurement_data
    """,
    # 8: the per-valve maps the controller uses are the run's own field, not a key inside its
    # run config (the library's config has no such field)
    """
    ALTER TABLE runs ADD COLUMN valve_flowmap_ids_json TEXT;
    UPDATE runs
        SET valve_flowmap_ids_json = json_extract(config_json, '$.valve_flowmap_ids'),
            config_json = json_remove(config_json, '$.valve_flowmap_ids')
        WHERE json_type(config_json, '$.valve_flowmap_ids') = 'array'
    """,
    # 9: where a catalogue map digitised from a chart came from (file SHA-256, page, spec,
    # the points read off each curve); NULL for an uploaded CSV
    """
    ALTER TABLE flowmaps ADD COLUMN provenance_json TEXT
    """,
)
"""Migration ``i`` (0-based) brings the schema from version ``i`` to ``i + 1``."""

SCHEMA_VERSION = len(MIGRATIONS)


class UnsupportedDatabaseError(ValueError):
    """The database URL names a backend this release does not implement."""


class SchemaTooNewError(RuntimeError):
    """The store was written by a newer release."""


def sqlite_path(url: str) -> str:
    """The file path of a ``sqlite:///PATH`` URL."""
    if not url.startswith(SQLITE_PREFIX):
        scheme = url.split(":", 1)[0] if ":" in url else url
        raise UnsupportedDatabaseError(
            f"unsupported database URL {scheme + ':...'!r}: only sqlite:///PATH is implemented "
            "(a PostgreSQL repository would plug in behind progvalve_server.storage.Repository)"
        )
    path = url[len(SQLITE_PREFIX) :]
    if not path:
        raise UnsupportedDatabaseError(f"database URL {url!r} names no file")
    return path


def open_connection(url: str) -> sqlite3.Connection:
    """A new connection to the SQLite store of ``url`` (created if needed), in WAL mode."""
    path = sqlite_path(url)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    conn = sqlite3.connect(path, check_same_thread=False, isolation_level=None, timeout=30.0)
    conn.row_factory = sqlite3.Row
    conn.execute("PRAGMA journal_mode=WAL")
    conn.execute("PRAGMA synchronous=NORMAL")
    conn.execute("PRAGMA foreign_keys=ON")
    return conn


def connect(url: str) -> sqlite3.Connection:
    """Open the store of ``url`` and bring its schema up to date."""
    conn = open_connection(url)
    try:
        migrate(conn)
    except BaseException:
        conn.close()
        raise
    return conn


def schema_version(conn: sqlite3.Connection) -> int:
    """Version of the schema in ``conn`` (0 for an empty database)."""
    row = conn.execute(
        "SELECT name FROM sqlite_master WHERE type = 'table' AND name = 'schema_version'"
    ).fetchone()
    if row is None:
        return 0
    v = conn.execute("SELECT version FROM schema_version").fetchone()
    return int(v[0]) if v is not None else 0


def migrate(conn: sqlite3.Connection, target: int = SCHEMA_VERSION) -> int:
    """Apply the missing migrations up to ``target``; returns the resulting version.

    A new store is vacuumed afterwards: a migration that rebuilds a table leaves the old
    one's pages free, and a new store starts without free pages (an older store reuses
    them for its next writes)."""
    current = schema_version(conn)
    if current > SCHEMA_VERSION:
        raise SchemaTooNewError(
            f"the store has schema version {current}, newer than this release's "
            f"{SCHEMA_VERSION}; upgrade progvalve to open it"
        )
    if current >= target:
        return current
    conn.execute("BEGIN IMMEDIATE")
    try:
        if current == 0:
            conn.execute("CREATE TABLE schema_version (version INTEGER NOT NULL)")
            conn.execute("INSERT INTO schema_version (version) VALUES (0)")
        for version in range(current, target):
            for statement in _statements(MIGRATIONS[version]):
                conn.execute(statement)
            conn.execute("UPDATE schema_version SET version = ?", (version + 1,))
        conn.execute("COMMIT")
    except BaseException:
        conn.execute("ROLLBACK")
        raise
    if current == 0:  # a new store: drop the pages its rebuilt tables left free (a few)
        with contextlib.suppress(sqlite3.OperationalError):  # busy: they are reused anyway
            conn.execute("VACUUM")
    return target


def _statements(script: str) -> list[str]:
    """Split a migration script on ``;`` (the scripts hold no literal semicolons)."""
    out = []
    for stmt in script.split(";"):
        lines = [ln.split("--", 1)[0] for ln in stmt.splitlines()]
        text = "\n".join(lines).strip()
        if text:
            out.append(text)
    return out
