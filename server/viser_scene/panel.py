"""One browser tab's viser GUI panel: playback, a picker of runs and measured logs, and plots
of θ̂ and z1.

Built on the tab's own ``client.gui`` when it connects, so that its controls move only its
own scene. Runs are started from the dashboard's Run setup, not here. The callbacks run on
viser's thread pool and only call :class:`SceneActions` methods, which take the scene's lock;
values set from Python (the ticker moving the time slider) also fire ``on_update`` with
``event.client`` None, and those are ignored.

What a client sends is checked here, not trusted: a dropdown value counts only if it is one
of the options this panel offered (a crafted websocket message can carry any string), a
client of a read-only tab changes nothing, and no text from outside reaches a markdown
element except through :func:`progvalve_server.viser_scene.text.plain`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, Protocol

import numpy as np
import viser
import viser.uplot

from progvalve.units import M3_S_PER_LPM
from progvalve_server.viser_scene.text import plain
from progvalve_server.viser_scene.timeline import SPEEDS

NO_RUN = "(no run loaded)"
PLOT_POINTS = 600
"""Samples pushed to each GUI plot."""
PANEL_WIDTH_PX = 280
NARROW_CANVAS_PX = 320
"""Below this width of the 3D canvas (what is left beside the docked panel) the panel starts
minimized, leaving the whole width to the boom. The dashboard lays its 3D view out at least
640 px wide, which leaves 360 px beside the panel: there the panel starts expanded, its
playback controls in view."""
READ_ONLY_NOTE = (
    "This server requires an API token and this view has none: it shows the scene but "
    "does not control it. Enter the token in the dashboard and reload the 3D view."
)
NOT_LISTED = "**Refused:** that is not one of the listed runs or logs."


def set_value(handle: viser.GuiInputHandle[Any], value: Any) -> None:
    """Assign a GUI input's value (sent to this tab's browser).

    viser's ``value`` property has a wider setter than getter, which mypy cannot express yet.
    """
    handle.value = value  # type: ignore[misc]


class SceneActions(Protocol):
    """What the panel asks of its tab's scene."""

    @property
    def control(self) -> bool: ...
    @property
    def client_id(self) -> int | None: ...
    def load_run(self, run_id: str, *, play: bool = True) -> dict[str, Any]: ...
    def load_measurement(self, measurement_id: str, *, play: bool = True) -> dict[str, Any]: ...
    def set_playback(
        self,
        *,
        playing: bool | None = None,
        speed: float | None = None,
        t_s: float | None = None,
        loop: bool | None = None,
    ) -> dict[str, Any]: ...
    def recent_sources(self) -> Sequence[tuple[str, str, str]]: ...


def speed_label(s: float) -> str:
    return f"{s:g}×"


SPEED_OF_LABEL = {speed_label(s): s for s in SPEEDS}


