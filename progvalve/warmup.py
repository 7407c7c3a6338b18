"""The compiled engine, built once per kernel cache, behind the first runs, with progress.

numba compiles the engine's kernels (:mod:`progvalve.jit`) on their first call: about a minute
on two cores, after which they are cached on disk and load in a fraction of a second. The build
happens once per cache directory, in a process of its own (:mod:`progvalve.builder`), whoever
asks first; everyone can see how far it has got, and runs go on meanwhile
(docs/performance.md, §Cold start):

* The builder holds a file lock in the cache directory (``build.lock``) while it compiles and
  writes how far it has got (kernels compiled of all of them, seconds so far, the last
  build's duration on this machine) to ``build.json`` beside it; :func:`build_state` reads
  it from any process. :func:`start_background_build` starts a builder unless the cache is
  built or one runs; it takes the lock itself and hands it to the new process, so two
  processes never start two builds. :func:`wait_for_build` starts one if need be and waits
  for it.
* :func:`run_steps` gives :func:`progvalve.simulate` the function that steps its run. Once
  the cache is built, it is the compiled kernel. Before that it starts the build
  (``PROGVALVE_COLD_START=background``, the default) and steps the run with the kernel's
  uncompiled twin (:func:`progvalve.jit.python_version`: the same code, the same results bit
  for bit) :data:`TWIN_CHUNK_SAMPLES` samples at a time, moving on to the compiled kernel
  between two chunks as soon as the build has compiled the run loop: the first run does not
  wait. ``PROGVALVE_COLD_START=wait`` waits for the build instead.

The build runs in parts (:data:`PARTS`): ``runs`` (every controller kind through the run loop,
the true-parameter pass included), after which runs are compiled, then ``others`` (the
validation replay, the vectorised map and reference functions).
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

from progvalve.jit import COMPILED, active_cache_dir, python_version

if sys.platform != "win32":
    import fcntl

__all__ = [
    "COLD_START_ENV",
    "PARTS",
    "BuildState",
    "RunSteps",
    "build_state",
    "building",
    "ready_for_runs",
    "run_steps",
    "start_background_build",
    "wait_for_build",
]

STATE_FILE = "build.json"
LOCK_FILE = "build.lock"
LOG_FILE = "build.log"
LAST_BUILD_FILE = "last-build.json"
"""Beside the versioned cache directories: how long the last build on this machine took."""
BUILD_COMMAND = ("-m", "progvalve.builder")
"""The interpreter's arguments that run the builder (:func:`progvalve.builder.main`)."""
PARTS = ("runs", "others")
"""The parts of a build, in order; runs are compiled once ``runs`` is built."""
COLD_START_ENV = "PROGVALVE_COLD_START"
"""``background`` (default): runs go on uncompiled while the engine builds behind them;
``wait``: a process waits for the build (starting it if none runs) before its first run."""
POLL_S = 0.5
"""Interval of the looks at a build that is awaited in part."""
TWIN_CHUNK_SAMPLES = 250
"""Samples the uncompiled twin runs between two looks at the build (about 0.2-0.3 s)."""

State = Literal["missing", "compiling", "ready", "failed", "interrupted"]
Policy = Literal["background", "wait"]


@dataclass(frozen=True)
class BuildState:
    """How far the build of the compiled engine in one cache directory has got.

    ``state``: ``missing`` (never started), ``compiling``, ``ready``, ``failed`` (``error``
    says why) or ``interrupted`` (its process ended without finishing: the next build goes
    on from the kernels it cached).
    """

    state: State
    kernels_done: int = 0
    kernels_total: int = 0
    parts_ready: tuple[str, ...] = ()
    elapsed_s: float = 0.0
    """Seconds since the build started (to its end once it has ended)."""
    expected_s: float | None = None
    """How long the last build on this machine took (None: no build finished here yet)."""
    kernel: str | None = None
    """The kernel being compiled."""
    pid: int | None = None
    error: str | None = None
    started_at: float | None = None
    """Unix time of the build's start."""

    @property
    def ready_for_runs(self) -> bool:
        """Runs are compiled from now on (the ``runs`` part is built)."""
        return "runs" in self.parts_ready

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["parts_ready"] = list(self.parts_ready)
        out["ready_for_runs"] = self.ready_for_runs
        return out

    def describe(self) -> str:
        """One sentence for people: what is compiling, how far, what runs do meanwhile."""
        if self.state == "ready":
            return "the compiled engine is ready"
        if self.state == "failed":
            return f"compiling the engine failed ({self.error}); runs compile it themselves"
        done = (
            f"{self.kernels_done} of {self.kernels_total} kernels"
            if self.kernels_total
            else "starting"
        )
        took = f", {self.elapsed_s:.0f} s"
        if self.expected_s is not None:
            took += f" of about {self.expected_s:.0f} s"
        if self.ready_for_runs:
            return f"runs are compiled; compiling the rest of the engine: {done}{took}"
        if self.state == "compiling":
            return (
                f"compiling the simulation engine (once per install and version): {done}{took};"
                " runs go on uncompiled meanwhile, with the same results, more slowly"
            )
        return "the compiled engine is not built yet; the first run starts building it"


