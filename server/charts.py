"""Catalogue charts at the service: read in a child process with a time and a memory limit,
then turned into a map (:func:`digitise`) with its provenance.

A PDF is a program of sorts: its streams may inflate a thousandfold, its pages may hold
millions of paths. The service never parses one in its own process. Each reading or rendering
of a chart (:func:`progvalve.chart.read_chart`, :func:`progvalve.chart.render_chart_page`) runs
in a spawned reader process whose address space is capped (``RLIMIT_AS``, the settings'
``chart_memory_bytes`` above what the interpreter holds at start) and whose CPU time is capped
too; the service waits at most ``chart_timeout_s`` for an answer and kills the process after
that. A file that needs more is refused with 422, naming the file; the service is untouched.
At most :data:`READERS` files are read at once; a request beyond them waits up to
:data:`WAIT_S` and then gets 503 with ``Retry-After``.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import multiprocessing
import os
import threading
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

import numpy as np
from numpy.typing import NDArray

from progvalve.chart import ChartMap, ChartReading, ChartSpec, chart_flowmap, chart_spec, file_type
from progvalve.errors import ChartError
from progvalve_server.exceptions import InvalidInputError, ServiceBusyError

READERS = 2
"""Chart files read at once."""
WAIT_S = 20.0
"""Longest wait for a free reader before 503."""


@dataclass(frozen=True)
class ReaderLimits:
    """Time (s) and memory (bytes) one reading may take."""

    timeout_s: float
    memory_bytes: int


def _address_space_bytes() -> int | None:
    """Current virtual memory size of this process (Linux), or None."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[0])
        return pages * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return None


def _cap(limits: ReaderLimits) -> None:
    """Cap this process's address space and CPU time (Linux; elsewhere nothing)."""
    try:
        import resource

        start = _address_space_bytes()
        if start is not None:
            cap = start + limits.memory_bytes
            resource.setrlimit(resource.RLIMIT_AS, (cap, cap))
        cpu = int(limits.timeout_s * USES_PER_READER) + 10
        resource.setrlimit(resource.RLIMIT_CPU, (cpu, cpu + 5))
    except (ImportError, ValueError, OSError):  # pragma: no cover - not Linux
        pass


def _serve(conn: Connection, limits: ReaderLimits) -> None:
    """Entry point of a reader process: import, cap, then answer ``(fn, args, kwargs)``
    requests with ``(status, value)`` until the pipe closes (the service stopped or died)."""
    import progvalve.chart as chart  # the libraries first: they count towards the start

    _cap(limits)
    conn.send(("ready", None))
    while True:
        try:
            request = conn.recv()
        except (EOFError, OSError):
            return
        if request is None:
            return
        fn, args, kwargs = request
        try:
            reply: tuple[str, Any] = ("ok", getattr(chart, fn)(*args, **kwargs))
        except ChartError as exc:
            reply = ("refused", exc)
        except MemoryError:
            reply = ("memory", None)
        except ImportError as exc:  # the service was installed without the charts extra
            reply = ("missing", f"{exc}; install progvalve[charts]")
        except Exception as exc:  # a parser's own error on a broken file
            reply = ("failed", f"{type(exc).__name__}: {exc}"[:300])
        try:
            conn.send(reply)
        except MemoryError:
            conn.send(("memory", None))
        if reply[0] in ("memory", "failed", "missing"):
            return  # a process that ran out of memory is not trusted again


START_TIMEOUT_S = 120.0
"""Longest start of a reader process (an interpreter importing numpy, numba, pdfplumber)."""
USES_PER_READER = 50
"""Readings a reader process serves before it is replaced (so nothing accumulates)."""


class _Process:
    """One reader process and its end of the pipe."""

    def __init__(self, ctx: Any, limits: ReaderLimits) -> None:
        self.conn, child = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(target=_serve, args=(child, limits), daemon=True)
        self.proc.start()
        child.close()
        self.uses = 0
        # the interpreter and the libraries load before the request's time starts
        ready = False
        with contextlib.suppress(EOFError, OSError):
            ready = self.conn.poll(START_TIMEOUT_S) and self.conn.recv()[0] == "ready"
        if not ready:
            self.stop()
            raise ChartError(
                "the chart reader did not start (is the 'charts' extra installed?)", field="file"
            )

    def stop(self) -> None:
        with contextlib.suppress(OSError, ValueError):
            self.conn.close()
        if self.proc.is_alive():
            self.proc.kill()
        self.proc.join(5.0)
        with contextlib.suppress(ValueError):
            self.proc.close()


