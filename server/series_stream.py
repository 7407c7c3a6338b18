"""Series responses streamed one column at a time, with a bound on how many run at once.

A 600 s run logs 600,001 samples of 25 series: 120 MB of float64, tens of MB compressed, and
several times that as JSON text. A response therefore

* is sized from the stored metadata (fields × samples, :meth:`Repository.series_info`) and
  refused before any data is read when it is over :data:`MAX_SERIES_VALUES`;
* reads the stored archive in place (:meth:`Repository.open_series`) and decompresses one
  series at a time, sending it in chunks of :data:`CHUNK_VALUES` values (JSON) or
  :data:`CHUNK_ROWS` rows (CSV), so the process holds one series and one chunk of text
  rather than the whole response;
* counts, when it is large (over :data:`LARGE_SERIES_VALUES` values), against the slots of
  :class:`ResponseSlots`; with every slot taken the client gets 503 with ``Retry-After``.

After a large response the freed memory is handed back to the operating system
(``malloc_trim``), so the process's resident size returns close to where it was.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import json
import logging
import threading
from collections.abc import AsyncGenerator, Callable, Generator, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import Any, BinaryIO

import numpy as np
import pydantic_core
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import StreamingResponse

from progvalve_server.exceptions import (
    ConflictError,
    InvalidInputError,
    NotFoundError,
    ServiceBusyError,
)
from progvalve_server.security import safe_cell
from progvalve_server.series_archive import Archive, open_archive
from progvalve_server.storage import Repository, RunRecord

log = logging.getLogger("progvalve.server")

MAX_SERIES_VALUES = 5_000_000
"""Largest JSON or CSV series response (values); longer runs need ``every`` or ``fields``."""
MAX_MAT_VALUES = 50_000_000
"""Largest MAT-file response (values): binary and written one variable at a time, it holds
at most one compressed series in memory whatever its size, so every run the service accepts
(``PROGVALVE_MAX_LOGGED_VALUES``) can be exported whole."""
LARGE_SERIES_VALUES = 250_000
"""A response with more values than this is large and takes one of the slots."""
CHUNK_VALUES = 16_384
"""Values per chunk of a JSON column."""
CHUNK_ROWS = 8_192
"""Rows per chunk of a CSV response."""
BUSY_RETRY_AFTER_S = 2
"""``Retry-After`` of a refused large response: about the time one takes to send."""


@dataclass(frozen=True)
class SeriesRequest:
    """A checked series request: whose series (a run's or a measurement's id), which
    series, every how many samples."""

    run_id: str
    names: tuple[str, ...]
    every: int
    n_rows: int

    @property
    def length(self) -> int:
        """Samples per series in the response."""
        return -(-self.n_rows // self.every)

    @property
    def n_values(self) -> int:
        return len(self.names) * self.length


def check_request(
    run: RunRecord,
    repo: Repository,
    fields: str | None,
    every: int,
    max_values: int | None = None,
) -> SeriesRequest:
    """The request, checked against the stored metadata only: 409 while the run is active,
    404 without a series, 422 for an unknown field or a response over ``max_values``
    (default :data:`MAX_SERIES_VALUES`)."""
    if not run.finished:
        raise ConflictError(f"run {run.id!r} is {run.status}; its series are stored when it ends")
    info = repo.series_info(run.id)
    if info is None:
        raise NotFoundError("series of run", run.id)
    return check_fields(run.id, info.fields, info.n_rows, fields, every, max_values)


def check_fields(
    ident: str,
    stored_fields: Sequence[str],
    n_rows: int,
    fields: str | None,
    every: int,
    max_values: int | None = None,
) -> SeriesRequest:
    """The request for ``fields`` (comma-separated, None: all) of a stored series of
    ``stored_fields`` × ``n_rows`` values: 422 for an unknown field or a response over
    ``max_values`` values (default :data:`MAX_SERIES_VALUES`)."""
    if max_values is None:
        max_values = MAX_SERIES_VALUES
    stored = list(stored_fields)
    if fields is None or not fields.strip():
        names = stored
    else:
        names = [f.strip() for f in fields.split(",") if f.strip()]
        if not names:
            raise InvalidInputError(("query", "fields"), "names no series; leave it out for all")
        for name in names:
            if name not in stored:
                raise InvalidInputError(
                    ("query", "fields"), f"unknown series {name!r}; known: {', '.join(stored)}"
                )
    req = SeriesRequest(ident, tuple(names), every, n_rows)
    if req.n_values > max_values:
        need = -(-n_rows * len(names) // max_values)
        raise InvalidInputError(
            ("query", "every"),
            f"{req.n_values} values requested, more than {max_values}; "
            f"use every >= {need} or fewer fields",
        )
    return req


class ResponseSlots:
    """At most ``size`` large responses at once; :meth:`take` refuses the next with 503."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._used = 0
        self._lock = threading.Lock()

    @property
    def in_use(self) -> int:
        return self._used

    def take(self) -> Callable[[], None]:
        """One slot, or :class:`ServiceBusyError`; returns the function that frees it."""
        with self._lock:
            if self._used >= self.size:
                raise ServiceBusyError(
                    f"{self._used} large series responses are being sent, the most this "
                    f"server sends at once; retry in {BUSY_RETRY_AFTER_S} s, or ask for fewer "
                    "values (every, fields)",
                    retry_after_s=BUSY_RETRY_AFTER_S,
                )
            self._used += 1
        freed = False

        def free() -> None:
            nonlocal freed
            with self._lock:
                if not freed:
                    freed = True
                    self._used -= 1

        return free


