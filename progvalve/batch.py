"""Batches of runs behind one executor interface: a local process pool or a Dask cluster.

A batch is a list of run configs. :func:`run_batch` cuts it into chunks, runs every chunk on
an :class:`Executor` and returns one :class:`BatchRunResult` per config, in config order, with
the metrics of every run (SPEC §6) and its series only on request (``keep_series=True``,
thinned by ``series_every``), so that a thousand-run batch stays small in memory.

Backends
--------
:class:`LocalExecutor`
    A process pool on this machine (``spawn`` start method; ``workers`` processes, default
    ``os.cpu_count()``). The default.
:class:`DaskExecutor`
    The workers of a running Dask cluster, through ``dask.distributed.Client(address)``.
    The workers need progvalve (and numba for the fast engine) importable.

:func:`make_executor` picks one from a scheduler address: the ``scheduler`` argument or the
``PROGVALVE_DASK_SCHEDULER`` environment variable (e.g. ``tcp://10.0.0.5:8786``); without one
it is the local pool. Both backends give identical results for the same configs: every run
is deterministic (its sensor noise comes from its own ``seed``).

API
---
``run_batch(configs, *, executor=None, scheduler=None, workers=None, engine="auto",
keep_series=False, series_every=1, flowmap=None, valve_maps=None, boom=None,
chunk_size=None, on_result=None, cancel=None) -> list[BatchRunResult]``
    Run the batch. Give an ``executor`` to reuse one (e.g. a pool kept warm by a service);
    otherwise one is made from ``scheduler``/``workers`` and closed afterwards.
    ``on_result(result)`` is called for every run as results arrive (in config order);
    ``cancel()`` returning True stops the batch after the chunk in progress, and the runs not
    started come back with status ``cancelled``.
``monte_carlo_configs(n, seed=0, base=None, gain_spread=0.15, shift_spread_pct=5.0,
payload_range_kg=(0.0, 45.0)) -> list[RunConfig]``
    The issue's Monte Carlo: every valve's gain error uniform in ±15 % and dead-band shift
    uniform in ±5 %, the payload uniform in 0-45 kg, drawn from ``default_rng(seed)``.
``Executor``
    The protocol: ``map(fn, items)`` yields ``fn(item)`` for every item in item order, and
    ``close()`` releases the workers. ``fn`` and the items must pickle.

This module imports numpy and the standard library; Dask is imported only by
:class:`DaskExecutor`.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Literal, Protocol

import numpy as np

from progvalve.boom import BoomParams
from progvalve.config import RunConfig
from progvalve.errors import ConfigError
from progvalve.flowmap import FlowMap, load_default_flowmap
from progvalve.sim import Engine, simulate
from progvalve.valves import N_VALVES, ValveDeviation

__all__ = [
    "SCHEDULER_ENV",
    "BatchRunResult",
    "DaskExecutor",
    "Executor",
    "LocalExecutor",
    "make_executor",
    "monte_carlo_configs",
    "run_batch",
]

SCHEDULER_ENV = "PROGVALVE_DASK_SCHEDULER"
"""Environment variable with the address of a Dask scheduler; unset means the local pool."""

BatchEngine = Literal["auto", "fast", "reference"]


@dataclass
class BatchRunResult:
    """One run of a batch: its config, status and metrics, and its series if kept.

    ``series`` is None unless the batch was run with ``keep_series=True``; then it holds every
    ``series_every``-th logged sample of each series (SPEC §6 names).
    """

    index: int
    """Position of the config in the batch."""
    config: RunConfig
    status: str
    """``done``, ``failed`` or ``cancelled``."""
    metrics: dict[str, Any]
    error: str | None = None
    wall_s: float = 0.0
    series: dict[str, np.ndarray] | None = field(default=None, repr=False)


class Executor(Protocol):
    """Where a batch runs: ``map`` yields ``fn(item)`` per item in item order."""

    def map(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[Any]: ...

    def close(self) -> None: ...


def _warm_worker() -> None:
    """Pool initializer: load the compiled core from its cache before the first run."""
    from progvalve.sim import warm_up

    warm_up()


class LocalExecutor:
    """A pool of ``workers`` processes on this machine (default ``os.cpu_count()``).

    Processes are started with ``spawn`` (no state inherited from the caller) and load the
    compiled core once when they start.
    """

    def __init__(self, workers: int | None = None) -> None:
        n = (os.cpu_count() or 1) if workers is None else workers
        if not (isinstance(n, int) and n >= 1):
            raise ConfigError("workers", f"must be an integer >= 1, got {workers!r}")
        self.workers = n
        self._pool: Any = None

    def _ensure(self) -> Any:
        if self._pool is None:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            self._pool = ProcessPoolExecutor(
                self.workers,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_warm_worker,
            )
        return self._pool

    def map(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[Any]:
        futures = [self._ensure().submit(fn, item) for item in items]
        try:
            for f in futures:
                yield f.result()
        finally:
            for f in futures:
                f.cancel()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def __enter__(self) -> LocalExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class DaskExecutor:
    """The workers of a Dask cluster, via ``dask.distributed.Client(address)``.

    Parameters
    ----------
    address:
        Scheduler address, e.g. ``tcp://127.0.0.1:8786`` (or a ``Client`` to share).
    """

    def __init__(self, address: Any) -> None:
        try:
            from dask.distributed import Client
        except ImportError as exc:  # pragma: no cover - depends on the environment
            from progvalve.errors import EngineUnavailableError

            raise EngineUnavailableError(
                "the Dask backend needs dask.distributed: pip install 'progvalve[dask]'"
            ) from exc
        client_cls: Any = Client
        self._own = not isinstance(address, client_cls)
        self.client: Any = client_cls(address) if self._own else address

    def map(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[Any]:
        futures = self.client.map(fn, list(items), pure=False)
        try:
            for f in futures:
                yield f.result()
        finally:
            self.client.cancel(futures)

    def close(self) -> None:
        if self._own:
            self.client.close()

    def __enter__(self) -> DaskExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def make_executor(scheduler: str | None = None, workers: int | None = None) -> Executor:
    """The Dask backend if a scheduler address is given (argument or env), else the pool."""
    address = scheduler or os.environ.get(SCHEDULER_ENV) or None
    if address:
        return DaskExecutor(address)
    return LocalExecutor(workers)


@dataclass(frozen=True)
class _Chunk:
    """What one task runs: consecutive configs and the shared run options."""

    start: int
    configs: tuple[RunConfig, ...]
    valve_maps: tuple[FlowMap, ...]
    boom: BoomParams
    engine: str
    keep_series: bool
    series_every: int


def _run_chunk(chunk: _Chunk) -> list[BatchRunResult]:
    """Run the configs of one chunk in this process (the task of every backend)."""
    engine: Engine = "reference"
    if chunk.engine == "fast":
        engine = "fast"
    elif chunk.engine == "auto":
        engine = "compiled"
    out = []
    for i, cfg in enumerate(chunk.configs):
        r = simulate(cfg, valve_maps=chunk.valve_maps, boom=chunk.boom, engine=engine)
        series = None
        if chunk.keep_series:
            series = {k: np.array(v[:: chunk.series_every]) for k, v in r.series.items()}
        out.append(
            BatchRunResult(
                index=chunk.start + i,
                config=cfg,
                status=r.status,
                metrics=r.metrics,
                error=r.error,
                wall_s=r.wall_s,
                series=series,
            )
        )
    return out


def run_batch(
    configs: Sequence[RunConfig | Mapping[str, Any]],
    *,
    executor: Executor | None = None,
    scheduler: str | None = None,
    workers: int | None = None,
    engine: BatchEngine = "auto",
    keep_series: bool = False,
    series_every: int = 1,
    flowmap: FlowMap | None = None,
    valve_maps: tuple[FlowMap, ...] | None = None,
    boom: BoomParams | None = None,
    chunk_size: int | None = None,
    on_result: Callable[[BatchRunResult], None] | None = None,
    cancel: Callable[[], bool] | None = None,
) -> list[BatchRunResult]:
    """Run every config and return their results in config order (module docstring).

    Parameters
    ----------
    configs:
        Run configs (typed or JSON-like dicts); each is validated before anything runs.
    executor, scheduler, workers:
        Where to run: an executor to reuse, else :func:`make_executor` (scheduler, workers).
    engine:
        ``fast``, ``reference`` or ``auto`` (fast where numba is installed).
    keep_series, series_every:
        Keep each run's series, every ``series_every``-th sample (≥ 1); default metrics only.
    flowmap, valve_maps, boom:
        As for :func:`progvalve.simulate`, shared by every run.
    chunk_size:
        Runs per task; default: the batch split into about 8 tasks per worker.
    on_result, cancel:
        Hooks, see the module docstring.
    """
    if engine not in ("auto", "fast", "reference"):
        raise ConfigError("engine", f"must be auto, fast or reference; got {engine!r}")
    if not (isinstance(series_every, int) and series_every >= 1):
        raise ConfigError("series_every", f"must be an integer >= 1, got {series_every!r}")
    b = boom or BoomParams()
    cfgs: list[RunConfig] = []
    for i, c in enumerate(configs):
        try:
            cfg = c if isinstance(c, RunConfig) else RunConfig.from_dict(c)
            cfg.validate(b.payload_max_kg)
        except ConfigError as exc:
            raise ConfigError(f"configs[{i}].{exc.field}", exc.message) from None
        cfgs.append(cfg)
    if valve_maps is None:
        valve_maps = (flowmap or load_default_flowmap(),) * N_VALVES
    if not cfgs:
        return []
    own = executor is None
    ex = make_executor(scheduler, workers) if executor is None else executor
    n_workers = getattr(ex, "workers", None) or os.cpu_count() or 1
    size = chunk_size or max(1, math.ceil(len(cfgs) / (8 * n_workers)))
    chunks = [
        _Chunk(
            start,
            tuple(cfgs[start : start + size]),
            valve_maps,
            b,
            engine,
            keep_series,
            series_every,
        )
        for start in range(0, len(cfgs), size)
    ]
    results: list[BatchRunResult] = []
    try:
        for done in ex.map(_run_chunk, chunks):
            for r in done:
                results.append(r)
                if on_result is not None:
                    on_result(r)
            if cancel is not None and len(results) < len(cfgs) and cancel():
                break
    finally:
        if own:
            ex.close()
    for i in range(len(results), len(cfgs)):
        results.append(BatchRunResult(i, cfgs[i], "cancelled", {}, "batch cancelled"))
    return results


def monte_carlo_configs(
    n: int,
    seed: int = 0,
    base: RunConfig | None = None,
    gain_spread: float = 0.15,
    shift_spread_pct: float = 5.0,
    payload_range_kg: tuple[float, float] = (0.0, 45.0),
) -> list[RunConfig]:
    """``n`` configs with random true-valve errors and payloads (issue 5's Monte Carlo).

    From ``np.random.default_rng(seed)``, in this order: the ``n`` payloads (uniform in
    ``payload_range_kg``), the (n, 5) gain errors (uniform in ±``gain_spread``), the (n, 5)
    dead-band shifts (uniform in ±``shift_spread_pct`` %). Everything else, including any
    hysteresis or lag of the valves and the run's seed, comes from ``base`` (default: the
    reference ARC run, SPEC §7).
    """
    if not (isinstance(n, int) and n >= 0):
        raise ConfigError("n", f"must be an integer >= 0, got {n!r}")
    lo, hi = payload_range_kg
    if not 0.0 <= lo <= hi:
        raise ConfigError("payload_range_kg", f"must be 0 <= low <= high, got {payload_range_kg}")
    base = base or RunConfig()
    rng = np.random.default_rng(seed)
    payload = rng.uniform(lo, hi, n)
    gains = rng.uniform(-gain_spread, gain_spread, (n, N_VALVES))
    shifts = rng.uniform(-shift_spread_pct, shift_spread_pct, (n, N_VALVES))
    out = []
    for k in range(n):
        valves = tuple(
            ValveDeviation(
                gain_error=float(gains[k, i]),
                deadband_shift_pct=float(shifts[k, i]),
                hysteresis_pct=v.hysteresis_pct,
                lag_s=v.lag_s,
            )
            for i, v in enumerate(base.valves)
        )
        out.append(replace(base, payload_kg=float(payload[k]), valves=valves))
    return out
