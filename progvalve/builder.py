"""The process that compiles the engine into its cache: ``python -m progvalve.builder``.

Started by :func:`progvalve.warmup.start_background_build` (which hands it the cache's build
lock) or by hand. It compiles every kernel of the engine (docs/performance.md, §Cold start)
by running what uses them, part by part (:data:`progvalve.warmup.PARTS`), and writes how far
it has got to ``build.json`` in the cache directory: on every kernel that starts or ends
compiling (a numba compile listener; at most every :data:`WRITE_EVERY_S`) and every
:data:`HEARTBEAT_S` between them, since one kernel may compile for a minute. A kernel counts
as done once it has a compiled (or cached) version. At the end: ``ready``, or ``failed`` with
the error; and how long the build took goes beside the versioned caches
(``last-build.json``), for the next build's estimate.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import threading
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numba.core import event

from progvalve.config import RunConfig
from progvalve.flowmap import load_default_flowmap
from progvalve.jit import COMPILED, active_cache_dir, kernels
from progvalve.sim import run_samples, simulate
from progvalve.trajectory import Trajectory
from progvalve.validation import ReplayPlant, validate_log
from progvalve.warmup import (
    LAST_BUILD_FILE,
    PARTS,
    STATE_FILE,
    BuildState,
    State,
    _expected_s,
    _read_json,
    _take_lock,
    _write_json,
    build_state,
    building,
)

WRITE_EVERY_S = 0.2
"""Shortest interval between two writes of ``build.json`` on compile events."""
HEARTBEAT_S = 1.0
"""Interval of the writes of ``build.json`` between compile events."""


def _build_runs() -> None:
    for kind in ("arc", "pid"):
        simulate(RunConfig(controller=kind, duration_s=0.01))
    if COMPILED and not getattr(run_samples, "overloads", None):
        raise RuntimeError("the run loop was not compiled (it ran uncompiled during its build)")


def _build_others() -> None:
    n = 8
    flat = np.zeros(n)
    series = {
        "t_s": np.arange(n) * 2e-3,
        "q_rad": flat,
        "p1_pa": np.full(n, 2e6),
        "p2_pa": np.full(n, 2e6),
        **{f"u{i}_pct": flat for i in range(1, 6)},
    }
    for profile in ("rig", "ideal"):
        validate_log(series, plant=ReplayPlant(profile=profile))
    fm = load_default_flowmap()
    fm.command_for_flow(fm.flow([1e5, 2e5], [50.0, 60.0]), [1e5, 2e5])
    Trajectory(RunConfig().trajectory).evaluate([0.0, 0.1])


PART_BUILDERS: dict[str, Callable[[], None]] = {"runs": _build_runs, "others": _build_others}
"""What compiles each part of :data:`progvalve.warmup.PARTS` (run in that order)."""


class Progress(event.Listener):
    """Counts the kernels compiled so far into ``build.json`` (a numba compile listener)."""

    def __init__(
        self,
        directory: Path,
        total: list[Any],
        expected_s: float | None,
        on_change: Callable[[BuildState], None] | None = None,
    ) -> None:
        self.directory = directory
        self.total = total
        self.expected_s = expected_s
        self.on_change = on_change
        self.started_at = time.time()
        self.parts_ready: list[str] = []
        self.compiling: list[str] = []
        self.compiled_any = False
        self.last_write = 0.0
        self.lock = threading.Lock()

    def state(self, state: State, error: str | None = None) -> BuildState:
        done = sum(1 for k in self.total if getattr(k, "overloads", None))
        return BuildState(
            state=state,
            kernels_done=done if state != "ready" else len(self.total),
            kernels_total=len(self.total),
            parts_ready=tuple(self.parts_ready),
            elapsed_s=time.time() - self.started_at,
            expected_s=self.expected_s,
            kernel=self.compiling[-1] if state == "compiling" and self.compiling else None,
            pid=os.getpid(),
            error=error,
            started_at=self.started_at,
        )

    def write(
        self, state: State = "compiling", *, force: bool = False, error: str | None = None
    ) -> None:
        with self.lock:
            now = time.monotonic()
            if not force and now - self.last_write < WRITE_EVERY_S:
                return
            self.last_write = now
            st = self.state(state, error)
            with contextlib.suppress(OSError):
                _write_json(self.directory / STATE_FILE, st.to_dict())
        if self.on_change is not None:
            self.on_change(st)

    def on_start(self, ev: Any) -> None:
        fn = getattr(ev.data.get("dispatcher"), "py_func", None)
        self.compiling.append("?" if fn is None else f"{fn.__module__}.{fn.__qualname__}")
        self.compiled_any = True
        self.write()

    def on_end(self, ev: Any) -> None:
        if self.compiling:
            self.compiling.pop()
        self.write()


def build(
    *,
    wait: bool = True,
    progress: Callable[[BuildState], None] | None = None,
    lock_fd: int | None = None,
) -> BuildState:
    """Compile the whole engine in this process into its cache, or load it; returns the state.

    Under the cache directory's build lock (``lock_fd``: already held, closed at the end):
    if another process is building, wait for it (``wait=False``: return its state at once)
    and then load. ``progress`` gets the state whenever it is written. A failure is written
    (state ``failed``, with the error) and raised.
    """
    d = active_cache_dir()
    if lock_fd is None:
        if build_state(d).state == "ready":  # a built cache: load, no lock needed
            _load()
            return build_state(d)
        lock_fd = _take_lock(d, blocking=wait)
        if lock_fd is None:
            return build_state(d)
    try:
        if (_read_json(d / STATE_FILE) or {}).get("state") == "ready":  # built meanwhile
            _load()
            return build_state(d)
        return _compile(d, progress)
    finally:
        os.close(lock_fd)


def _load() -> None:
    with building():
        for name in PARTS:
            PART_BUILDERS[name]()


def _compile(d: Path, progress: Callable[[BuildState], None] | None) -> BuildState:
    # the progress counts every kernel, the inlined ones too: numba compiles each of them
    # once, and LLVM copies it into its callers
    tracker = Progress(d, list(kernels()), _expected_s(d), progress)
    tracker.write(force=True)
    event.register("numba:compile", tracker)  # type: ignore[no-untyped-call]
    done = threading.Event()

    def heartbeat() -> None:
        while not done.wait(HEARTBEAT_S):
            tracker.write(force=True)

    threading.Thread(target=heartbeat, name="progvalve-build-state", daemon=True).start()
    try:
        with building():
            for name in PARTS:
                PART_BUILDERS[name]()
                tracker.parts_ready.append(name)
                tracker.write(force=True)
    except BaseException as exc:
        detail = traceback.format_exception_only(type(exc), exc)[-1].strip()
        tracker.write("failed", force=True, error=detail)
        raise
    finally:
        done.set()
        event.unregister("numba:compile", tracker)  # type: ignore[no-untyped-call]
    tracker.write("ready", force=True)
    final = tracker.state("ready")
    if tracker.compiled_any:
        with contextlib.suppress(OSError):
            _write_json(
                d.parent / LAST_BUILD_FILE,
                {"seconds": final.elapsed_s, "kernels": final.kernels_total, "dir": d.name},
            )
    return final


def _watch_parent() -> None:
    parent = os.getppid()

    def watch() -> None:
        while True:
            time.sleep(0.5)
            if os.getppid() != parent:
                os._exit(0)

    threading.Thread(target=watch, name="progvalve-build-parent", daemon=True).start()


def main(argv: list[str] | None = None) -> int:
    """Build the compiled engine in the cache of ``PROGVALVE_CACHE_DIR`` (or the default)."""
    ap = argparse.ArgumentParser(prog="python -m progvalve.builder", description=main.__doc__)
    ap.add_argument("--niceness", type=int, default=0, help="CPU niceness of the build")
    ap.add_argument(
        "--exit-with-parent", action="store_true", help="stop when the starting process ends"
    )
    ap.add_argument("--wait", action="store_true", help="wait for a build that already runs")
    ap.add_argument("--lock-fd", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.niceness > 0 and hasattr(os, "nice"):
        with contextlib.suppress(OSError):
            os.nice(args.niceness)
    if args.exit_with_parent:
        _watch_parent()
    t0 = time.perf_counter()
    try:
        st = build(wait=args.wait, lock_fd=args.lock_fd)
    except Exception:
        traceback.print_exc()
        return 1
    print(
        f"progvalve.builder: {st.state} in {time.perf_counter() - t0:.1f} s "
        f"({st.kernels_total} kernels, {active_cache_dir()})",
        flush=True,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
