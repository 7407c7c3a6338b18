"""The scene controller: which run the 3D scene shows, its replay clock and its ticker thread.

One :class:`SceneController` per service process owns a :class:`viser.ViserServer` bound to
127.0.0.1 (the browser reaches it through the same-origin proxy at ``/viser``), the boom
nodes and the GUI panel. A daemon ticker thread at :data:`TICK_HZ` is the only writer of the
scene nodes: it advances the replay clock, or, while a run is running, appends the job
runner's latest live row and shows it; when that run ends it swaps in the stored series.

Everything else (HTTP routes on FastAPI's threads, GUI callbacks on viser's pool) only changes
state under ``self._lock`` and marks the frame dirty. New runs started from the GUI go through
:func:`server.services.create_run`, the same service call as ``POST /api/runs``.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Any

import viser

from progvalve import BoomParams
from server import services
from server.exceptions import ConflictError, NotFoundError
from server.jobs import JobRunner
from server.storage import Repository, RunRecord
from server.viser_scene.nodes import BoomNodes
from server.viser_scene.panel import PLOT_POINTS, ScenePanel, set_value
from server.viser_scene.timeline import SCENE_FIELDS, SPEEDS, Playback, Timeline
from server.worker import load_series, series_names

log = logging.getLogger("progvalve.server.scene")

TICK_HZ = 30.0
"""Frame rate of the ticker (pose updates per second)."""
TEXT_HZ = 8.0
"""Rate of the text readouts and labels."""
PLOT_HZ = 4.0
"""Rate of the GUI plots while a run is followed live."""
STATUS_CHECK_S = 0.25
"""While following, how often the stored status is read when no live row is there."""
MAX_SPEED = 16.0


def _label(run: RunRecord) -> str:
    controller = str(run.config.get("controller", "?")).upper()
    payload = float(run.config.get("payload_kg", 0.0))
    return f"{controller} · {payload:g} kg · {run.status}"


class SceneController:
    """State and rendering of the shared 3D scene (thread-safe public methods)."""

    def __init__(
        self,
        server: viser.ViserServer,
        repo: Repository,
        runner: JobRunner,
        params: BoomParams | None = None,
        *,
        allow_runs: bool = True,
        limits: services.RunLimits | None = None,
    ) -> None:
        self._server = server
        self._allow_runs = allow_runs
        self._limits = limits
        """The API's run limits (duration, queue length), applied to runs the GUI starts."""
        self._repo = repo
        self._runner = runner
        self._lock = threading.RLock()
        self._timeline = Timeline()
        self._clock = Playback()
        self._run_id: str | None = None
        self._label = ""
        self._status: str | None = None
        self._payload_kg = 0.0
        self._following = False
        self._progress = 0.0
        self._dirty = True
        self._plots_dirty = False
        self._last_status_check = 0.0
        self._frames = 0
        self._nodes = BoomNodes(server, params or BoomParams())
        self._panel = ScenePanel(server, self, allow_runs=allow_runs)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="progvalve-scene", daemon=True)
        self._thread.start()

    @classmethod
    def start(
        cls,
        repo: Repository,
        runner: JobRunner,
        *,
        port: int = 0,
        allow_runs: bool = True,
        limits: services.RunLimits | None = None,
    ) -> SceneController:
        """Start a viser server on 127.0.0.1 (``port`` 0 = a free port) and build the scene.

        ``allow_runs`` False turns off the GUI's "Start run" (for a server with an API token:
        the scene's websocket carries none).
        """
        server = viser.ViserServer(host="127.0.0.1", port=port, label="progvalve", verbose=False)
        try:
            scene = cls(server, repo, runner, allow_runs=allow_runs, limits=limits)
            scene._panel.set_run_options(scene.recent_runs())
        except BaseException:
            server.stop()
            raise
        return scene

    @property
    def port(self) -> int:
        """The local port of the viser server (HTTP and websocket)."""
        return self._server.get_port()

    def stop(self) -> None:
        """Stop the ticker, then the viser server (its port is free at once)."""
        self._stop.set()
        self._thread.join(timeout=5.0)
        self._server.stop()

    # ---------------------------------------------------------------- public API

    def load_run(self, run_id: str, *, play: bool = True) -> dict[str, Any]:
        """Show a run: replay a finished one (from t = 0), follow a queued or running one.

        Raises NotFoundError for an unknown run and ConflictError for a finished run that
        stored no series.
        """
        run = self._repo.get_run(run_id)
        timeline = Timeline()
        if run.finished:
            timeline = self._stored_timeline(run)
        with self._lock:
            self._run_id = run.id
            self._label = _label(run)
            self._status = run.status
            self._payload_kg = float(run.config.get("payload_kg", 0.0))
            self._timeline = timeline
            self._following = not run.finished
            self._progress = run.progress
            self._clock = Playback(
                t_s=0.0,
                playing=play and run.finished,
                speed=self._clock.speed,
                loop=self._clock.loop,
                duration_s=timeline.duration_s,
            )
            self._dirty = True
            self._plots_dirty = True
            title = self._title()
        self._panel.set_title(title)
        return self.state()

    def set_playback(
        self,
        *,
        playing: bool | None = None,
        speed: float | None = None,
        t_s: float | None = None,
        loop: bool | None = None,
    ) -> dict[str, Any]:
        """Play, pause, seek or change speed (multiples of real time) of the replay."""
        if speed is not None and not (0.0 < speed <= MAX_SPEED):
            raise ValueError(f"speed must be in (0, {MAX_SPEED:g}], got {speed!r}")
        if t_s is not None and not math.isfinite(t_s):
            raise ValueError(f"t_s must be finite, got {t_s!r}")
        with self._lock:
            clock = self._clock
            if speed is not None:
                clock.speed = speed
            if loop is not None:
                clock.loop = loop
            if t_s is not None:
                clock.seek(t_s)
                self._dirty = True
            if playing is not None and not self._following:
                if playing and clock.t_s >= clock.duration_s:
                    clock.t_s = 0.0  # play again from the start
                clock.playing = playing and clock.duration_s > 0.0
                self._dirty = True
        if speed is not None and speed in SPEEDS:
            set_value(self._panel.speed, f"{speed:g}×")
        if loop is not None:
            set_value(self._panel.loop, loop)
        return self.state()

    def start_run(self, config: dict[str, Any]) -> str:
        """Validate, store and queue a run (as ``POST /api/runs`` does), then follow it."""
        if not self._allow_runs:
            raise PermissionError(
                "this server requires an API token: start runs from the dashboard"
            )
        rec = services.create_run(self._repo, self._runner, config, limits=self._limits)
        self.load_run(rec.id)
        self._panel.set_run_options(self.recent_runs())
        return rec.id

    def recent_runs(self, limit: int = 30) -> list[tuple[str, str]]:
        """(id, label) of the newest runs, for the run picker."""
        return [(r.id, _label(r)) for r in self._repo.list_runs(limit=limit)]

    def state(self) -> dict[str, Any]:
        """What the scene shows now (run, clock, and the handle state sent to browsers)."""
        with self._lock:
            clock = self._clock
            out: dict[str, Any] = {
                "enabled": True,
                "port": self.port,
                "run_id": self._run_id,
                "label": self._label,
                "status": self._status,
                "following": self._following,
                "progress": self._progress,
                "playing": clock.playing,
                "speed": clock.speed,
                "loop": clock.loop,
                "t_s": clock.t_s,
                "duration_s": clock.duration_s,
                "samples": len(self._timeline),
                "payload_kg": self._payload_kg,
                "frames": self._frames,
            }
        out["clients"] = len(self._server.get_clients())
        out["nodes"] = self._nodes.state()
        return out

    # ---------------------------------------------------------------- internals

    def _title(self) -> str:
        if self._run_id is None:
            return "**(no run loaded)**"
        live = " — following live" if self._following else ""
        return f"**{self._run_id}** · {self._label}{live}"

    def _stored_timeline(self, run: RunRecord) -> Timeline:
        blob = self._repo.get_series(run.id)
        if blob is None:
            raise ConflictError(f"run {run.id!r} ({run.status}) stored no series to replay")
        names = [n for n in SCENE_FIELDS if n in set(series_names(blob.data))]
        return Timeline.from_series(load_series(blob.data, names))

    def _loop(self) -> None:
        period = 1.0 / TICK_HZ
        last_text = last_plot = 0.0
        failures = 0
        while not self._stop.wait(period):
            now = time.monotonic()
            try:
                text = now - last_text >= 1.0 / TEXT_HZ
                plot_due = now - last_plot >= 1.0 / PLOT_HZ
                if self._tick(now, text=text, plot_due=plot_due):
                    last_plot = now
                if text:
                    last_text = now
                failures = 0
            except Exception:  # keep the scene alive; say why, but not 30 times a second
                failures += 1
                if failures in (1, 100) or failures % 1000 == 0:
                    log.exception("scene frame failed (%d in a row)", failures)

    def _tick(self, now: float, *, text: bool, plot_due: bool) -> bool:
        """One frame; returns True if the plots were pushed."""
        with self._lock:
            if self._following:
                self._follow(now)
            elif self._clock.tick(now):
                self._dirty = True
            pose = self._dirty
            values: dict[str, float] | None = None
            if pose or text:
                values = self._timeline.sample(self._clock.t_s)
                self._dirty = False
            plots = None
            if self._plots_dirty and plot_due:
                plots = self._timeline.thinned(PLOT_POINTS)
                self._plots_dirty = False
            t_s, duration_s, payload_kg = self._clock.t_s, self._clock.duration_s, self._payload_kg
            title = self._title() if text else None
            self._frames += pose
        if values is not None:
            if pose:
                if values:
                    self._nodes.show(values, payload_kg=payload_kg)
                else:
                    self._nodes.set_payload(payload_kg)
                self._panel.set_time(t_s, duration_s)
            if text:
                self._nodes.show_labels(values)
                self._panel.set_readout(values)
        if title is not None:
            self._panel.set_title(title)
        if plots is not None:
            self._panel.set_plots(plots)
        return plots is not None

    def _follow(self, now: float) -> None:
        """Append the running run's latest row; swap in its stored series once it ends."""
        assert self._run_id is not None
        live = self._runner.live(self._run_id)
        if live is not None:
            self._progress = live.fraction
            self._status = "running"
            if self._timeline.append(live.row):
                self._clock.duration_s = self._timeline.duration_s
                self._clock.t_s = self._timeline.duration_s
                self._dirty = True
                self._plots_dirty = True
            return
        if now - self._last_status_check < STATUS_CHECK_S:
            return
        self._last_status_check = now
        try:
            run = self._repo.get_run(self._run_id)
        except NotFoundError:  # deleted while followed
            self._following = False
            self._status = "deleted"
            return
        self._status = run.status
        self._label = _label(run)
        if not run.finished:
            return
        self._following = False
        try:
            timeline = self._stored_timeline(run)
        except ConflictError:
            return  # nothing stored: keep the live rows
        self._timeline = timeline
        self._progress = run.progress
        self._clock.duration_s = timeline.duration_s
        self._clock.t_s = timeline.duration_s
        self._clock.playing = False
        self._dirty = True
        self._plots_dirty = True
