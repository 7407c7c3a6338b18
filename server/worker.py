"""Code that runs inside the simulation worker processes.

Imported by spawned pool processes, so it imports the domain library and numpy only (no web
framework, no 3D scene). A job is one :func:`progvalve.simulate` call. Progress leaves the
process through a ``multiprocessing.Manager`` queue as ``(run_id, fraction, row)`` tuples at
most every ``progress_interval_s`` of wall time; cancellation arrives through a manager dict
of flags (``flags[run_id] = True``) that the job polls about every 50 ms of wall time.
"""

from __future__ import annotations

import contextlib
import io
import os
import time
import traceback
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

import progvalve
from progvalve.flowmap import FlowMap, parse_flowmap_csv
from server import orphans

PROGRESS_EVERY_SIM_S = 0.01
"""Simulated-time interval of the progress hook; the wall-clock throttle sits on top."""
CANCEL_POLL_S = 0.05
"""Wall-clock interval between two looks at the cancellation flag."""


@dataclass(frozen=True)
class JobSpec:
    """Everything a worker needs for one run (picklable)."""

    run_id: str
    config: dict[str, Any]
    flowmap_csv: bytes | None
    """The catalogue map's original CSV; None = the library's default map."""
    flowmap_name: str
    max_current_ma: float | None
    progress_interval_s: float
    progress_queue: Any = None
    """Manager queue proxy receiving ``(run_id, fraction, row)``; None = no progress."""
    cancel_flags: Any = None
    """Manager dict proxy; ``cancel_flags.get(run_id)`` true = stop."""
    valve_flowmaps: tuple[tuple[bytes, str, float | None] | None, ...] | None = None
    """(CSV, name, max current) of the map the controller uses for each valve (None = the
    catalogue map), from the run's ``valve_flowmap_ids``; the true valves keep the catalogue."""


@dataclass(frozen=True)
class JobResult:
    """Outcome of one job; the series come back already compressed (``npz`` bytes)."""

    status: str
    metrics: dict[str, Any] | None
    error: str | None
    wall_s: float
    series_npz: bytes | None = None
    n_rows: int = 0


WORKER_NICENESS = 10
"""Workers run at a lower CPU priority than the API process, which stays responsive."""


def init_worker() -> None:
    """Initializer of a pool process: lower its priority, exit when the service dies."""
    if hasattr(os, "nice"):
        with contextlib.suppress(OSError):
            os.nice(WORKER_NICENESS)
    orphans.watch_parent()


def ping() -> int:
    """A no-op job that starts a worker process ahead of the first run."""
    return 0


def compress_series(series: Mapping[str, np.ndarray]) -> bytes:
    """The series as ``np.savez_compressed`` bytes (column order kept)."""
    buf = io.BytesIO()
    arrays: dict[str, Any] = {k: np.asarray(v, dtype=np.float64) for k, v in series.items()}
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def series_names(data: bytes) -> list[str]:
    """Names of the series in a :func:`compress_series` blob, in stored order."""
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        return list(z.files)


def load_series(data: bytes, names: Sequence[str] | None = None) -> dict[str, np.ndarray]:
    """Inverse of :func:`compress_series`; only ``names`` are decompressed if given."""
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        return {name: z[name] for name in (z.files if names is None else names)}


def _flowmap(spec: JobSpec) -> FlowMap | None:
    if spec.flowmap_csv is None:
        return None
    return parse_flowmap_csv(
        spec.flowmap_csv,
        name=spec.flowmap_name,
        max_current_ma=spec.max_current_ma,
        max_bytes=max(len(spec.flowmap_csv), 1),
    )


def _controller_maps(spec: JobSpec, catalogue: FlowMap | None) -> tuple[FlowMap, ...] | None:
    """The per-valve maps the controller believes, or None (it uses the catalogue map)."""
    if not spec.valve_flowmaps:
        return None
    base = catalogue if catalogue is not None else progvalve.load_default_flowmap()
    return tuple(
        base
        if src is None
        else parse_flowmap_csv(src[0], name=src[1], max_current_ma=src[2], max_bytes=len(src[0]))
        for src in spec.valve_flowmaps
    )


def run_job(spec: JobSpec) -> JobResult:
    """Run one simulation; any error ends as a failed result, never as an exception."""
    wall0 = time.perf_counter()
    last_progress = -1.0e9
    last_poll = -1.0e9
    cancelled = False

    def progress(fraction: float, row: Mapping[str, float]) -> None:
        nonlocal last_progress
        if spec.progress_queue is None:
            return
        now = time.perf_counter()
        if now - last_progress < spec.progress_interval_s and fraction < 1.0:
            return
        last_progress = now
        spec.progress_queue.put(
            (spec.run_id, float(fraction), {k: float(v) for k, v in row.items()})
        )

    def cancel() -> bool:
        nonlocal last_poll, cancelled
        if cancelled or spec.cancel_flags is None:
            return cancelled
        now = time.perf_counter()
        if now - last_poll >= CANCEL_POLL_S:
            last_poll = now
            cancelled = bool(spec.cancel_flags.get(spec.run_id, False))
        return cancelled

    try:
        if cancel():
            return JobResult(
                "cancelled", None, "cancelled before start", time.perf_counter() - wall0
            )
        config = dict(spec.config)
        config.pop("valve_flowmap_ids", None)
        catalogue = _flowmap(spec)
        result = progvalve.simulate(
            config,
            flowmap=catalogue,
            controller_maps=_controller_maps(spec, catalogue),
            progress=progress,
            cancel=cancel,
            progress_every_s=PROGRESS_EVERY_SIM_S,
        )
        n_rows = len(result.series.get("t_s", ()))
        return JobResult(
            status=result.status,
            metrics=dict(result.metrics),
            error=result.error,
            wall_s=time.perf_counter() - wall0,
            series_npz=compress_series(result.series) if n_rows else None,
            n_rows=n_rows,
        )
    except Exception as exc:  # a bug or a divergence must end the run, not the worker
        detail = traceback.format_exception_only(type(exc), exc)[-1].strip()
        return JobResult("failed", None, f"simulation error: {detail}", time.perf_counter() - wall0)