class ScenePanel:
    """GUI handles of one tab; updated by the ticker thread."""

    def __init__(self, gui: viser.GuiApi, actions: SceneActions) -> None:
        self._actions = actions
        self._source_of_option: dict[str, tuple[str, str]] = {}
        """The picker's options as this panel sent them, and the (kind, id) each one names."""
        gui.configure_theme(
            show_share_button=False,  # the share tunnel would leave this machine
            control_width="medium",
            brand_color=(33, 102, 172),
        )
        self._gui = gui
        gui.main_panel.dock_right()  # beside the 3D view, never over it
        gui.main_panel.set_width(PANEL_WIDTH_PX)
        self._minimized = False
        self.title = gui.add_markdown(f"**{plain(NO_RUN)}**")
        self.note = gui.add_markdown("" if actions.control else plain(READ_ONLY_NOTE))
        with gui.add_folder("Playback"):
            self.time = gui.add_slider("time (s)", min=0.0, max=1.0, step=0.01, initial_value=0.0)
            self.play = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
            self.pause = gui.add_button("Pause", icon=viser.Icon.PLAYER_PAUSE)
            self.speed = gui.add_dropdown(
                "speed", list(SPEED_OF_LABEL), initial_value=speed_label(1.0)
            )
            self.loop = gui.add_checkbox("loop", initial_value=False)
            self.readout = gui.add_markdown("")
        with gui.add_folder("Load a run or log", expand_by_default=False):
            self.run_pick = gui.add_dropdown("run", [NO_RUN], initial_value=NO_RUN)
            self.refresh = gui.add_button("Refresh list", icon=viser.Icon.REFRESH)
            self.load = gui.add_button("Load", icon=viser.Icon.PLAYER_PLAY)
            self.message = gui.add_markdown("")
        with gui.add_folder("Estimates", expand_by_default=False):
            self.theta12 = gui.add_uplot(
                data=(np.zeros(2), np.full(2, np.nan), np.full(2, np.nan)),
                series=(
                    viser.uplot.Series(label="t (s)"),
                    viser.uplot.Series(label="θ̂1", stroke="#1f77b4", width=2),
                    viser.uplot.Series(label="θ̂2 (rad/s²)", stroke="#ff7f0e", width=2),
                ),
                scales={"x": viser.uplot.Scale(time=False, auto=True)},
                title="θ̂1 (payload), θ̂2 (disturbance)",
                aspect=1.6,
            )
            self.theta34 = gui.add_uplot(
                data=(np.zeros(2), np.full(2, np.nan), np.full(2, np.nan), np.full(2, np.nan)),
                series=(
                    viser.uplot.Series(label="t (s)"),
                    viser.uplot.Series(label="θ̂3 (L/min)", stroke="#2ca02c", width=2),
                    viser.uplot.Series(label="θ̂4 (L/min)", stroke="#d62728", width=2),
                    viser.uplot.Series(label="θ̂Q (L/min)", stroke="#9467bd", width=1),
                ),
                scales={"x": viser.uplot.Scale(time=False, auto=True)},
                title="flow-map errors θ̂3, θ̂4, θ̂Q",
                aspect=1.6,
            )
            self.z1 = gui.add_uplot(
                data=(np.zeros(2), np.full(2, np.nan)),
                series=(
                    viser.uplot.Series(label="t (s)"),
                    viser.uplot.Series(label="z1 (mrad)", stroke="#111111", width=2),
                ),
                scales={"x": viser.uplot.Scale(time=False, auto=True)},
                title="tracking error z1 = q − q_d",
                aspect=1.6,
            )
        self.set_control(actions.control)
        self._wire()

    # ------------------------------------------------------------------ callbacks

    def _wire(self) -> None:
        a = self._actions

        def person(event: viser.GuiEvent[Any]) -> bool:
            """A person changed it (not the ticker), in the tab's current client (not one it
            replaced), and the tab may control its scene."""
            return event.client is not None and event.client_id == a.client_id and a.control

        @self.time.on_update
        def _(event: viser.GuiEvent[Any]) -> None:
            if person(event):
                t = float(self.time.value)
                if math.isfinite(t):
                    a.set_playback(t_s=t, playing=False)

        @self.play.on_click
        def _(event: viser.GuiEvent[Any]) -> None:
            if person(event):
                a.set_playback(playing=True)

        @self.pause.on_click
        def _(event: viser.GuiEvent[Any]) -> None:
            if person(event):
                a.set_playback(playing=False)

        @self.speed.on_update
        def _(event: viser.GuiEvent[Any]) -> None:
            speed = SPEED_OF_LABEL.get(self.speed.value)
            if speed is None or not person(event):  # not an offered option, or not allowed
                return
            a.set_playback(speed=speed)

        @self.loop.on_update
        def _(event: viser.GuiEvent[Any]) -> None:
            if person(event):
                a.set_playback(loop=bool(self.loop.value))

        @self.refresh.on_click
        def _(event: viser.GuiEvent[Any]) -> None:
            if event.client is not None:
                self.set_options(a.recent_sources())

        @self.load.on_click
        def _(event: viser.GuiEvent[Any]) -> None:
            if not person(event):
                return
            source = self._source_of_option.get(self.run_pick.value)
            if source is None:  # a value this panel never offered
                self.message.content = NOT_LISTED
                return
            kind, source_id = source
            try:
                if kind == "measurement":
                    a.load_measurement(source_id)
                else:
                    a.load_run(source_id)
            except Exception as exc:  # shown to the user, not raised into viser's pool
                self.message.content = f"**Could not load {plain(source_id)}:** {plain(exc)}"
                return
            self.message.content = ""

    # ------------------------------------------------------------------ updates

    def set_control(self, control: bool) -> None:
        """Enable the controls, or show them disabled with the reason (read-only view)."""
        for handle in (self.time, self.play, self.pause, self.speed, self.loop, self.load):
            handle.disabled = not control
        self.note.content = "" if control else plain(READ_ONLY_NOTE)

    @property
    def minimized(self) -> bool:
        """Whether this panel minimized itself for a narrow canvas."""
        return self._minimized

    def fit_canvas(self, width_px: int) -> None:
        """Minimize the panel on a narrow canvas (once; the user can open it again)."""
        if width_px < NARROW_CANVAS_PX and not self._minimized:
            self._minimized = True
            self._gui.main_panel.minimize()

    def set_options(self, sources: Sequence[tuple[str, str, str]]) -> None:
        """Offer these (kind, id, label) runs and logs; an option's text is only ever shown
        as text."""
        source_of_option: dict[str, tuple[str, str]] = {}
        for kind, sid, label in sources:
            source_of_option[f"{sid} · {label}"] = (kind, sid)
        self._source_of_option = source_of_option
        options = list(source_of_option) or [NO_RUN]
        self.run_pick.options = options
        if self.run_pick.value not in source_of_option:
            set_value(self.run_pick, options[0])

    def set_title(self, run_id: str | None, label: str, *, following: bool) -> None:
        if run_id is None:
            text = f"**{plain(NO_RUN)}**"
        else:
            live = " — following live" if following else ""
            text = f"**{plain(run_id)}** · {plain(label)}{live}"
        if self.title.content != text:  # every assignment is a message to the browser
            self.title.content = text

    def set_time(self, t_s: float, duration_s: float, *, start_s: float = 0.0) -> None:
        lo = math.floor(start_s * 100.0) / 100.0  # on the slider's 0.01 s steps
        hi = max(duration_s, lo + 0.01)
        if self.time.min != lo:
            self.time.min = lo
        if self.time.max != hi:
            self.time.max = hi
        set_value(self.time, round(min(max(t_s, lo), hi), 2))

    def set_playback_controls(
        self, *, speed: float | None = None, loop: bool | None = None
    ) -> None:
        """Show a speed or loop setting changed elsewhere (None: leave that control alone)."""
        if speed is not None:
            label = speed_label(speed)
            if label in SPEED_OF_LABEL and self.speed.value != label:
                set_value(self.speed, label)
        if loop is not None and self.loop.value != loop:
            set_value(self.loop, loop)

    def set_readout(self, v: Mapping[str, float]) -> None:
        text = readout_text(v)
        if self.readout.content != text:
            self.readout.content = text

    def set_plots(self, cols: Mapping[str, np.ndarray]) -> None:
        t = cols["t_s"]
        if len(t) < 2:
            return
        lpm = 1.0 / M3_S_PER_LPM
        self.theta12.data = (t, cols["theta1_hat"], cols["theta2_hat"])
        self.theta34.data = (
            t,
            cols["theta3_hat"] * lpm,
            cols["theta4_hat"] * lpm,
            cols["thetaq_hat"] * lpm,
        )
        self.z1.data = (t, cols["z1"] * 1e3)