# ------------------------------------------------------------------------- state and lock


def _state_dir(directory: Path | None) -> Path:
    return active_cache_dir() if directory is None else directory


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        raw = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return raw if isinstance(raw, dict) else None


def _write_json(path: Path, data: dict[str, Any]) -> None:
    """Write ``data`` so that a reader sees the old file or the new one, never a part."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}")
    tmp.write_text(json.dumps(data))
    os.replace(tmp, path)


def _take_lock(directory: Path, *, blocking: bool, shared: bool = False) -> int | None:
    """A file descriptor holding ``directory``'s build lock; None if ``blocking`` is False and
    another process holds it. Closing the descriptor (or ending the process) releases it."""
    directory.mkdir(parents=True, exist_ok=True)
    fd = os.open(directory / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    if sys.platform == "win32":  # no lock: each process may compile
        return fd
    mode = fcntl.LOCK_SH if shared else fcntl.LOCK_EX
    try:
        fcntl.flock(fd, mode if blocking else mode | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    except BaseException:
        os.close(fd)
        raise
    return fd


@contextlib.contextmanager
def _lock(directory: Path, *, blocking: bool, shared: bool = False) -> Iterator[bool]:
    """Hold the build lock of ``directory`` (yields False if not blocking and it is taken)."""
    fd = _take_lock(directory, blocking=blocking, shared=shared)
    try:
        yield fd is not None
    finally:
        if fd is not None:
            os.close(fd)


def _locked(directory: Path) -> bool:
    """True while a process holds ``directory``'s build lock (a build runs)."""
    if sys.platform == "win32" or not (directory / LOCK_FILE).exists():
        return False
    with _lock(directory, blocking=False, shared=True) as got:
        return not got


def _expected_s(directory: Path) -> float | None:
    last = _read_json(directory.parent / LAST_BUILD_FILE)
    try:
        return None if last is None else float(last["seconds"])
    except (KeyError, TypeError, ValueError):
        return None


def build_state(directory: Path | None = None) -> BuildState:
    """The state of the build in ``directory`` (default: this process's cache directory)."""
    d = _state_dir(directory)
    if not COMPILED:
        return BuildState("ready", parts_ready=PARTS)
    raw = _read_json(d / STATE_FILE)
    if raw is None:
        busy = _locked(d)
        return BuildState("compiling" if busy else "missing", expected_s=_expected_s(d))
    name = str(raw.get("state", "missing"))
    state: State = "missing"
    for known in ("compiling", "ready", "failed", "interrupted"):
        if name == known:
            state = known
    started = raw.get("started_at")
    elapsed = float(raw.get("elapsed_s", 0.0))
    if state == "compiling":
        if not _locked(d):
            state = "interrupted"
        elif isinstance(started, (int, float)):
            elapsed = max(elapsed, time.time() - float(started))
    return BuildState(
        state=state,
        kernels_done=int(raw.get("kernels_done", 0)),
        kernels_total=int(raw.get("kernels_total", 0)),
        parts_ready=tuple(str(p) for p in raw.get("parts_ready", ())),
        elapsed_s=elapsed,
        expected_s=raw.get("expected_s"),
        kernel=raw.get("kernel"),
        pid=raw.get("pid"),
        error=raw.get("error"),
        started_at=started if isinstance(started, (int, float)) else None,
    )


# --------------------------------------------------------------------- in the background

_STARTED: list[subprocess.Popen[bytes]] = []
"""The builders this process started that may still run."""
_STARTED_LOCK = threading.Lock()


def start_background_build(
    *,
    niceness: int = 0,
    exit_with_parent: bool = False,
    cache_root: Path | None = None,
) -> subprocess.Popen[bytes] | None:
    """Start the builder in a new process unless the cache is built or a build runs.

    This process takes the build lock and hands it to the new one, so that two processes
    never start two builds. The build writes its output to ``build.log`` in the cache
    directory and runs at ``niceness``. It goes on after this process ends (in a session of
    its own), unless ``exit_with_parent`` (a service that builds for its workers).
    ``cache_root``: the root of the cache (``PROGVALVE_CACHE_DIR``; default this process's).
    Returns the process, or None when there is nothing to start.
    """
    if not COMPILED:
        return None
    root = active_cache_dir().parent if cache_root is None else cache_root
    d = root / active_cache_dir().name
    if build_state(d).state in ("ready", "compiling", "failed"):
        return None
    fd = _take_lock(d, blocking=False)
    if fd is None:  # a build has just started
        return None
    try:
        if (_read_json(d / STATE_FILE) or {}).get("state") == "ready":
            return None
        cmd = [sys.executable, *BUILD_COMMAND, "--niceness", str(niceness)]
        cmd += ["--lock-fd", str(fd)]
        if exit_with_parent:
            cmd.append("--exit-with-parent")
        env = {**os.environ, "PROGVALVE_CACHE_DIR": str(root)}
        with (d / LOG_FILE).open("ab") as log:
            proc = subprocess.Popen(
                cmd,
                env=env,
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=not exit_with_parent,
                pass_fds=(fd,),
            )
        with _STARTED_LOCK:  # kept until it ends, to be reaped then
            _STARTED[:] = [p for p in _STARTED if p.poll() is None]
            _STARTED.append(proc)
        return proc
    finally:
        os.close(fd)  # the new process holds the lock now (or nobody does)


