"""The compiled engine's build, as the service sees it: started at once, watched, logged.

On a fresh install (or after an upgrade) the workers' kernel cache is empty. The service
starts the build of the compiled engine (:mod:`progvalve.warmup`) in a process of its own as
it starts, before any run is submitted, at the workers' niceness; the workers never compile
themselves, they run on the uncompiled engine meanwhile (the same results, more slowly) and
move to the compiled one as soon as it is built. :class:`EngineBuild` reads the build's
state from the cache directory about every :data:`POLL_S`, keeps the latest copy for the
health, the runs' status and their live events (so that a request reads memory only), and
logs its progress every :data:`LOG_EVERY_S` and when it changes. A build whose process dies
is started again (at most :data:`MAX_RESTARTS` times); the service stops its build when it
stops. With a Dask cluster the cluster's workers build their own engine, and there is
nothing to report.
"""

from __future__ import annotations

import logging
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

from progvalve.jit import active_cache_dir
from progvalve.warmup import BuildState, build_state, start_background_build

log = logging.getLogger("progvalve.server.engine")

POLL_S = 0.5
"""How often the build's state is read while it builds."""
LOG_EVERY_S = 10.0
"""How often the log says how far the build has got."""
MAX_RESTARTS = 2
"""How often a build whose process died is started again."""


class EngineBuild:
    """The build of the workers' compiled engine in ``cache_root``, started and watched."""

    def __init__(self, cache_root: Path | None, *, niceness: int = 0) -> None:
        self._root = cache_root
        self._niceness = niceness
        self._dir = None if cache_root is None else cache_root / active_cache_dir().name
        self._state: BuildState | None = None
        self._proc: subprocess.Popen[bytes] | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._restarts = 0
        self._lock = threading.Lock()

    @property
    def enabled(self) -> bool:
        """False when a Dask cluster does the work (nothing is built here)."""
        return self._dir is not None

    def start(self) -> None:
        """Read the state; start the build unless the cache is built; watch it while it builds."""
        if self._dir is None:
            return
        st = build_state(self._dir)
        self._set(st)
        if st.state == "ready":
            return
        if st.state != "compiling":
            self._launch()
            self._set(build_state(self._dir))
        self._thread = threading.Thread(target=self._watch, name="progvalve-engine", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop watching, and end the build this service started if it still runs."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        proc = self._proc
        if proc is not None and proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5.0)

    def state(self) -> BuildState | None:
        """The latest state read (None with a Dask cluster)."""
        with self._lock:
            return self._state

    def described(self) -> dict[str, Any] | None:
        """The latest state as a dict with its ``message`` (None with a Dask cluster)."""
        st = self.state()
        if st is None:
            return None
        out = {k: v for k, v in st.to_dict().items() if k not in ("pid", "started_at")}
        return {**out, "message": st.describe()}

    def pending(self) -> dict[str, Any] | None:
        """:meth:`described` while runs are not compiled yet (None once they are)."""
        st = self.state()
        if st is None or st.ready_for_runs:
            return None
        return self.described()

    def wait_ready(self, timeout_s: float | None = None) -> bool:
        """Block until the whole engine is built (True) or it failed, or the service stops."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while not self._stop.is_set():
            st = self.state()
            if st is None or st.state == "ready":
                return True
            if st.state == "failed":
                return False
            if deadline is not None and time.monotonic() > deadline:
                return False
            self._stop.wait(POLL_S)
        return False

    # ------------------------------------------------------------------------ internals

    def _set(self, st: BuildState) -> None:
        with self._lock:
            self._state = st

    def _launch(self) -> None:
        try:
            self._proc = start_background_build(
                niceness=self._niceness, exit_with_parent=True, cache_root=self._root
            )
        except OSError:
            log.exception("could not start the build of the compiled engine")
            return
        if self._proc is not None:
            log.info(
                "compiling the simulation engine in process %d (once per install and "
                "version; runs go on uncompiled meanwhile, with the same results): %s",
                self._proc.pid,
                self._dir,
            )

    def _watch(self) -> None:
        assert self._dir is not None
        t0 = time.monotonic()
        last_log = t0
        last: BuildState | None = None
        while not self._stop.wait(POLL_S):
            st = build_state(self._dir)
            self._set(st)
            now = time.monotonic()
            changed = last is None or (st.state, st.parts_ready, bool(st.kernels_total)) != (
                last.state,
                last.parts_ready,
                bool(last.kernels_total),
            )
            if st.state == "interrupted" and self._restarts < MAX_RESTARTS:
                self._restarts += 1
                log.warning(
                    "the build of the compiled engine stopped unfinished; starting it again"
                )
                self._launch()
                st = build_state(self._dir)
                self._set(st)
            if changed or now - last_log >= LOG_EVERY_S:
                last_log = now
                self._log(st)
            last = st
            if st.state in ("ready", "failed"):
                return

    def _log(self, st: BuildState) -> None:
        if st.state == "failed":
            log.error("compiling the simulation engine failed: %s", st.error)
        elif st.state == "ready":
            log.info(
                "the compiled engine is ready after %.0f s (%d kernels)",
                st.elapsed_s,
                st.kernels_total,
            )
        else:
            log.info("%s", st.describe())
