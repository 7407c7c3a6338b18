"""Batches of runs behind one executor interface: a local process pool or a Dask cluster.

A batch is a list of run configs. :func:`run_batch` cuts it into chunks, runs every chunk on
an :class:`Executor` and returns one :class:`BatchRunResult` per config, in config order, with
the metrics of every run (docs/model/simulation.md, §Simulation) and its series only on request
(``keep_series=True``,
thinned by ``series_every``), so that a thousand-run batch stays small in memory.

Backends
--------
:class:`LocalExecutor`
    A process pool on this machine (``spawn`` start method; ``workers`` processes, default
    ``os.cpu_count()``), one task per process at a time. The default.
:class:`DaskExecutor`
    The workers of a running Dask cluster, through ``dask.distributed.Client(address)``.
    The workers need progvalve (and numba for the compiled engine) importable.

:func:`make_executor` picks one from a scheduler address: the ``scheduler`` argument or the
``PROGVALVE_DASK_SCHEDULER`` environment variable (e.g. ``tcp://10.0.0.5:8786``); without one
it is the local pool. Both backends give identical results for the same configs: every run
is deterministic (its sensor noise comes from its own ``seed``).

API
---
``run_batch(configs, *, executor=None, scheduler=None, workers=None, engine="compiled",
keep_series=False, series_every=1, flowmap=None, valve_maps=None, boom=None,
chunk_size=None, on_result=None, cancel=None) -> list[BatchRunResult]``
    Run the batch. Give an ``executor`` to reuse one (e.g. a pool kept warm by a service);
    otherwise one is made from ``scheduler``/``workers`` and closed afterwards.
    ``on_result(result)`` is called for every run as results arrive (in config order);
    ``cancel()`` returning True stops the batch after the chunk in progress, and the runs not
    started come back with status ``cancelled``.
``monte_carlo_configs(n, seed=0, base=None, gain_spread=0.15, shift_spread_pct=5.0,
payload_range_kg=(0.0, 45.0)) -> list[RunConfig]``
    A Monte Carlo over valve errors and payload: every valve's gain error uniform in
    ±15 % and dead-band shift uniform in ±5 %, the payload uniform in 0-45 kg, drawn from
    ``default_rng(seed)``.
``Executor``
    The protocol: ``submit(fn, item)`` returns a :class:`concurrent.futures.Future` of
    ``fn(item)``, ``map(fn, items)`` yields ``fn(item)`` for every item in item order, and
    ``close()`` releases the workers. ``fn`` and the items must pickle. On the local pool a
    worker process that dies fails only its own task (:class:`WorkerCrashedError`).

This module imports numpy and the standard library; Dask is imported only by
:class:`DaskExecutor`. The service (``progvalve_server.jobs``) runs its runs, calibrations and
tunings through the same executors.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import multiprocessing
import os
import threading
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field, replace
from multiprocessing.connection import Connection, wait
from typing import Any, Protocol

import numpy as np

from progvalve.boom import BoomParams
from progvalve.config import RunConfig
from progvalve.errors import ConfigError
from progvalve.flowmap import FlowMap, load_default_flowmap
from progvalve.jit import refresh_cache_dir
from progvalve.sim import Engine, checked_config, resolve_engine, run_checked
from progvalve.valves import N_VALVES, ValveDeviation

__all__ = [
    "SCHEDULER_ENV",
    "BatchRunResult",
    "DaskExecutor",
    "Executor",
    "LocalExecutor",
    "WorkerCrashedError",
    "make_executor",
    "monte_carlo_configs",
    "run_batch",
]

SCHEDULER_ENV = "PROGVALVE_DASK_SCHEDULER"
"""Environment variable with the address of a Dask scheduler; unset means the local pool."""


@dataclass
class BatchRunResult:
    """One run of a batch: its config, status and metrics, and its series if kept.

    ``series`` is None unless the batch was run with ``keep_series=True``; then it holds every
    ``series_every``-th logged sample of each series
    (names of docs/model/simulation.md, §Simulation).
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


class WorkerCrashedError(RuntimeError):
    """The process running a task died (killed, out of memory); only that task fails."""


