"""One browser tab's scene: its run or measured log, its replay clock, and the viser handles
that show them.

A :class:`TabScene` is keyed by the tab id in the dashboard's iframe URL
(``/viser/tab/<id>/``); the dashboard's REST calls name the same id, so they drive this tab
and no other. The state (run, timeline, clock) outlives a reconnect of the tab's viser
client; the handles (:class:`~progvalve_server.viser_scene.nodes.BoomNodes` on ``client.scene``,
:class:`~progvalve_server.viser_scene.panel.ScenePanel` on ``client.gui``) are built when the client
connects and dropped when it disconnects. The scene's ticker thread calls :meth:`tick`; every
other caller only changes state under the tab's lock and marks the frame dirty.

A run and a measured log reach the scene through the same path: each is turned into a
:class:`_Source` (its id, label and :class:`~progvalve_server.viser_scene.timeline.Timeline`) that
:meth:`TabScene._show` puts on screen. A log has fewer series than a run (no reference, no
estimates, perhaps no mode); the timeline holds NaN for those and the nodes and the readout
leave them out.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Any, Literal

import viser

from progvalve import BoomParams
from progvalve_server.exceptions import ConflictError, NotFoundError
from progvalve_server.jobs import JobRunner
from progvalve_server.measurement_store import MeasurementRecord
from progvalve_server.storage import Repository, RunRecord
from progvalve_server.viser_scene import geometry as g
from progvalve_server.viser_scene.nodes import BoomNodes
from progvalve_server.viser_scene.panel import PLOT_POINTS, ScenePanel
from progvalve_server.viser_scene.timeline import SCENE_FIELDS, Playback, Timeline
from progvalve_server.worker import load_series, series_names

STATUS_CHECK_S = 0.25
"""While following, how often the stored status is read when no live row is there."""
MAX_SPEED = 16.0
RECENT_RUNS = 30
"""Runs offered in the panel's picker."""
RECENT_LOGS = 30
"""Measured logs offered in the panel's picker."""

SourceKind = Literal["run", "measurement"]


def run_label(run: RunRecord) -> str:
    """What a run is called in the scene: its name if it has one, controller, payload, status.

    Shown only through :func:`progvalve_server.viser_scene.text.plain` or as a dropdown option.
    """
    name = getattr(run, "name", None)
    controller = run.run_config.controller.upper()
    payload = run.run_config.payload_kg
    parts = [str(name)] if name else []
    parts += [controller, f"{payload:g} kg", run.status]
    return " · ".join(parts)


def measurement_label(rec: MeasurementRecord) -> str:
    """What a measured log is called in the scene: its name, "measured log", its length.

    Shown only through :func:`progvalve_server.viser_scene.text.plain` or as a dropdown option.
    """
    duration_s = float(rec.meta.get("duration_s", 0.0))
    return f"{rec.name} · measured log · {duration_s:.4g} s"


@dataclass(frozen=True)
class _Source:
    """What a tab is told to show: a run or a measured log, with its series."""

    kind: SourceKind
    id: str
    label: str
    status: str | None
    payload_kg: float
    timeline: Timeline
    following: bool
    progress: float


@dataclass
class _View:
    """The handles of the tab's connected viser client."""

    client: viser.ClientHandle
    nodes: BoomNodes
    panel: ScenePanel
    canvas_px: tuple[int, int] | None = None