def wait_for_build(*, runs_only: bool = False, niceness: int = 0) -> BuildState:
    """Start the build if none runs (:func:`start_background_build`) and wait for its end
    (``runs_only``: until runs are compiled); returns the state then (``ready``, or ``failed``
    with the reason). A build whose process died is started again, once."""
    d = active_cache_dir()
    started = 0
    while True:
        st = build_state(d)
        if st.state in ("ready", "failed") or not COMPILED or (runs_only and st.ready_for_runs):
            return st
        if st.state in ("missing", "interrupted"):
            if started > 1:
                return st
            start_background_build(niceness=niceness)
            started += 1
        if runs_only:
            time.sleep(POLL_S)
            continue
        fd = _take_lock(d, blocking=True, shared=True)  # until the builder lets it go
        if fd is not None:
            os.close(fd)


_BUILDING = threading.local()


@contextlib.contextmanager
def building() -> Iterator[None]:
    """While this thread builds the engine: its runs use the compiled kernels, compiling
    them (the builder, :mod:`progvalve.builder`)."""
    _BUILDING.on = True
    try:
        yield
    finally:
        _BUILDING.on = False


def _building_here() -> bool:
    return bool(getattr(_BUILDING, "on", False))


def _policy() -> Policy:
    return "wait" if os.environ.get(COLD_START_ENV, "").strip().lower() == "wait" else "background"


# ------------------------------------------------------------------------------- stepping

_READY_FOR_RUNS: set[str] = set()
"""Cache directories whose runs part this process has seen built."""


def ready_for_runs() -> bool:
    """True once this process's cache holds the compiled run loop (or nothing compiles)."""
    if not COMPILED:
        return True
    key = str(active_cache_dir())
    if key in _READY_FOR_RUNS:
        return True
    if build_state().ready_for_runs:
        _READY_FOR_RUNS.add(key)
        return True
    return False


StepFn = Callable[..., tuple[int, int, int]]


class RunSteps:
    """Steps a run as its kernel ``(consts, state, k_begin, k_end) -> (code, k, column)``,
    uncompiled (the twin) until ``ready()``, compiled from then on.

    ``paused`` is the kernel's code for "the samples asked for are done". The state is carried
    from call to call, so where the engines change does not change the result.
    """

    def __init__(
        self,
        compiled: StepFn,
        twin: StepFn,
        ready: Callable[[], bool],
        paused: int,
        chunk: int = TWIN_CHUNK_SAMPLES,
    ) -> None:
        self._compiled = compiled
        self._twin = twin
        self._ready = ready
        self._paused = paused
        self._chunk = chunk
        self.switched = False
        self.twin_samples = 0
        """Samples stepped uncompiled."""
        self.compiled_calls = 0

    def __call__(self, consts: Any, state: Any, k_begin: int, k_end: int) -> tuple[int, int, int]:
        k = k_begin
        while not self.switched:
            if self._ready():
                self.switched = True
                break
            k_stop = min(k + self._chunk, k_end)
            code, k_out, column = self._twin(consts, state, k, k_stop)
            self.twin_samples += max(0, int(k_out) - k)
            if code != self._paused or k_stop >= k_end:
                return code, k_out, column
            k = k_stop
        self.compiled_calls += 1
        return self._compiled(consts, state, k, k_end)

    @property
    def compiled(self) -> bool:
        """The compiled engine runs (or has run) the run's last samples."""
        return self.switched

    @property
    def engine(self) -> str:
        """``python`` (uncompiled throughout), ``compiled``, or ``python, then compiled``."""
        if not self.switched:
            return "python"
        return "python, then compiled" if self.twin_samples else "compiled"


def run_steps(kernel: StepFn, paused: int) -> StepFn | RunSteps:
    """What steps a run on the compiled engine: the kernel itself once the engine is built
    (or in the builder); else, by ``PROGVALVE_COLD_START``, the kernel after the build
    (``wait``), or a :class:`RunSteps` that runs the twin while the engine builds in the
    background (``background``, the default). A failed build is not tried again in the
    background: the kernel compiles in this process, and says why if it cannot."""
    if not COMPILED or _building_here() or ready_for_runs():
        return kernel
    st = build_state()
    if st.state == "failed":
        return kernel
    if _policy() == "wait":
        wait_for_build()
        return kernel
    if st.state != "compiling":
        try:
            start_background_build()
        except OSError:  # cannot start a process: compile here
            return kernel
    return RunSteps(kernel, python_version(kernel), ready_for_runs, paused)
