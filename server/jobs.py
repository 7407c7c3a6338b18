"""Background execution of runs: a fair queue in front of a :mod:`progvalve.batch` executor.

Runs move queued → running → done, failed or cancelled. The runner keeps at most ``workers``
runs on the executor (the local spawn pool, or a Dask cluster when a scheduler is set) and
holds the rest itself in :class:`FairQueue`, one lane per batch plus one for single runs,
served round robin, so a large sweep does not starve a single run or another batch. A worker
whose run has come back takes the next one at once: a thread of its own stores the results,
so a slow write (SQLite checkpointing its log) holds up neither the executor nor the workers.
Calibrations and tunings are submitted to the same executor (:meth:`JobRunner.submit_task`);
nothing CPU-bound runs in the API process.

Progress and cancellation cross the process boundary through each job's link
(:mod:`progvalve_server.channel`): the worker sends ``(fraction, row)`` messages that go into the
live state and the :class:`EventHub`, and :meth:`JobRunner.cancel` sends the job a stop message. A
run's last live values also come back with its result and are published as a last ``progress`` event
before ``end``, so a run of a few milliseconds streams correctly. A worker process that dies fails
only the run it was running. A result that cannot be stored (full disk, unserialisable metrics)
fails its run with the reason instead of leaving it ``running``. Workers exit by themselves when the
service process dies.

At start the runner re-queues the store's queued runs, and runs left ``running`` by a process
that died are queued again while they have been started fewer than ``max_attempts`` times
(their ``note`` says so; past the limit they fail ``"interrupted"``). Runs are deterministic
from their stored config and seed, so a re-run gives the same result. At stop the runner
tells its running runs to stop and puts them back in the queue.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import math
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Mapping
from concurrent.futures import CancelledError, Future
from dataclasses import dataclass, field
from typing import Any

import progvalve
from progvalve.batch import Executor, LocalExecutor, WorkerCrashedError, make_executor
from progvalve.jsonsafe import finite
from progvalve_server import series_archive, worker
from progvalve_server.channel import JobLink, LinkHub
from progvalve_server.engine import EngineBuild
from progvalve_server.exceptions import NotFoundError, QueueFullError
from progvalve_server.storage import (
    INTERRUPTED,
    JOB_NOUNS,
    JobKind,
    Repository,
    RunOutcome,
    RunRecord,
    RunStatus,
    SeriesBlob,
    utc_now,
)

log = logging.getLogger("progvalve.server.jobs")

SINGLE_LANE = ""
"""Lane of runs that belong to no batch."""
DB_PROGRESS_EVERY_S = 0.5
"""How often the live progress of a running run is written to the store."""
STORE_BACKLOG = 8
"""How many finished runs may wait for their result to be stored while the workers go on
with the next runs (each holds its series, a few hundred kB)."""

JobTarget = Callable[[worker.JobInputs], worker.JobResult]


# ------------------------------------------------------------------------------ live events


@dataclass(frozen=True)
class RunEvent:
    """One live event of a run: ``kind`` is ``status``, ``progress`` or ``end``.

    A ``progress`` event also holds ``row``, the logged values at its instant, which the
    dashboard's stream sends and keeps (``/api/runs/{id}/live``); ``data`` is what every stream
    sends."""

    kind: str
    data: dict[str, Any]
    row: Mapping[str, float] | None = field(default=None, compare=False)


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
    future: Future[Any] | None = None
    live: LiveProgress | None = None
    db_written_at: float = field(default_factory=time.monotonic)
    """When the stored progress was last written: the first write comes
    :data:`DB_PROGRESS_EVERY_S` into the run, so a run shorter than that writes none."""
    finished: bool = False


def progress_event(run_id: str, fraction: float, row: Mapping[str, float]) -> dict[str, Any]:
    """Payload of a ``progress`` event: progress, θ̂, z1 and the working mode
    (docs/service/api.md, §HTTP API)."""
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
    """Runs queued runs on a :mod:`progvalve.batch` executor, fairly, with progress and
    cancellation; calibrations and tunings go to the same executor (:meth:`submit_task`).

    Parameters
    ----------
    repo:
        The store the runs live in.
    hub:
        Where live events go.
    workers:
        Number of worker processes of the local pool (concurrent runs).
    progress_interval_s:
        Wall-clock interval of progress messages from a worker, s.
    flowmap_source:
        ``flowmap_id -> (csv bytes, name, max_current_ma)`` of a job's catalogue map.
    target:
        The job function (a module-level function the workers can import).
    prestart:
        Start the worker processes at once instead of at the first run.
    scheduler:
        Address of a Dask scheduler; None = the local spawn pool.
    cache_dir:
        Directory of the compiled kernels' cache, given to the local pool's workers.
    max_attempts:
        Most times a run is started: a run interrupted by a crash of the service is queued
        again at the next start until it has been started this often.
    worker_niceness:
        CPU niceness of the local pool's workers.
    engine:
        The build of the workers' compiled engine; while runs are not compiled yet, their
        status and live events say how far it has got.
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
        scheduler: str | None = None,
        cache_dir: str | None = None,
        max_attempts: int = 3,
        worker_niceness: int = worker.WORKER_NICENESS,
        engine: EngineBuild | None = None,
    ) -> None:
        self._repo = repo
        self._engine = engine
        self._hub = hub
        self._workers = workers
        self._interval = progress_interval_s
        self._flowmap_source = flowmap_source
        self._target = target
        self._prestart = prestart
        self._scheduler = scheduler
        self._env = {worker.NICENESS_ENV: str(worker_niceness)}
        if cache_dir:
            self._env["PROGVALVE_CACHE_DIR"] = cache_dir
        self._max_attempts = max_attempts
        self._cond = threading.Condition()
        self._queue = FairQueue()
        self._inflight: dict[str, _InFlight] = {}
        """Runs dispatched and not yet stored (on a worker, or finished and waiting to be
        stored)."""
        self._busy: set[str] = set()
        """Runs on a worker: the ones of ``_inflight`` whose result has not come back."""
        self._results: deque[tuple[str, worker.JobResult]] = deque()
        """Results that came back, waiting for the store thread (:meth:`_store_loop`)."""
        self._executor: Executor | None = None
        self._links: LinkHub | None = None
        self._progress_handlers: dict[str, Callable[[Any], None]] = {}
        self._stopping = False
        self._threads: list[threading.Thread] = []
        self._cancel_requested: set[str] = set()
        self._exec_lock = threading.Lock()
        """Guards the executor; held while it starts (seconds), so never while holding
        ``_cond``, which the request handlers take."""

    # -------------------------------------------------------------------- lifecycle

    def start(self) -> None:
        """Recover the store's runs and start dispatching."""
        self._links = LinkHub(self._on_progress)
        requeued, failed = self._repo.recover_interrupted(self._max_attempts)
        if requeued:
            log.warning("queued %d interrupted run(s) again: %s", len(requeued), requeued)
        if failed:
            log.warning(
                "marked %d interrupted run(s) failed after %d attempts: %s",
                len(failed),
                self._max_attempts,
                failed,
            )
        queued = self._repo.queued_runs()
        with self._cond:
            for run in queued:
                self._queue.push(run.batch_id or SINGLE_LANE, run.id)
        targets = [
            (self._dispatch_loop, "progvalve-dispatch"),
            (self._store_loop, "progvalve-store"),
        ]
        if self._prestart:
            targets.append((self._warm, "progvalve-warm"))
        for fn, name in targets:
            t = threading.Thread(target=fn, name=name, daemon=True)
            t.start()
            self._threads.append(t)

    def stop(self) -> None:
        """Stop dispatching; running runs are told to stop and go back to the queue (with a
        note), queued ones stay queued for next time, and the complete results already back
        are stored first."""
        with self._cond:
            if self._stopping:
                return
            self._stopping = True
            running = list(self._inflight)
            self._cond.notify_all()
        for t in self._threads:
            t.join(timeout=10.0)
        with self._exec_lock:  # no executor starts from here on
            executor, self._executor = self._executor, None
        if running:
            if self._links is not None:
                for rid in running:
                    self._links.cancel(rid)
            note = f"the service stopped at {utc_now()} during this run; queued again"
            for rid in self._repo.requeue_running(running, note):
                self._hub.publish(
                    rid, RunEvent("status", {"id": rid, "status": "queued", "progress": 0.0})
                )
        if executor is not None:
            executor.close()
        if self._links is not None:
            self._links.close()

    def _ensure_executor(self) -> Executor:
        """The executor, created on first use."""
        with self._exec_lock:
            if self._stopping:
                raise RuntimeError("the job runner is stopping")
            if self._executor is None:
                self._executor = make_executor(
                    self._scheduler,
                    self._workers,
                    initializer=worker.init_worker,
                    env=self._env,
                )
            return self._executor

    def _warm(self) -> None:
        try:
            ex = self._ensure_executor()
            if isinstance(ex, LocalExecutor):
                ex.start()  # the workers load the compiled kernels as they start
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
        if was_queued:  # out of the queue: nothing else touches it, store outside the lock
            outcome = RunOutcome("cancelled", None, "cancelled before start", None)
            stored = self._repo.finish_run(run_id, outcome, only_if="queued")
            if stored:
                self._publish_end(run_id)
            return stored
        if inflight and self._links is not None:
            self._links.cancel(run_id)
        return inflight

    def queued_count(self) -> int:
        """Runs waiting in the queue (not yet dispatched to a worker)."""
        with self._cond:
            return len(self._queue)

    def engine_pending(self) -> dict[str, Any] | None:
        """How far the workers' engine has got while runs are not compiled yet, else None."""
        return None if self._engine is None else self._engine.pending()

    def engine_state(self) -> dict[str, Any] | None:
        """The build of the workers' engine (None when a Dask cluster runs the work)."""
        return None if self._engine is None else self._engine.described()

    def worker_pids(self) -> list[int]:
        """Process ids of the local pool's workers (empty before it starts, or on Dask)."""
        with self._exec_lock:
            ex = self._executor
        return ex.pids() if isinstance(ex, LocalExecutor) else []

    def live(self, run_id: str) -> LiveProgress | None:
        """Latest progress of a running run, or None."""
        with self._cond:
            job = self._inflight.get(run_id)
            return None if job is None else job.live

    def submit_task(self, fn: Callable[[Any], Any], inputs: Any) -> Future[Any]:
        """Run ``fn(inputs)`` on the executor (calibrations and tunings)."""
        return self._ensure_executor().submit(fn, inputs)

    def link(self, job_id: str, on_progress: Callable[[Any], None] | None = None) -> JobLink:
        """A link for a job that is not a run; ``on_progress(payload)`` gets its progress."""
        assert self._links is not None, "the runner is not started"
        if on_progress is not None:
            with self._cond:
                self._progress_handlers[job_id] = on_progress
        return self._links.link(job_id)

    def cancel_job(self, job_id: str) -> None:
        """Ask a job started with :meth:`link` to stop."""
        if self._links is not None:
            self._links.cancel(job_id)

    def forget_job(self, job_id: str) -> None:
        """A job started with :meth:`link` has finished."""
        with self._cond:
            self._progress_handlers.pop(job_id, None)
        if self._links is not None:
            self._links.forget(job_id)

    # -------------------------------------------------------------------- internals

    def _dispatch_loop(self) -> None:
        while True:
            with self._cond:
                while not self._stopping and not (
                    self._queue
                    and len(self._busy) < self._workers
                    and len(self._inflight) < self._workers + STORE_BACKLOG
                ):
                    self._cond.wait()
                if self._stopping:
                    return
                run_id = self._queue.pop()
                assert run_id is not None
                self._inflight[run_id] = _InFlight(run_id)
                self._busy.add(run_id)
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
        status = {"id": run_id, "status": "running", "progress": 0.0}
        engine = self.engine_pending()
        if engine is not None:
            status["engine"] = engine
        self._hub.publish(run_id, RunEvent("status", status))
        if run.flowmap_id is not None:
            csv, name, max_ma = self._flowmap_source(run.flowmap_id)
        else:
            csv, name, max_ma = None, "default", None
        valve_maps = tuple(
            None if fm_id is None else self._flowmap_source(fm_id)
            for fm_id in run.valve_flowmap_ids or ()
        )
        ex = self._ensure_executor()
        assert self._links is not None
        inputs = worker.JobInputs(
            run_id=run_id,
            config=run.config,
            flowmap_csv=csv,
            flowmap_name=name,
            max_current_ma=max_ma,
            progress_interval_s=self._interval,
            link=self._links.link(run_id),
            valve_flowmaps=valve_maps or None,
        )
        future = ex.submit(self._target, inputs)
        with self._cond:
            job = self._inflight.get(run_id)
            if job is not None:
                job.future = future
        future.add_done_callback(functools.partial(self._on_done, run_id))

    def _on_done(self, run_id: str, future: Future[worker.JobResult]) -> None:
        try:
            result = future.result()
        except CancelledError:
            result = worker.JobResult("failed", None, INTERRUPTED, 0.0)
        except Exception as exc:
            if isinstance(exc, WorkerCrashedError) or type(exc).__name__ == "KilledWorker":
                reason = f"worker process crashed: {exc}"
            else:
                reason = f"worker error: {exc!r}"
            result = worker.JobResult("failed", None, reason, 0.0)
        # called on the executor's thread: the worker is free now, and storing its result
        # (a write of its series, seconds when SQLite checkpoints) must not hold up the
        # executor or the next run, so the store thread does it
        with self._cond:
            self._busy.discard(run_id)
            self._results.append((run_id, result))
            self._cond.notify_all()

    def _store_loop(self) -> None:
        """Store the results that came back, in the order they came (:meth:`_finish`); at
        stop, the ones already back are stored before the thread ends, not run again."""
        while True:
            with self._cond:
                while not self._results:
                    if self._stopping:
                        return
                    self._cond.wait()
                run_id, result = self._results.popleft()
            self._finish(run_id, result)

    def _finish(self, run_id: str, result: worker.JobResult) -> None:
        try:
            with self._cond:
                stopping = self._stopping
                job = self._inflight.get(run_id)
                if job is not None:
                    job.finished = True  # late progress messages are dropped from here on
            # at stop, a run cut short goes back to the queue; a complete result is stored
            if not stopping or result.status == "done":
                series = (
                    SeriesBlob(series_archive.FORMAT, result.n_rows, result.series_npz)
                    if result.series_npz is not None
                    else None
                )
                status: RunStatus = "failed"
                if result.status == "done":
                    status = "done"
                elif result.status == "cancelled":
                    status = "cancelled"
                outcome = RunOutcome(
                    status, result.metrics, result.error, result.wall_s, series, final=result.final
                )
                final = result.final
                try:
                    stored = self._repo.finish_run(run_id, outcome, only_if="running")
                except Exception as exc:
                    # e.g. a full disk, or metrics that do not serialise: record the failure
                    # without the series or the last row (as small a write as can be), so
                    # the run does not stay "running"
                    log.exception("could not store the result of run %s", run_id)
                    reason = f"could not store the result: {exc}"
                    final = None
                    stored = self._repo.finish_run(
                        run_id,
                        RunOutcome("failed", None, reason, result.wall_s, final=None),
                        only_if="running",
                    )
                if stored:
                    if final is not None:
                        live = LiveProgress(float(final["fraction"]), final["row"])
                        self._hub.publish(
                            run_id,
                            RunEvent(
                                "progress",
                                progress_event(run_id, live.fraction, live.row),
                                live.row,
                            ),
                        )
                    self._publish_end(run_id)
        except Exception:
            log.exception("could not store the failure of run %s", run_id)
        finally:
            self._release(run_id)

    def _release(self, run_id: str) -> None:
        with self._cond:
            self._inflight.pop(run_id, None)
            self._busy.discard(run_id)
            self._cancel_requested.discard(run_id)
            self._cond.notify_all()
        if self._links is not None:
            self._links.forget(run_id)

    def _publish_end(self, run_id: str) -> None:
        try:
            run = self._repo.get_run(run_id)
        except Exception:  # deleted
            return
        self._hub.publish(run_id, RunEvent("end", end_event(run)))

    def _on_progress(self, job_id: str, payload: Any) -> None:
        """A message from a job's link (the link hub's reader threads)."""
        write_db = False
        with self._cond:
            job = self._inflight.get(job_id)
            handler = None if job is not None else self._progress_handlers.get(job_id)
            if job is not None:
                if job.finished:
                    return
                fraction, row = payload
                now = time.monotonic()
                job.live = LiveProgress(fraction, row, now)
                if now - job.db_written_at >= DB_PROGRESS_EVERY_S:
                    job.db_written_at = now
                    write_db = True
        if handler is not None:
            handler(payload)
            return
        if job is None:
            return
        event = progress_event(job_id, fraction, row)
        engine = self.engine_pending()
        if engine is not None:
            event["engine"] = engine
        self._hub.publish(job_id, RunEvent("progress", event, row))
        if write_db:
            try:
                self._repo.set_progress(job_id, fraction)
            except Exception:
                log.exception("could not store progress of run %s", job_id)


