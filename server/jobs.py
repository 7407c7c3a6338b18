"""Background execution of runs: a fair queue in front of a spawn process pool.

Runs move queued → running → done, failed or cancelled. The runner keeps at most ``workers``
jobs in the :class:`~concurrent.futures.ProcessPoolExecutor` (``spawn`` context) and holds the
rest itself in :class:`FairQueue`, one lane per batch plus one for single runs, served round
robin, so a large sweep does not starve a single run or another batch.

Progress and cancellation cross the process boundary through a ``multiprocessing.Manager``:
workers put ``(run_id, fraction, row)`` on a queue that a listener thread drains into the live
state and the :class:`EventHub`; :meth:`JobRunner.cancel` sets a flag in a managed dict that
the worker polls. A worker that dies (``BrokenProcessPool``) fails the runs it had and the pool
is recreated for the next run. A result that cannot be stored (full disk, unserialisable
metrics) fails its run with the reason instead of leaving it ``running``. Workers and the
manager exit by themselves when the service process dies (:mod:`server.orphans`).

At start the runner re-queues the store's queued runs and marks runs left ``running`` by a
previous process failed with the error ``"interrupted"``; at stop it does the same to its own
running runs (their workers are told to stop), while queued runs stay queued for next time.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import math
import multiprocessing
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Mapping
from concurrent.futures import CancelledError, Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from multiprocessing.managers import SyncManager
from typing import Any

import progvalve
from server import orphans, worker
from server.exceptions import NotFoundError
from server.jsonsafe import finite
from server.storage import (
    INTERRUPTED,
    Repository,
    RunOutcome,
    RunRecord,
    RunStatus,
    SeriesBlob,
)

log = logging.getLogger("progvalve.server.jobs")

SINGLE_LANE = ""
"""Lane of runs that belong to no batch."""
DB_PROGRESS_EVERY_S = 0.5
"""How often the live progress of a running run is written to the store."""

JobTarget = Callable[[worker.JobSpec], worker.JobResult]


# ------------------------------------------------------------------------------ live events


@dataclass(frozen=True)
class RunEvent:
    """One live event of a run: ``kind`` is ``status``, ``progress`` or ``end``."""

    kind: str
    data: dict[str, Any]


@dataclass(eq=False)
class Subscription:
    """An SSE client's queue of events of one run, fed from any thread."""

    run_id: str
    loop: asyncio.AbstractEventLoop
    queue: asyncio.Queue[RunEvent] = field(default_factory=asyncio.Queue)
    max_backlog: int = 1000

    def _put(self, event: RunEvent) -> None:
        # a slow client loses progress events, never the status or the end
        if event.kind == "progress" and self.queue.qsize() >= self.max_backlog:
            return
        self.queue.put_nowait(event)


SHUTDOWN = RunEvent("shutdown", {})
"""Sent to every subscriber when the service stops: the stream closes without an end."""


class EventHub:
    """Fan-out of run events from the runner's threads to asyncio subscribers."""

    def __init__(self) -> None:
        self._subs: dict[str, set[Subscription]] = {}
        self._lock = threading.Lock()
        self._closed = False

    def subscribe(self, run_id: str, loop: asyncio.AbstractEventLoop) -> Subscription:
        sub = Subscription(run_id, loop)
        with self._lock:
            self._subs.setdefault(run_id, set()).add(sub)
            closed = self._closed
        if closed:
            sub._put(SHUTDOWN)
        return sub

    def close(self) -> None:
        """Tell every stream that the service stops (so that open streams let it stop)."""
        with self._lock:
            self._closed = True
            subs = [sub for group in self._subs.values() for sub in group]
        for sub in subs:
            with contextlib.suppress(RuntimeError):  # the subscriber's loop is closed
                sub.loop.call_soon_threadsafe(sub._put, SHUTDOWN)

    def unsubscribe(self, sub: Subscription) -> None:
        with self._lock:
            subs = self._subs.get(sub.run_id)
            if subs is not None:
                subs.discard(sub)
                if not subs:
                    del self._subs[sub.run_id]

    def publish(self, run_id: str, event: RunEvent) -> None:
        with self._lock:
            subs = list(self._subs.get(run_id, ()))
        for sub in subs:
            try:
                sub.loop.call_soon_threadsafe(sub._put, event)
            except RuntimeError:  # the subscriber's loop is closed
                self.unsubscribe(sub)


# ------------------------------------------------------------------------------ fair queue