class Executor(Protocol):
    """Where work runs: ``submit`` one task, ``map`` many, ``close`` to release the workers.

    ``submit(fn, item)`` returns a :class:`concurrent.futures.Future` of ``fn(item)``;
    ``map`` yields ``fn(item)`` for every item in item order. ``fn`` and the items must
    pickle (``fn`` at module level).
    """

    @property
    def workers(self) -> int:
        """How many tasks run at once."""
        ...

    def submit(self, fn: Callable[[Any], Any], item: Any) -> Future[Any]: ...

    def map(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[Any]: ...

    def close(self) -> None: ...


def _map_with(ex: Executor, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[Any]:
    futures = [ex.submit(fn, item) for item in items]
    try:
        for f in futures:
            yield f.result()
    finally:
        for f in futures:
            f.cancel()


def _warm_worker() -> None:
    """Pool initializer: load the compiled core from its cache before the first run."""
    from progvalve.sim import warm_up

    warm_up()


def _worker_main(
    conn: Connection, initializer: Callable[[], None] | None, env: dict[str, str]
) -> None:
    """A worker process: set its environment, start up, then run tasks until told to stop."""
    os.environ.update(env)
    refresh_cache_dir()  # the environment may name the kernel cache
    if initializer is not None:
        initializer()
    conn.send(("ready", os.getpid()))
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):  # the parent is gone
            return
        if msg is None:
            return
        task_id, fn, item = msg
        try:
            reply: tuple[int, bool, Any] = (task_id, True, fn(item))
        except BaseException as exc:
            reply = (task_id, False, exc)
        try:
            conn.send(reply)
        except (EOFError, OSError):
            return
        except Exception as exc:  # the result or the exception does not pickle
            conn.send((task_id, False, RuntimeError(f"result does not pickle: {exc!r}")))


@dataclass
class _Proc:
    process: Any
    conn: Connection
    ready: bool = False
    task: tuple[int, Future[Any]] | None = None


class LocalExecutor:
    """A pool of ``workers`` processes on this machine (default ``os.cpu_count()``).

    Processes are started with ``spawn`` (no state inherited from the caller), get ``env``
    added to their environment, and run ``initializer`` once before their first task (default:
    load the compiled core). Each task goes to one idle process; a process that dies (e.g.
    ``kill -9``) fails only the task it was running, with :class:`WorkerCrashedError`, and is
    replaced. Workers exit by themselves when this process dies (their pipe closes).
    """

    def __init__(
        self,
        workers: int | None = None,
        *,
        initializer: Callable[[], None] | None = _warm_worker,
        env: Mapping[str, str] | None = None,
    ) -> None:
        n = (os.cpu_count() or 1) if workers is None else workers
        if not (isinstance(n, int) and n >= 1):
            raise ConfigError("workers", f"must be an integer >= 1, got {workers!r}")
        self.workers = n
        self._initializer = initializer
        self._env = dict(env or {})
        self._ctx = multiprocessing.get_context("spawn")
        self._lock = threading.Lock()
        self._pending: deque[tuple[int, Future[Any], Callable[[Any], Any], Any]] = deque()
        self._procs: list[_Proc] = []
        self._ids = itertools.count()
        self._thread: threading.Thread | None = None
        self._wake_r, self._wake_w = self._ctx.Pipe(duplex=False)
        self._closed = False

    # -------------------------------------------------------------------- public

    def start(self) -> None:
        """Start the worker processes now (else at the first task)."""
        with self._lock:
            if self._closed:
                raise RuntimeError("the executor is closed")
            if self._thread is None:
                for _ in range(self.workers):
                    self._procs.append(self._spawn())
                self._thread = threading.Thread(
                    target=self._loop, name="progvalve-pool", daemon=True
                )
                self._thread.start()

    def submit(self, fn: Callable[[Any], Any], item: Any) -> Future[Any]:
        self.start()
        future: Future[Any] = Future()
        with self._lock:
            self._pending.append((next(self._ids), future, fn, item))
        self._wake()
        return future

    def map(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[Any]:
        return _map_with(self, fn, items)

    def pids(self) -> list[int]:
        """Process ids of the live workers."""
        with self._lock:
            return sorted(int(p.process.pid) for p in self._procs if p.process.pid is not None)

    def close(self) -> None:
        """Stop the workers (a running task is abandoned) and cancel the tasks not started."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            thread = self._thread
        self._wake()
        if thread is not None:
            thread.join(timeout=30.0)
        with self._lock:
            procs, self._procs = self._procs, []
            pending, self._pending = list(self._pending), deque()
        for p in procs:
            with contextlib.suppress(OSError, ValueError):
                p.conn.send(None)
        for p in procs:
            p.process.join(timeout=5.0)
            if p.process.is_alive():
                p.process.kill()
                p.process.join(timeout=5.0)
            p.conn.close()
            if p.task is not None and not p.task[1].done():
                p.task[1].set_exception(WorkerCrashedError("the executor was closed"))
        for _, future, _, _ in pending:
            future.cancel()
        self._wake_r.close()
        self._wake_w.close()

    def __enter__(self) -> LocalExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -------------------------------------------------------------------- internals

    def _wake(self) -> None:
        with contextlib.suppress(OSError, ValueError):
            self._wake_w.send_bytes(b"")

    def _spawn(self) -> _Proc:
        parent, child = self._ctx.Pipe()
        process = self._ctx.Process(
            target=_worker_main,
            args=(child, self._initializer, self._env),
            name="progvalve-worker",
            daemon=True,
        )
        process.start()
        child.close()
        return _Proc(process, parent)

    def _loop(self) -> None:
        while True:
            with self._lock:
                if self._closed:
                    return
                self._dispatch()
                procs = list(self._procs)
            waitables: list[Any] = [self._wake_r]
            for p in procs:
                waitables += [p.conn, p.process.sentinel]
            ready = wait(waitables)
            if self._wake_r in ready:
                with contextlib.suppress(EOFError, OSError):
                    while self._wake_r.poll():
                        self._wake_r.recv_bytes()
            for p in procs:
                if p.conn in ready or p.process.sentinel in ready:
                    self._serve(p)

    def _dispatch(self) -> None:
        """Give pending tasks to idle ready workers (holding the lock)."""
        for p in self._procs:
            if not self._pending:
                return
            if not p.ready or p.task is not None:
                continue
            while self._pending:
                task_id, future, fn, item = self._pending.popleft()
                if not future.set_running_or_notify_cancel():
                    continue  # cancelled while pending
                try:
                    p.conn.send((task_id, fn, item))
                except Exception as exc:  # the task does not pickle, or the worker is gone
                    future.set_exception(exc)
                    continue
                p.task = (task_id, future)
                break

    def _serve(self, p: _Proc) -> None:
        """Read what a worker sent, or replace it when it died."""
        try:
            while p.conn.poll():
                msg = p.conn.recv()
                if msg[0] == "ready":
                    p.ready = True
                    continue
                task_id, ok, value = msg
                task, p.task = p.task, None
                if task is not None and task[0] == task_id:
                    if ok:
                        task[1].set_result(value)
                    else:
                        task[1].set_exception(value)
            if p.process.is_alive():
                return
        except (EOFError, OSError):
            pass
        p.process.join(timeout=5.0)
        code = p.process.exitcode
        with self._lock:
            if p in self._procs:
                self._procs.remove(p)
            if not self._closed:
                self._procs.append(self._spawn())
        p.conn.close()
        if p.task is not None and not p.task[1].done():
            p.task[1].set_exception(
                WorkerCrashedError(f"worker process {p.process.pid} died (exit code {code})")
            )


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
        self._live: dict[int, Any] = {}
        """Dask futures of unfinished tasks (a released future would cancel its task)."""
        self._lock = threading.Lock()

    @property
    def workers(self) -> int:
        """Number of workers of the cluster (threads count as workers)."""
        try:
            info = self.client.scheduler_info()
            return max(1, sum(int(w.get("nthreads", 1)) for w in info["workers"].values()))
        except Exception:
            return 1

    def submit(self, fn: Callable[[Any], Any], item: Any) -> Future[Any]:
        out: Future[Any] = Future()
        out.set_running_or_notify_cancel()
        remote = self.client.submit(fn, item, pure=False)
        key = id(remote)
        with self._lock:
            self._live[key] = remote

        def done(f: Any) -> None:
            with self._lock:
                self._live.pop(key, None)
            try:
                out.set_result(f.result())
            except BaseException as exc:
                out.set_exception(exc)

        remote.add_done_callback(done)
        return out

    def map(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[Any]:
        return _map_with(self, fn, items)

    def close(self) -> None:
        with self._lock:
            live, self._live = list(self._live.values()), {}
        if live:
            with contextlib.suppress(Exception):
                self.client.cancel(live)
        if self._own:
            self.client.close()

    def __enter__(self) -> DaskExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def make_executor(
    scheduler: str | None = None,
    workers: int | None = None,
    *,
    initializer: Callable[[], None] | None = _warm_worker,
    env: Mapping[str, str] | None = None,
) -> Executor:
    """The Dask backend if a scheduler address is given (argument or env), else the pool.

    ``initializer`` and ``env`` apply to the local pool's processes; a Dask cluster's workers
    are set up by whoever runs the cluster.
    """
    address = scheduler or os.environ.get(SCHEDULER_ENV) or None
    if address:
        return DaskExecutor(address)
    return LocalExecutor(workers, initializer=initializer, env=env)


@dataclass(frozen=True)
class _Chunk:
    """What one task runs: consecutive configs and the shared run options."""

    start: int
    configs: tuple[RunConfig, ...]
    valve_maps: tuple[FlowMap, ...]
    boom: BoomParams
    engine: Engine
    keep_series: bool
    series_every: int


def _run_chunk(chunk: _Chunk) -> list[BatchRunResult]:
    """Run the configs of one chunk in this process (the task of every backend)."""
    out = []
    for i, cfg in enumerate(chunk.configs):
        # validated against the boom when the batch was submitted
        r = run_checked(cfg, chunk.boom, valve_maps=chunk.valve_maps, engine=chunk.engine)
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
    engine: str = "compiled",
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
        ``compiled`` (default) or ``python``, as for :func:`progvalve.simulate` (older names
        are mapped by :func:`progvalve.sim.resolve_engine`).
    keep_series, series_every:
        Keep each run's series, every ``series_every``-th sample (≥ 1); default metrics only.
    flowmap, valve_maps, boom:
        As for :func:`progvalve.simulate`, shared by every run.
    chunk_size:
        Runs per task; default: the batch split into about 8 tasks per worker.
    on_result, cancel:
        Hooks, see the module docstring.
    """
    kind = resolve_engine(engine)
    if not (isinstance(series_every, int) and series_every >= 1):
        raise ConfigError("series_every", f"must be an integer >= 1, got {series_every!r}")
    b = boom or BoomParams()
    cfgs: list[RunConfig] = []
    for i, c in enumerate(configs):
        try:
            cfg = checked_config(c, b)
        except ConfigError as exc:
            raise ConfigError(f"configs[{i}].{exc.field}", exc.message) from None
        cfgs.append(cfg)
    if valve_maps is None:
        valve_maps = (flowmap or load_default_flowmap(),) * N_VALVES
    if not cfgs:
        return []
    own = executor is None
    ex = make_executor(scheduler, workers) if executor is None else executor
    n_workers = ex.workers
    size = chunk_size or max(1, math.ceil(len(cfgs) / (8 * n_workers)))
    chunks = [
        _Chunk(
            start,
            tuple(cfgs[start : start + size]),
            valve_maps,
            b,
            kind,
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
    """``n`` configs with random true-valve errors and payloads (the Monte Carlo).

    From ``np.random.default_rng(seed)``, in this order: the ``n`` payloads (uniform in
    ``payload_range_kg``), the (n, 5) gain errors (uniform in ±``gain_spread``), the (n, 5)
    dead-band shifts (uniform in ±``shift_spread_pct`` %). Everything else, including any
    hysteresis or lag of the valves and the run's seed, comes from ``base`` (default: the
    reference ARC run, docs/service/api.md, §HTTP API).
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
