"""The viser GUI panel: playback, a run picker, a new-run form and live plots of θ̂ and z1.

The controls are shared by every browser tab (``server.gui``). Their callbacks run on viser's
thread pool and only call :class:`SceneActions` methods, which take the scene's lock; values
set from Python (the ticker moving the time slider) also fire ``on_update`` with
``event.client`` None, and those are ignored.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, Protocol

import numpy as np
import viser
import viser.uplot

from progvalve import RunConfig
from progvalve.experiments import FIG3_GAIN_ERRORS, FIG3_SHIFTS_PCT
from progvalve.units import M3_S_PER_LPM
from server.viser_scene.nodes import VALVE_NAMES
from server.viser_scene.timeline import SPEEDS

NO_RUN = "(no run loaded)"
PLOT_POINTS = 600
"""Samples pushed to each GUI plot."""
PANEL_WIDTH_PX = 280


def set_value(handle: viser.GuiInputHandle[Any], value: Any) -> None:
    """Assign a GUI input's value (sent to every browser).

    viser's ``value`` property has a wider setter than getter, which mypy cannot express yet.
    """
    handle.value = value  # type: ignore[misc]


class SceneActions(Protocol):
    """What the panel asks of the scene controller."""

    def load_run(self, run_id: str, *, play: bool = True) -> dict[str, Any]: ...
    def set_playback(
        self,
        *,
        playing: bool | None = None,
        speed: float | None = None,
        t_s: float | None = None,
        loop: bool | None = None,
    ) -> dict[str, Any]: ...
    def start_run(self, config: dict[str, Any]) -> str: ...
    def recent_runs(self) -> list[tuple[str, str]]: ...


def _speed_label(s: float) -> str:
    return f"{s:g}×"


class ScenePanel:
    """GUI handles of the scene; built once, updated by the ticker thread."""

    def __init__(
        self, server: viser.ViserServer, actions: SceneActions, *, allow_runs: bool = True
    ) -> None:
        self._actions = actions
        gui = server.gui
        gui.configure_theme(
            show_share_button=False,  # the share tunnel would leave this machine
            control_width="medium",
            brand_color=(33, 102, 172),
        )
        gui.main_panel.dock_right()  # beside the 3D view, not over the boom
        gui.main_panel.set_width(PANEL_WIDTH_PX)
        defaults = RunConfig()
        self.title = gui.add_markdown(f"**{NO_RUN}**")
        with gui.add_folder("Playback"):
            self.time = gui.add_slider("time (s)", min=0.0, max=1.0, step=0.01, initial_value=0.0)
            self.play = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
            self.pause = gui.add_button("Pause", icon=viser.Icon.PLAYER_PAUSE)
            self.speed = gui.add_dropdown(
                "speed", [_speed_label(s) for s in SPEEDS], initial_value=_speed_label(1.0)
            )
            self.loop = gui.add_checkbox("loop", initial_value=False)
            self.readout = gui.add_markdown("")
        with gui.add_folder("Estimates"):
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
        with gui.add_folder("Load a run", expand_by_default=False):
            self.run_pick = gui.add_dropdown("run", [NO_RUN], initial_value=NO_RUN)
            self.refresh = gui.add_button("Refresh list", icon=viser.Icon.REFRESH)
            self.load = gui.add_button("Load", icon=viser.Icon.PLAYER_PLAY)
        with gui.add_folder("New run", expand_by_default=False):
            self.controller = gui.add_dropdown(
                "controller", ["arc", "drc", "pid"], initial_value=defaults.controller
            )
            self.payload = gui.add_slider(
                "payload (kg)", min=0.0, max=45.0, step=0.5, initial_value=defaults.payload_kg
            )
            self.duration = gui.add_number(
                "duration (s)", initial_value=defaults.duration_s, min=0.1, max=3600.0, step=0.5
            )
            gains = defaults.gains
            with gui.add_folder("gains", expand_by_default=False):
                self.gains = {
                    name: gui.add_number(f"{name} ({unit})", initial_value=getattr(gains, name))
                    for name, unit in (
                        ("k1", "1/s"),
                        ("k2", "1/s"),
                        ("k3", "1/s"),
                        ("kp", "1/s"),
                    )
                }
            with gui.add_folder("valve errors", expand_by_default=False):
                gui.add_markdown(
                    "True valve vs catalogue: gain error in % of flow, deadband shift in % "
                    "of command. Valves: " + ", ".join(f"V{n}" for n in VALVE_NAMES) + "."
                )
                self.gain_error: list[viser.GuiNumberHandle[float]] = []
                self.shift: list[viser.GuiNumberHandle[float]] = []
                for i in range(len(VALVE_NAMES)):
                    v = defaults.valves[i]
                    self.gain_error.append(
                        gui.add_number(
                            f"V{i + 1} gain error (%)",
                            initial_value=100.0 * v.gain_error,
                            step=1.0,
                        )
                    )
                    self.shift.append(
                        gui.add_number(
                            f"V{i + 1} deadband shift (%)",
                            initial_value=v.deadband_shift_pct,
                            step=0.5,
                        )
                    )
                self.fig3 = gui.add_button("paper Fig. 3 errors")
                self.zero = gui.add_button("ideal valves")
            self.start = gui.add_button(
                "Start run", icon=viser.Icon.PLAYER_PLAY, color="green", disabled=not allow_runs
            )
            self.message = gui.add_markdown(
                ""
                if allow_runs
                else "This server requires an API token: start runs from the "
                "dashboard (the 3D view can still load and replay them)."
            )
        self._wire()

    # ------------------------------------------------------------------ callbacks

    def _wire(self) -> None:
        a = self._actions

        @self.time.on_update
        def _(event: viser.GuiEvent[Any]) -> None:
            if event.client is not None:  # a person dragged it (not the ticker)
                a.set_playback(t_s=float(self.time.value), playing=False)

        @self.play.on_click
        def _(_: viser.GuiEvent[Any]) -> None:
            a.set_playback(playing=True)

        @self.pause.on_click
        def _(_: viser.GuiEvent[Any]) -> None:
            a.set_playback(playing=False)

        @self.speed.on_update
        def _(event: viser.GuiEvent[Any]) -> None:
            if event.client is not None:
                a.set_playback(speed=float(self.speed.value.rstrip("×")))

        @self.loop.on_update
        def _(event: viser.GuiEvent[Any]) -> None:
            if event.client is not None:
                a.set_playback(loop=bool(self.loop.value))

        @self.refresh.on_click
        def _(_: viser.GuiEvent[Any]) -> None:
            self.set_run_options(a.recent_runs())

        @self.load.on_click
        def _(_: viser.GuiEvent[Any]) -> None:
            run_id = self.run_pick.value.split(" ", 1)[0]
            if run_id.startswith("run-"):
                try:
                    a.load_run(run_id)
                except Exception as exc:  # shown to the user, not raised into viser's pool
                    self.message.content = f"**Could not load {run_id}:** {exc}"

        @self.fig3.on_click
        def _(_: viser.GuiEvent[Any]) -> None:
            for i in range(5):
                set_value(self.gain_error[i], 100.0 * FIG3_GAIN_ERRORS[i])
                set_value(self.shift[i], FIG3_SHIFTS_PCT[i])

        @self.zero.on_click
        def _(_: viser.GuiEvent[Any]) -> None:
            for i in range(5):
                set_value(self.gain_error[i], 0.0)
                set_value(self.shift[i], 0.0)

        @self.start.on_click
        def _(_: viser.GuiEvent[Any]) -> None:
            self.message.content = "starting …"
            try:
                run_id = a.start_run(self.run_config())
            except Exception as exc:
                self.message.content = f"**Refused:** {exc}"
                return
            self.message.content = f"started `{run_id}`; following it live"

    def run_config(self) -> dict[str, Any]:
        """The new-run form as a run config (SI units and fractions, as the API takes)."""
        return {
            "controller": self.controller.value,
            "payload_kg": float(self.payload.value),
            "duration_s": float(self.duration.value),
            "gains": {name: float(h.value) for name, h in self.gains.items()},
            "valves": [
                {
                    "gain_error": float(self.gain_error[i].value) / 100.0,
                    "deadband_shift_pct": float(self.shift[i].value),
                }
                for i in range(5)
            ],
        }

    # ------------------------------------------------------------------ updates

    def set_run_options(self, runs: Sequence[tuple[str, str]]) -> None:
        options = [f"{rid} {label}" for rid, label in runs] or [NO_RUN]
        self.run_pick.options = options
        if self.run_pick.value not in options:
            set_value(self.run_pick, options[0])

    def set_title(self, text: str) -> None:
        if self.title.content != text:  # every assignment is a message to every browser
            self.title.content = text

    def set_time(self, t_s: float, duration_s: float) -> None:
        hi = max(duration_s, 0.01)
        if self.time.max != hi:
            self.time.max = hi
        set_value(self.time, round(min(t_s, hi), 2))

    def set_readout(self, v: Mapping[str, float]) -> None:
        text = self._readout_text(v)
        if self.readout.content != text:
            self.readout.content = text

    @staticmethod
    def _readout_text(v: Mapping[str, float]) -> str:
        if not v:
            return ""
        mode_names = ("HOLD", "SE", "HSRE", "SR", "LSRR")
        mode = v.get("mode", math.nan)
        mode_name = mode_names[int(mode)] if math.isfinite(mode) and 0 <= mode < 5 else "?"
        us = " / ".join(f"{v.get(f'u{i}_pct', math.nan):.0f}" for i in range(1, 6))
        return (
            f"t = {v.get('t_s', 0.0):.2f} s · mode **{mode_name}**  \n"
            f"q = {math.degrees(v.get('q_rad', math.nan)):.2f}° "
            f"(q_d {math.degrees(v.get('qd_rad', math.nan)):.2f}°), "
            f"e = {1e3 * v.get('e_rad', math.nan):.3f} mrad  \n"
            f"P1 = {v.get('p1_pa', math.nan) / 1e5:.1f} bar, "
            f"P2 = {v.get('p2_pa', math.nan) / 1e5:.1f} bar  \n"
            f"u1…u5 = {us} %"
        )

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