class FairQueue:
    """Round-robin queue over lanes (one per batch, :data:`SINGLE_LANE` for single runs)."""

    def __init__(self) -> None:
        self._lanes: OrderedDict[str, deque[str]] = OrderedDict()

    def __len__(self) -> int:
        return sum(len(q) for q in self._lanes.values())

    def __bool__(self) -> bool:
        return bool(self._lanes)

    def push(self, lane: str, run_id: str) -> None:
        self._lanes.setdefault(lane, deque()).append(run_id)

    def pop(self) -> str | None:
        """The next run: the head of the first lane, which then goes to the back."""
        if not self._lanes:
            return None
        lane, q = next(iter(self._lanes.items()))
        run_id = q.popleft()
        if q:
            self._lanes.move_to_end(lane)
        else:
            del self._lanes[lane]
        return run_id

    def remove(self, run_id: str) -> bool:
        for lane, q in self._lanes.items():
            if run_id in q:
                q.remove(run_id)
                if not q:
                    del self._lanes[lane]
                return True
        return False


# ------------------------------------------------------------------------------ the runner


@dataclass
class LiveProgress:
    """Latest progress of a running run, as reported by its worker."""

    fraction: float
    row: dict[str, float]
    at: float = field(default_factory=time.monotonic)


@dataclass
class _InFlight:
    run_id: str
    future: Future[worker.JobResult] | None = None
    live: LiveProgress | None = None
    db_written_at: float = 0.0


def progress_event(run_id: str, fraction: float, row: Mapping[str, float]) -> dict[str, Any]:
    """Payload of a ``progress`` event: progress, θ̂, z1 and the working mode (SPEC §7)."""
    mode = int(row.get("mode", 0.0))
    try:
        mode_name = progvalve.Mode(mode).name
    except ValueError:
        mode_name = str(mode)

    def num(key: str) -> float | None:
        v = row.get(key)
        return v if v is not None and math.isfinite(v) else None

    return {
        "id": run_id,
        "progress": fraction,
        "t_s": num("t_s"),
        "theta_hat": [num(f"theta{i}_hat") for i in range(1, 5)],
        "thetaq_hat": num("thetaq_hat"),
        "z1": num("z1"),
        "e_rad": num("e_rad"),
        "q_rad": num("q_rad"),
        "qd_rad": num("qd_rad"),
        "mode": mode,
        "mode_name": mode_name,
    }