class ChartReader:
    """Runs the chart functions in capped reader processes (see the module docstring).

    A reader process is started on first use and kept for the next request while it stays
    healthy (at most :data:`USES_PER_READER` requests); one that ran over its time, ran out of
    memory or failed is stopped and replaced.
    """

    def __init__(self, limits: ReaderLimits) -> None:
        self.limits = limits
        self._slots = threading.BoundedSemaphore(READERS)
        self._ctx = multiprocessing.get_context("spawn")
        self._idle: list[_Process] = []
        self._lock = threading.Lock()

    def call(self, fn: str, *args: Any, **kwargs: Any) -> Any:
        """``progvalve.chart.<fn>(*args, **kwargs)`` in a reader process.

        Raises
        ------
        ChartError
            What the function raised, or (``file``) the reading took too long, needed too
            much memory, or stopped.
        ServiceBusyError
            No reader became free within :data:`WAIT_S`.
        """
        if not self._slots.acquire(timeout=WAIT_S):
            raise ServiceBusyError(
                f"{READERS} chart files are being read; try again in a few seconds",
                retry_after_s=5,
            )
        try:
            with self._lock:
                proc = self._idle.pop() if self._idle else None
            if proc is None or not proc.proc.is_alive():
                if proc is not None:
                    proc.stop()
                proc = _Process(self._ctx, self.limits)
            status, value = self._ask(proc, fn, args, kwargs)
            proc.uses += 1
            if status in ("ok", "refused") and proc.uses < USES_PER_READER:
                with self._lock:
                    self._idle.append(proc)
            else:
                proc.stop()
        finally:
            self._slots.release()
        if status == "ok":
            return value
        if status == "refused":
            raise value
        if status == "memory":
            mib = self.limits.memory_bytes // (1024 * 1024)
            raise ChartError(
                f"reading the file needs more than {mib} MiB of memory (a page rendered at a "
                "high dpi, or a stream that inflates too far)",
                field="file",
            )
        if status == "missing":
            raise RuntimeError(f"the chart reader cannot run: {value}")
        raise ChartError(f"the file could not be read ({value})", field="file")

    def _ask(
        self, proc: _Process, fn: str, args: tuple[Any, ...], kwargs: dict[str, Any]
    ) -> tuple[str, Any]:
        try:
            proc.conn.send((fn, args, kwargs))
            if not proc.conn.poll(self.limits.timeout_s):
                proc.stop()
                raise ChartError(
                    f"reading the file took longer than {self.limits.timeout_s:g} s; a page "
                    "with fewer objects, or a lower dpi, reads faster",
                    field="file",
                )
            reply: tuple[str, Any] = proc.conn.recv()
            return reply
        except (EOFError, OSError, BrokenPipeError):
            proc.stop()
            raise ChartError(
                f"the reader of the file stopped (exit code {proc.proc.exitcode}): the file "
                "needs more time or memory than this server allows",
                field="file",
            ) from None

    def close(self) -> None:
        """Stop the idle reader processes."""
        with self._lock:
            idle, self._idle = self._idle, []
        for proc in idle:
            proc.stop()


# -- the request's steps ---------------------------------------------------------------------

MAX_PROVENANCE_POINTS = 2000
"""Points of a curve kept in the provenance (evenly thinned beyond; vector curves have fewer)."""


@dataclass(frozen=True)
class Digitised:
    """A chart read and turned into a map: the spec, what was read, the map, the provenance."""

    spec: ChartSpec
    reading: ChartReading
    chart_map: ChartMap
    provenance: dict[str, Any]


def parse_spec(text: str) -> ChartSpec:
    """The chart spec of a request's ``spec`` form field (JSON).

    Raises
    ------
    InvalidInputError
        Not JSON (``spec``).
    ChartError
        A field that cannot work.
    """
    try:
        obj = json.loads(text)
    except (ValueError, RecursionError) as exc:  # JSONDecodeError, or a number too long
        raise InvalidInputError(("body", "spec"), f"not valid JSON: {exc}"[:300]) from None
    return chart_spec(obj)


def digitise(
    reader: ChartReader, data: bytes, spec: ChartSpec, *, name: str, max_pixels: int
) -> Digitised:
    """Read the chart in a capped child process, then make and validate its map here."""
    file_type(data)  # refuse anything else before a process is started
    sha = hashlib.sha256(data).hexdigest()
    reading: ChartReading = reader.call("read_chart", data, spec, max_pixels=max_pixels)
    chart_map = chart_flowmap(reading, spec, name=name, source_sha256=sha)
    return Digitised(spec, reading, chart_map, provenance(reading, spec, chart_map, sha))


def _thin(n: int) -> NDArray[np.int64]:
    if n <= MAX_PROVENANCE_POINTS:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, MAX_PROVENANCE_POINTS).round().astype(np.int64))


def _finite(values: NDArray[np.float64]) -> list[float]:
    return [float(v) if math.isfinite(v) else 0.0 for v in values.tolist()]


def provenance(
    reading: ChartReading, spec: ChartSpec, chart_map: ChartMap, sha256: str
) -> dict[str, Any]:
    """The JSON form of :class:`~progvalve_server.schemas.ChartProvenance`."""
    curves = []
    for c in reading.curves:
        k = _thin(c.page_xy.shape[0])
        cs = spec.curves[c.index]
        curves.append(
            {
                "index": c.index,
                "held_at": cs.held_at,
                "label": cs.label,
                "color": c.color,
                "method": c.method,
                "n_points": int(c.page_xy.shape[0]),
                "page_xy": [[round(float(x), 3), round(float(y), 3)] for x, y in c.page_xy[k]],
                "x": _finite(c.x_axis[k]),
                "y": _finite(c.y_axis[k]),
                "columns": c.columns,
                "columns_without_trace": c.columns_without_trace,
                "gaps": [[a, b] for a, b in c.gaps],
                "marks": c.marks,
            }
        )
    source = dict(spec.source or {})
    source.pop("dry_run", None)
    return {
        "file_sha256": sha256,
        "file_type": reading.file_type,
        "page": reading.page,
        "n_pages": reading.n_pages,
        "page_size": list(reading.page_size),
        "page_unit": reading.page_unit,
        "mode": reading.mode,
        "dpi": reading.dpi,
        "spec": source,
        "x_grid": list(chart_map.x_grid),
        "curves": curves,
    }