class TabScene:
    """State and rendering of one tab's scene (thread-safe public methods)."""

    def __init__(
        self,
        tab_id: str,
        repo: Repository,
        runner: JobRunner,
        params: BoomParams,
        *,
        control: bool,
    ) -> None:
        self.tab_id = tab_id
        self._repo = repo
        self._runner = runner
        self._params = params
        self._extent = g.scene_extent(params)
        self._lock = threading.RLock()
        self._control = control
        self._timeline = Timeline()
        self._clock = Playback()
        self._kind: SourceKind = "run"
        self._run_id: str | None = None
        """The id of the run or measured log shown (``_kind`` says which)."""
        self._label = ""
        self._status: str | None = None
        self._payload_kg = 0.0
        self._following = False
        self._progress = 0.0
        self._dirty = True
        self._plots_dirty = False
        self._last_status_check = 0.0
        self._frames = 0
        self._view: _View | None = None
        self._client_id: int | None = None
        """The viser client this tab belongs to, from the moment its handles start to be built."""
        self.last_seen_s = time.monotonic()
        """When a client was last attached or detached (idle tabs are dropped after a while)."""

    # ------------------------------------------------------------------ the viser client

    @property
    def control(self) -> bool:
        """Whether this tab's client may change its scene (False: a read-only view)."""
        return self._control

    @property
    def client_id(self) -> int | None:
        """The tab's current viser client (None while no client is attached)."""
        return self._client_id

    def set_control(self, control: bool) -> None:
        with self._lock:
            self._control = control
            view = self._view
        if view is not None:
            view.panel.set_control(control)

    def attach(self, client: viser.ClientHandle) -> None:
        """Build this tab's handles on ``client`` (a new connection of the tab's iframe).

        The client is the tab's own before its first element is built: viser handles the
        client's messages on its event loop while this runs on its thread pool, and a client
        acts on an element as soon as it has it, so a change sent while the rest is still being
        built counts (rather than being taken for a replaced client's).
        """
        with self._lock:
            self._client_id = client.client_id
        nodes = BoomNodes(client.scene, client.atomic, self._params)
        panel = ScenePanel(client.gui, self)
        panel.set_options(self.recent_sources())
        view = _View(client, nodes, panel)

        @client.camera.on_update
        def _(camera: viser.CameraHandle) -> None:
            self._frame_camera(view, camera.image_width, camera.image_height, camera.fov)

        with self._lock:
            if self._client_id != client.client_id:
                return  # it left, or the tab's iframe connected again, while this was built
            self._view = view
            self._dirty = True
            self._plots_dirty = True
            self.last_seen_s = time.monotonic()
        camera = client.camera
        self._frame_camera(view, camera.image_width, camera.image_height, camera.fov)

    def detach(self, client_id: int) -> bool:
        """Forget the handles of ``client_id`` (it disconnected); False if not this tab's."""
        with self._lock:
            if self._client_id != client_id:
                return False
            self._client_id = None
            self._view = None
            self.last_seen_s = time.monotonic()
            return True

    def _frame_camera(self, view: _View, width_px: int, height_px: int, fov_rad: float) -> None:
        """Frame the whole boom in the canvas the client reports (again when it resizes)."""
        if width_px <= 0 or height_px <= 0 or (width_px, height_px) == view.canvas_px:
            return
        view.canvas_px = (width_px, height_px)
        view.panel.fit_canvas(width_px)
        position, look_at = g.side_view(self._extent, fov_rad, width_px / height_px)
        camera = view.client.camera
        camera.position = position
        camera.look_at = look_at

    # ------------------------------------------------------------------ the run and clock

    def load_run(self, run_id: str, *, play: bool = True) -> dict[str, Any]:
        """Show a run: replay a finished one (from t = 0), follow a queued or running one.

        Raises NotFoundError for an unknown run and ConflictError for a finished run that
        stored no series.
        """
        run = self._repo.get_run(run_id)
        timeline = self._stored_timeline(run) if run.finished else Timeline()
        return self._show(
            _Source(
                kind="run",
                id=run.id,
                label=run_label(run),
                status=run.status,
                payload_kg=run.run_config.payload_kg,
                timeline=timeline,
                following=not run.finished,
                progress=run.progress,
            ),
            play=play,
        )

    def load_measurement(self, measurement_id: str, *, play: bool = True) -> dict[str, Any]:
        """Replay a stored measured log (from t = 0): the boom at its angle, the hoses at its
        pressures, the valves at its commands.

        Raises NotFoundError for an unknown log (or one deleted while it is read).
        """
        rec = self._repo.get_measurement(measurement_id)
        _, stored = self._repo.measurement_series_info(rec.id)
        names = [n for n in SCENE_FIELDS if n in set(stored)]
        with self._repo.open_measurement_series(rec.id) as f:
            if f is None:
                raise NotFoundError("series of measurement", rec.id)
            series = load_series(f.read(), names)
        return self._show(
            _Source(
                kind="measurement",
                id=rec.id,
                label=measurement_label(rec),
                status=None,
                payload_kg=0.0,  # a log does not say what the boom carried
                timeline=Timeline.from_series(series),
                following=False,
                progress=1.0,
            ),
            play=play,
        )

    def _show(self, src: _Source, *, play: bool) -> dict[str, Any]:
        """Put a run or a log on screen; a finished one starts at t = 0."""
        with self._lock:
            self._kind = src.kind
            self._run_id = src.id
            self._label = src.label
            self._status = src.status
            self._payload_kg = src.payload_kg
            self._timeline = src.timeline
            self._following = src.following
            self._progress = src.progress
            self._clock = Playback(
                t_s=src.timeline.start_s,
                playing=play and not src.following,
                speed=self._clock.speed,
                loop=self._clock.loop,
                duration_s=src.timeline.duration_s,
                start_s=src.timeline.start_s,
            )
            self._dirty = True
            self._plots_dirty = True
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
                    clock.t_s = clock.start_s  # play again from the start
                clock.playing = playing and clock.duration_s > clock.start_s
                self._dirty = True
            view = self._view
            speed_now, loop_now = clock.speed, clock.loop
        if view is not None and (speed is not None or loop is not None):
            # only the controls changed here: echoing the other one too would put back a value
            # its own client has just sent and whose callback has not run yet
            view.panel.set_playback_controls(
                speed=None if speed is None else speed_now, loop=None if loop is None else loop_now
            )
        return self.state()

    def recent_sources(self) -> list[tuple[SourceKind, str, str]]:
        """(kind, id, label) of the newest runs, then the newest measured logs, for the
        panel's picker."""
        runs = self._repo.list_runs(limit=RECENT_RUNS)
        logs = self._repo.list_measurements()[-RECENT_LOGS:][::-1]
        out: list[tuple[SourceKind, str, str]] = [("run", r.id, run_label(r)) for r in runs]
        out += [("measurement", m.id, measurement_label(m)) for m in logs]
        return out

    def state(self) -> dict[str, Any]:
        """What this tab shows now (run, clock, and the handle state sent to its browser)."""
        with self._lock:
            clock = self._clock
            view = self._view
            out: dict[str, Any] = {
                "tab_id": self.tab_id,
                "connected": view is not None,
                "control": self._control,
                "source": None if self._run_id is None else self._kind,
                "run_id": self._run_id if self._kind == "run" else None,
                "measurement_id": self._run_id if self._kind == "measurement" else None,
                "label": self._label,
                "status": self._status,
                "following": self._following,
                "progress": self._progress,
                "playing": clock.playing,
                "speed": clock.speed,
                "loop": clock.loop,
                "t_s": clock.t_s,
                "start_s": clock.start_s,
                "duration_s": clock.duration_s,
                "samples": len(self._timeline),
                "payload_kg": self._payload_kg,
                "frames": self._frames,
            }
        out["nodes"] = None if view is None else view.nodes.state()
        out["camera"] = None if view is None else _camera_state(view)
        return out

    # ------------------------------------------------------------------ internals

    def _stored_timeline(self, run: RunRecord) -> Timeline:
        blob = self._repo.get_series(run.id)
        if blob is None:
            raise ConflictError(f"run {run.id!r} ({run.status}) stored no series to replay")
        names = [n for n in SCENE_FIELDS if n in set(series_names(blob.data))]
        return Timeline.from_series(load_series(blob.data, names))

    def tick(self, now: float, *, text: bool, plot_due: bool) -> None:
        """One frame of the ticker thread."""
        with self._lock:
            if self._following:
                self._follow(now)
            elif self._clock.tick(now):
                self._dirty = True
            view = self._view
            if view is None:
                return
            pose = self._dirty
            values: dict[str, float] | None = None
            if pose or text:
                values = self._timeline.sample(self._clock.t_s)
                self._dirty = False
            plots = None
            if self._plots_dirty and plot_due:
                plots = self._timeline.thinned(PLOT_POINTS)
                self._plots_dirty = False
            t_s, start_s, duration_s = self._clock.t_s, self._clock.start_s, self._clock.duration_s
            payload_kg = self._payload_kg
            run_id, label, following = self._run_id, self._label, self._following
        if values is not None:
            if pose:
                if values:
                    view.nodes.show(values, payload_kg=payload_kg)
                else:
                    view.nodes.set_payload(payload_kg)
                view.panel.set_time(t_s, duration_s, start_s=start_s)
            if text:
                view.nodes.show_labels(values)
                view.panel.set_readout(values)
                view.panel.set_title(run_id, label, following=following)
        if plots is not None:
            view.panel.set_plots(plots)
        if pose:
            with self._lock:  # counted once drawn: a reader that sees it sees the new pose
                self._frames += 1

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
        self._label = run_label(run)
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


def _camera_state(view: _View) -> dict[str, Any] | None:
    """The camera this tab's client was told to use, and the canvas it reported."""
    if view.canvas_px is None:
        return None
    camera = view.client.camera
    return {
        "position": [float(c) for c in camera.position],
        "look_at": [float(c) for c in camera.look_at],
        "fov_rad": float(camera.fov),
        "canvas_px": list(view.canvas_px),
        "panel_minimized": view.panel.minimized,
    }