def _numbers(values: np.ndarray) -> bytes:
    """Comma-separated JSON numbers (shortest round-trip form); NaN and infinities as
    ``null``. pydantic-core's encoder writes floats several times faster than :mod:`json`."""
    return pydantic_core.to_json(values.tolist(), inf_nan_mode="null")[1:-1]


def json_chunks(repo: Repository, req: SeriesRequest) -> Generator[bytes, None, None]:
    """A run's series as :func:`json_columns`."""
    yield from json_columns(req, lambda: repo.open_series(req.run_id))


OpenBlob = Callable[[], AbstractContextManager[BinaryIO | None]]
"""Opens a stored series archive in place (None once it is gone;
:mod:`progvalve_server.series_archive` reads either format)."""


def json_columns(req: SeriesRequest, open_blob: OpenBlob) -> Generator[bytes, None, None]:
    """The response ``{id, every, length, fields, columns: {name: [...]}}``, piece by piece,
    from the archive ``open_blob`` opens."""
    head = {"id": req.run_id, "every": req.every, "length": req.length, "fields": req.names}
    yield (json.dumps(head)[:-1] + ', "columns": {').encode()
    with open_blob() as blob:
        if blob is None:  # deleted in between: the columns end empty
            yield b"}}"
            return
        with open_archive(blob) as archive:
            for i, name in enumerate(req.names):
                values = _kept(archive, name, req.every)  # one series at a time
                yield f"{',' if i else ''}{json.dumps(name)}:[".encode()
                for start in range(0, len(values), CHUNK_VALUES):
                    part = _numbers(values[start : start + CHUNK_VALUES])
                    yield b"," + part if start else part
                yield b"]"
                del values
    yield b"}}"


def _cells(values: np.ndarray) -> list[bytes]:
    """CSV cells of ``values``: the shortest text that reads back as the same float64 (NaN and
    infinities as ``NaN``, ``Infinity``, ``-Infinity``, which ``float()`` reads)."""
    text = pydantic_core.to_json(values.tolist(), inf_nan_mode="constants")[1:-1]
    return text.split(b",") if text else []


def csv_chunks(repo: Repository, req: SeriesRequest) -> Generator[bytes, None, None]:
    """A header of the series names, then ``CHUNK_ROWS`` rows at a time, each value in the
    shortest form that reads back as the stored float64 (as the JSON columns)."""
    yield (",".join(safe_cell(n) for n in req.names) + "\n").encode()
    with repo.open_series(req.run_id) as blob:
        if blob is None:
            return
        with open_archive(blob) as archive:
            # only the kept samples of each series stay in memory (≤ MAX_SERIES_VALUES)
            columns = [_kept(archive, name, req.every) for name in req.names]
        for start in range(0, req.length, CHUNK_ROWS):
            cells = [_cells(c[start : start + CHUNK_ROWS]) for c in columns]
            yield b"".join(b",".join(row) + b"\n" for row in zip(*cells))


def _kept(archive: Archive, name: str, every: int) -> np.ndarray:
    """Every ``every``-th value of series ``name``, decompressed a block at a time."""
    kept, chunks = archive.chunks(name, every)
    out = np.empty(kept)
    at = 0
    for part in chunks:
        out[at : at + part.shape[0]] = part
        at += part.shape[0]
    return out


def response(
    app_state: Any,
    max_large_series: int,
    req: SeriesRequest,
    chunks: Generator[bytes, None, None],
    media_type: str,
    headers: dict[str, str] | None = None,
) -> StreamingResponse:
    """The streamed response of a checked request; a large one takes one of the app's
    :class:`ResponseSlots` (``app_state.series_slots``, made on first use) or gets 503."""
    on_end: list[Callable[[], None]] = []
    if req.n_values > LARGE_SERIES_VALUES:
        if getattr(app_state, "series_slots", None) is None:
            app_state.series_slots = ResponseSlots(max_large_series)
        on_end += [app_state.series_slots.take(), release_memory]
    return StreamingResponse(stream(chunks, on_end), media_type=media_type, headers=headers)


async def stream(
    chunks: Generator[bytes, None, None], on_end: Sequence[Callable[[], None]]
) -> AsyncGenerator[bytes, None]:
    """The chunks of a producer run in the thread pool; ``on_end`` runs however it ends
    (finished, failed, or the client went away)."""
    try:
        while True:
            chunk = await run_in_threadpool(next, chunks, None)
            if chunk is None:
                return
            yield chunk
    finally:
        with contextlib.suppress(Exception):
            chunks.close()  # closes the store file
        for callback in on_end:
            callback()


_libc: ctypes.CDLL | None = None


def release_memory() -> None:
    """Return freed heap memory to the operating system (glibc's ``malloc_trim``)."""
    global _libc
    try:
        if _libc is None:
            name = ctypes.util.find_library("c")
            if name is None:
                return
            _libc = ctypes.CDLL(name)
        _libc.malloc_trim(0)
    except (OSError, AttributeError):  # not glibc: the allocator keeps its own policy
        log.debug("malloc_trim is not available", exc_info=True)