class JobRunner:
    """Runs queued runs in a process pool, fairly, with progress and cancellation.

    Parameters
    ----------
    repo:
        The store the runs live in.
    hub:
        Where live events go.
    workers:
        Number of worker processes (concurrent runs).
    progress_interval_s:
        Wall-clock interval of progress messages from a worker, s.
    flowmap_source:
        ``flowmap_id -> (csv bytes, name, max_current_ma)`` of a job's catalogue map.
    target:
        The job function (a module-level function the spawned workers can import).
    prestart:
        Start the worker processes at once instead of at the first run.
    """

    def __init__(
        self,
        repo: Repository,
        hub: EventHub,
        *,
        workers: int,
        progress_interval_s: float,
        flowmap_source: Callable[[str], tuple[bytes, str, float | None]],
        target: JobTarget = worker.run_job,
        prestart: bool = False,
    ) -> None:
        self._repo = repo
        self._hub = hub
        self._workers = workers
        self._interval = progress_interval_s
        self._flowmap_source = flowmap_source
        self._target = target
        self._prestart = prestart
        self._ctx = multiprocessing.get_context("spawn")
        self._cond = threading.Condition()
        self._queue = FairQueue()
        self._inflight: dict[str, _InFlight] = {}
        self._pool: ProcessPoolExecutor | None = None
        self._pool_broken = False
        self._manager: Any = None
        self._progress_q: Any = None
        self._cancel_flags: Any = None
        self._stopping = False
        self._threads: list[threading.Thread] = []
        self._listener: threading.Thread | None = None
        self._cancel_requested: set[str] = set()
        self._pool_lock = threading.Lock()
        """Guards the pool and the manager; held while they start (seconds), so never while
        holding ``_cond``, which the request handlers take."""

    # -------------------------------------------------------------------- lifecycle

    def start(self) -> None:
        """Recover the store's runs and start dispatching."""
        interrupted = self._repo.fail_running(INTERRUPTED)
        if interrupted:
            log.warning("marked %d interrupted run(s) failed: %s", len(interrupted), interrupted)
        queued = self._repo.queued_runs()
        with self._cond:
            for run in queued:
                self._queue.push(run.batch_id or SINGLE_LANE, run.id)
        targets = [(self._dispatch_loop, "progvalve-dispatch")]
        if self._prestart:
            targets.append((self._warm, "progvalve-warm"))
        for fn, name in targets:
            t = threading.Thread(target=fn, name=name, daemon=True)
            t.start()
            self._threads.append(t)

    def stop(self) -> None:
        """Stop dispatching; running runs end failed "interrupted", queued ones stay queued."""
        with self._cond:
            if self._stopping:
                return
            self._stopping = True
            running = list(self._inflight)
            self._cond.notify_all()
        for t in self._threads:
            t.join(timeout=10.0)
        with self._pool_lock:  # no pool or manager starts from here on
            pool, self._pool = self._pool, None
            manager, self._manager = self._manager, None
        if running:
            if self._cancel_flags is not None:
                with contextlib.suppress(OSError, EOFError):  # the manager may be gone
                    for rid in running:
                        self._cancel_flags[rid] = True
            self._repo.fail_running(INTERRUPTED, running)
            for rid in running:
                self._publish_end(rid)
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
        if self._progress_q is not None:
            with contextlib.suppress(OSError, EOFError):
                self._progress_q.put(None)
        if self._listener is not None:
            self._listener.join(timeout=5.0)
        if manager is not None:
            manager.shutdown()

    def _ensure_pool(self) -> ProcessPoolExecutor:
        """The live pool, created (with the manager) on first use or after a crash."""
        with self._pool_lock:
            if self._stopping:
                raise RuntimeError("the job runner is stopping")
            if self._manager is None:
                manager = SyncManager(ctx=self._ctx)
                manager.start(initializer=orphans.watch_parent)  # ends if this process dies
                self._manager = manager
                self._progress_q = self._manager.Queue()
                self._cancel_flags = self._manager.dict()
                self._listener = threading.Thread(
                    target=self._listen,
                    args=(self._progress_q,),
                    name="progvalve-progress",
                    daemon=True,
                )
                self._listener.start()
            if self._pool is not None and self._pool_broken:
                log.warning("worker pool broken; starting a new one")
                self._pool.shutdown(wait=False, cancel_futures=True)
                self._pool = None
            if self._pool is None:
                self._pool = ProcessPoolExecutor(
                    max_workers=self._workers,
                    mp_context=self._ctx,
                    initializer=worker.init_worker,
                )
                self._pool_broken = False
            return self._pool

    def _warm(self) -> None:
        try:
            pool = self._ensure_pool()
            for _ in range(self._workers):
                pool.submit(worker.ping)
        except Exception:  # warming is an optimisation only
            log.exception("could not start the worker processes")

    # -------------------------------------------------------------------- public API

    def enqueue(self, runs: list[RunRecord]) -> None:
        """Queue stored runs (status queued) for execution."""
        with self._cond:
            for run in runs:
                self._queue.push(run.batch_id or SINGLE_LANE, run.id)
            self._cond.notify_all()

    def cancel(self, run_id: str) -> bool:
        """Cancel a queued run now or ask a running one to stop; False if neither."""
        with self._cond:
            was_queued = self._queue.remove(run_id)
            inflight = not was_queued and run_id in self._inflight
            if inflight:
                self._cancel_requested.add(run_id)
            flags = self._cancel_flags
        if was_queued:  # out of the queue: nothing else touches it, store outside the lock
            outcome = RunOutcome("cancelled", None, "cancelled before start", None)
            stored = self._repo.finish_run(run_id, outcome, only_if="queued")
            if stored:
                self._publish_end(run_id)
            return stored
        if inflight and flags is not None:
            flags[run_id] = True
        return inflight

    def queued_count(self) -> int:
        """Runs waiting in the queue (not yet dispatched to a worker)."""
        with self._cond:
            return len(self._queue)

    def worker_pids(self) -> list[int]:
        """Process ids of the live pool's workers (empty before the pool starts)."""
        with self._pool_lock:
            pool = self._pool
        processes = getattr(pool, "_processes", None) or {}
        return sorted(int(pid) for pid in processes)

    def live(self, run_id: str) -> LiveProgress | None:
        """Latest progress of a running run, or None."""
        with self._cond:
            job = self._inflight.get(run_id)
            return None if job is None else job.live

    # -------------------------------------------------------------------- internals

    def _dispatch_loop(self) -> None:
        while True:
            with self._cond:
                while not self._stopping and not (
                    self._queue and len(self._inflight) < self._workers
                ):
                    self._cond.wait()
                if self._stopping:
                    return
                run_id = self._queue.pop()
                assert run_id is not None
                self._inflight[run_id] = _InFlight(run_id)
            try:
                self._start(run_id)
            except Exception as exc:
                log.exception("could not start run %s", run_id)
                self._finish(
                    run_id, worker.JobResult("failed", None, f"could not start: {exc}", 0.0)
                )

    def _start(self, run_id: str) -> None:
        try:
            run: RunRecord | None = self._repo.get_run(run_id)
        except NotFoundError:
            run = None
        if run is None or not self._repo.mark_running(run_id):
            self._release(run_id)  # deleted or cancelled meanwhile
            return
        self._hub.publish(
            run_id, RunEvent("status", {"id": run_id, "status": "running", "progress": 0.0})
        )
        if run.flowmap_id is not None:
            csv, name, max_ma = self._flowmap_source(run.flowmap_id)
        else:
            csv, name, max_ma = None, "default", None
        valve_maps = tuple(
            None if fm_id is None else self._flowmap_source(fm_id)
            for fm_id in run.config.get("valve_flowmap_ids") or ()
        )
        pool = self._ensure_pool()
        with self._cond:
            cancel_now = run_id in self._cancel_requested
        if cancel_now:
            self._cancel_flags[run_id] = True
        spec = worker.JobSpec(
            run_id=run_id,
            config=run.config,
            flowmap_csv=csv,
            flowmap_name=name,
            max_current_ma=max_ma,
            progress_interval_s=self._interval,
            progress_queue=self._progress_q,
            cancel_flags=self._cancel_flags,
            valve_flowmaps=valve_maps or None,
        )
        try:
            future = pool.submit(self._target, spec)
        except BrokenProcessPool:
            self._pool_broken = True
            future = self._ensure_pool().submit(self._target, spec)
        with self._cond:
            job = self._inflight.get(run_id)
            if job is not None:
                job.future = future
        future.add_done_callback(functools.partial(self._on_done, run_id))

    def _on_done(self, run_id: str, future: Future[worker.JobResult]) -> None:
        try:
            result = future.result()
        except BrokenProcessPool as exc:
            self._pool_broken = True  # the next _ensure_pool replaces it
            result = worker.JobResult("failed", None, f"worker process crashed: {exc}", 0.0)
        except CancelledError:
            result = worker.JobResult("failed", None, INTERRUPTED, 0.0)
        except Exception as exc:
            result = worker.JobResult("failed", None, f"worker error: {exc!r}", 0.0)
        self._finish(run_id, result)

    def _finish(self, run_id: str, result: worker.JobResult) -> None:
        try:
            with self._cond:
                stopping = self._stopping
            if not stopping:
                series = (
                    SeriesBlob("npz", result.n_rows, result.series_npz)
                    if result.series_npz is not None
                    else None
                )
                status: RunStatus = "failed"
                if result.status == "done":
                    status = "done"
                elif result.status == "cancelled":
                    status = "cancelled"
                outcome = RunOutcome(status, result.metrics, result.error, result.wall_s, series)
                try:
                    stored = self._repo.finish_run(run_id, outcome, only_if="running")
                except Exception as exc:
                    # e.g. a full disk, or metrics that do not serialise: record the failure
                    # without the series, so the run does not stay "running"
                    log.exception("could not store the result of run %s", run_id)
                    reason = f"could not store the result: {exc}"
                    stored = self._repo.finish_run(
                        run_id,
                        RunOutcome("failed", None, reason, result.wall_s),
                        only_if="running",
                    )
                if stored:
                    self._publish_end(run_id)
        except Exception:
            log.exception("could not store the failure of run %s", run_id)
        finally:
            self._release(run_id)

    def _release(self, run_id: str) -> None:
        with self._cond:
            self._inflight.pop(run_id, None)
            self._cancel_requested.discard(run_id)
            self._cond.notify_all()
        flags = self._cancel_flags
        if flags is not None:
            with contextlib.suppress(OSError, EOFError):
                flags.pop(run_id, None)

    def _publish_end(self, run_id: str) -> None:
        try:
            run = self._repo.get_run(run_id)
        except Exception:  # deleted
            return
        self._hub.publish(run_id, RunEvent("end", end_event(run)))

    def _listen(self, q: Any) -> None:
        while True:
            try:
                msg = q.get()
            except (OSError, EOFError):
                return
            if msg is None:
                return
            run_id, fraction, row = msg
            write_db = False
            with self._cond:
                job = self._inflight.get(run_id)
                if job is None:
                    continue
                now = time.monotonic()
                job.live = LiveProgress(fraction, row, now)
                if now - job.db_written_at >= DB_PROGRESS_EVERY_S:
                    job.db_written_at = now
                    write_db = True
            self._hub.publish(run_id, RunEvent("progress", progress_event(run_id, fraction, row)))
            if write_db:
                try:
                    self._repo.set_progress(run_id, fraction)
                except Exception:
                    log.exception("could not store progress of run %s", run_id)


def end_event(run: RunRecord) -> dict[str, Any]:
    """Payload of the final ``end`` event of a run."""
    return {
        "id": run.id,
        "status": run.status,
        "progress": run.progress,
        "error": run.error,
        "metrics": finite(run.metrics),
    }