def end_event(run: RunRecord) -> dict[str, Any]:
    """Payload of the final ``end`` event of a run."""
    return {
        "id": run.id,
        "status": run.status,
        "progress": run.progress,
        "error": run.error,
        "metrics": finite(run.metrics),
    }


# ------------------------------------------------------------------ one-at-a-time jobs


class SerialJobService:
    """What the calibration and tuning services share: the store, the runner and one
    :class:`SerialJobs` queue for their kind; subclasses provide ``_launch`` and ``_complete``
    (as :class:`SerialJobs` calls them)."""

    def __init__(self, repo: Repository, runner: JobRunner, kind: JobKind) -> None:
        self._repo = repo
        self._runner = runner
        self._kind = kind
        self._serial = SerialJobs(JOB_NOUNS[kind], self._launch, self._complete)

    def recover(self) -> None:
        """Queue again the jobs a previous process left queued or running."""
        for job_id in self._repo.requeue_jobs(self._kind):
            self._serial.push(job_id)

    def close(self) -> None:
        self._serial.close()

    def _launch(self, job_id: str) -> Future[Any] | None:
        raise NotImplementedError

    def _complete(
        self, job_id: str, future: Future[Any] | None, error: BaseException | None
    ) -> None:
        raise NotImplementedError


def check_job_room(repo: Repository, kind: JobKind, max_active: int) -> None:
    """Refuse a new job (429) while ``max_active`` jobs of its kind are queued or running."""
    n = repo.count_active_jobs(kind)
    if n >= max_active:
        raise QueueFullError(
            f"{n} {kind} are queued or running, the limit is {max_active}; "
            "retry when one has finished"
        )