MODE_NAMES = ("HOLD", "SE", "HSRE", "SR", "LSRR")


def readout_text(v: Mapping[str, float]) -> str:
    """The numbers at the shown time (built from numbers only, so no escaping is needed).

    A value the shown series lack (a measured log has no q_d, no e, perhaps no mode) is left
    out rather than shown as NaN.
    """
    if not v:
        return ""

    def ok(name: str) -> bool:
        return math.isfinite(v.get(name, math.nan))

    mode = v.get("mode", math.nan)
    head = f"t = {v.get('t_s', 0.0):.2f} s"
    if math.isfinite(mode):
        head += f" · mode **{MODE_NAMES[int(mode)] if 0 <= mode < 5 else '?'}**"
    angle = f"q = {math.degrees(v.get('q_rad', math.nan)):.2f}°"
    if ok("qd_rad"):
        angle += f" (q_d {math.degrees(v['qd_rad']):.2f}°)"
    if ok("e_rad"):
        angle += f", e = {1e3 * v['e_rad']:.3f} mrad"
    pressures = ", ".join(
        f"{label} = {v[name] / 1e5:.1f} bar"
        for label, name in (("P1", "p1_pa"), ("P2", "p2_pa"))
        if ok(name)
    )
    us = " / ".join(f"{v[f'u{i}_pct']:.0f}" if ok(f"u{i}_pct") else "–" for i in range(1, 6))
    return "  \n".join(line for line in (head, angle, pressures, f"u1…u5 = {us} %") if line)