def job_result(
    repo: Repository,
    kind: JobKind,
    job_id: str,
    future: Future[Any] | None,
    error: BaseException | None,
) -> Any:
    """The result of a job's finished task; None once the job is stored as failed (its task
    could not start, raised, or returned nothing)."""
    result: Any = None
    if error is None and future is not None:
        try:
            result = future.result()
        except BaseException as exc:
            error = exc
    if result is None:
        reason = f"{type(error).__name__}: {error}" if error is not None else "no result"
        log.error("%s %s failed: %s", JOB_NOUNS[kind], job_id, reason)
        repo.finish_job(kind, job_id, "failed", None, reason)
    return result


class SerialJobs:
    """Jobs of one kind (calibrations, tunings), one at a time in arrival order, each
    submitted to the runner's executor by ``launch``.

    ``launch(job_id)`` marks the job running and returns the future of its task, or None when
    the job is no longer queued; ``complete(job_id, future)`` stores the outcome. Both run
    outside the lock; ``complete`` runs in the executor's callback thread.
    """

    def __init__(
        self,
        name: str,
        launch: Callable[[str], Future[Any] | None],
        complete: Callable[[str, Future[Any] | None, BaseException | None], None],
    ) -> None:
        self.name = name
        self._launch = launch
        self._complete = complete
        self._lock = threading.Lock()
        self._queue: deque[str] = deque()
        self._busy: str | None = None
        self._closed = False

    def push(self, job_id: str) -> None:
        with self._lock:
            self._queue.append(job_id)
        self._next()

    def remove(self, job_id: str) -> bool:
        """Take a job out of the queue; False if it is not waiting there."""
        with self._lock:
            if job_id in self._queue:
                self._queue.remove(job_id)
                return True
            return False

    def running(self) -> str | None:
        with self._lock:
            return self._busy

    def close(self) -> None:
        """Start nothing more (the service stops; queued jobs stay queued in the store)."""
        with self._lock:
            self._closed = True
            self._queue.clear()

    def _next(self) -> None:
        while True:
            with self._lock:
                if self._closed or self._busy is not None or not self._queue:
                    return
                job_id = self._queue.popleft()
                self._busy = job_id
            try:
                future = self._launch(job_id)
            except Exception as exc:
                log.exception("could not start %s %s", self.name, job_id)
                self._finished(job_id, None, exc)
                continue
            if future is None:
                with self._lock:
                    self._busy = None
                continue
            future.add_done_callback(functools.partial(self._finished, job_id))
            return

    def _finished(
        self, job_id: str, future: Future[Any] | None, error: BaseException | None = None
    ) -> None:
        try:
            with self._lock:
                closed = self._closed
            if not closed:
                self._complete(job_id, future, error)
        except Exception:
            log.exception("could not store the outcome of %s %s", self.name, job_id)
        finally:
            with self._lock:
                if self._busy == job_id:
                    self._busy = None
        if future is not None:  # from the callback: start the next one
            self._next()
