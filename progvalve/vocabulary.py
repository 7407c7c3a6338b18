"""The words the library, the service and the dashboard share, defined once.

The service serves this module as ``GET /api/vocabulary`` and the dashboard builds its labels,
presets and unit annotations from it, so a mode name, a valve label, a series unit or the paper's
valve errors are written here and nowhere else.

* working modes (paper §II-B): the logged integer, its short name and its full name;
* valves 1..5 of the manifold (paper Fig. 1);
* the logged series (names of :data:`progvalve.SERIES_NAMES`) with the physical quantity of each,
  so a client converts them to its display units;
* the units of every gain and adaptation rate of the run config;
* presets of the run config, among them the paper's Fig. 3 scenario;
* :func:`theta_reference`: what each estimate θ̂ should converge to, known from the config
  before the run starts and from the run's metrics once it has ended.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any, Literal

from progvalve.arc import ThetaBounds
from progvalve.boom import BoomParams
from progvalve.config import RunConfig
from progvalve.experiments import FIG3_GAIN_ERRORS, FIG3_SHIFTS_PCT
from progvalve.modes import Mode
from progvalve.sim import SERIES_NAMES
from progvalve.truetheta import THETA_KEYS, true_theta
from progvalve.valves import N_VALVES, VALVE_NAMES, ValveDeviation

Quantity = Literal[
    "time",
    "angle",
    "angular_rate",
    "pressure",
    "force",
    "flow",
    "command",
    "mode",
    "ratio",
    "angular_accel",
]
"""Physical kind of a logged series (what a display unit converts)."""

MODE_TITLES: dict[Mode, str] = {
    Mode.HOLD: "hold",
    Mode.SE: "standard extension",
    Mode.HSRE: "high-side regeneration extension",
    Mode.SR: "standard retraction",
    Mode.LSRR: "low-side regeneration retraction",
}
"""Full name of each working mode (paper §II-B, Fig. 2)."""

VALVE_LABELS: tuple[str, ...] = tuple(f"{i + 1} {name}" for i, name in enumerate(VALVE_NAMES))
"""Valves as the dashboard lists them: number and flow path."""

SERIES_QUANTITIES: dict[str, Quantity] = {
    "t_s": "time",
    "q_rad": "angle",
    "qd_rad": "angle",
    "e_rad": "angle",
    "qdot_rad_s": "angular_rate",
    "p1_pa": "pressure",
    "p2_pa": "pressure",
    "pl_n": "force",
    "u1_pct": "command",
    "u2_pct": "command",
    "u3_pct": "command",
    "u4_pct": "command",
    "u5_pct": "command",
    "q1_m3_s": "flow",
    "q2_m3_s": "flow",
    "mode": "mode",
    "theta1_hat": "ratio",
    "theta2_hat": "angular_accel",
    "theta3_hat": "flow",
    "theta4_hat": "flow",
    "thetaq_hat": "flow",
    "pump_flow_m3_s": "flow",
    "z1": "angle",
    "z2": "angular_rate",
    "z3": "force",
    "q_meas_rad": "angle",
    "p1_meas_pa": "pressure",
    "p2_meas_pa": "pressure",
    "qdot_est_rad_s": "angular_rate",
    "ps_pa": "pressure",
    "u1_eff_pct": "command",
    "u2_eff_pct": "command",
    "u3_eff_pct": "command",
    "u4_eff_pct": "command",
    "u5_eff_pct": "command",
    "q1m_m3_s": "flow",
    "q2m_m3_s": "flow",
    "p_ld_n": "force",
    **{f"v{i}_gain_hat": "ratio" for i in range(1, 6)},
    **{f"v{i}_shift_hat_pct": "command" for i in range(1, 6)},
}
"""Quantity of each logged series; the SI unit is in the series name."""

FIELD_UNITS: dict[str, str] = {
    "gains.k1": "1/s",
    "gains.k2": "1/s",
    "gains.k3": "1/s",
    "gains.kp": "1/s",
    # ε2 bounds z2·(robust term) of eq. (21): rad/s · rad/s² per s of decay → rad²/s³
    "gains.eps2": "rad²/s³",
    # ε3 bounds (z3/s_F)·(robust term)/s_F of eq. (30) with z3 scaled by gains.z3_scale_n
    "gains.eps3": "1/s",
    # ε_p bounds z_p·(robust term) of eq. (13): Pa · Pa/s
    "gains.eps_p": "Pa²/s",
    "gains.z3_scale_n": "N",
    "gains.phase_margin_deg": "°",
    "gains.observer_hz": "Hz",
    "gains.pressure_filter_hz": "Hz",
    "datasheet.valve_lag_s": "s",
    "datasheet.valve_hysteresis_pct": "%",
    # Γ of eq. (7): θ̇ = Γ τ, with τ the regressor times the z it multiplies (eq. 22, 31)
    "adaptation.gamma[0]": "s²/rad²",
    "adaptation.gamma[1]": "1/s²",
    "adaptation.gamma[2]": "m⁶/s²",
    "adaptation.gamma[3]": "m⁶/s²",
    "adaptation.gamma_q": "m⁶/(Pa²·s²)",
}
"""Unit of each gain and adaptation rate of the run config (derived from the eq. they enter)."""


@dataclass(frozen=True)
class Preset:
    """A named run-config starting point: ``config`` is merged over the defaults."""

    key: str
    label: str
    config: dict[str, Any]


def fig3_valve_errors() -> list[dict[str, float]]:
    """The paper's Fig. 3 true-valve deviations, as run-config ``valves`` entries."""
    return [
        {"gain_error": g, "deadband_shift_pct": s}
        for g, s in zip(FIG3_GAIN_ERRORS, FIG3_SHIFTS_PCT, strict=True)
    ]


def presets() -> tuple[Preset, ...]:
    """The run-config presets the dashboard offers."""
    fig3 = fig3_valve_errors()
    return (
        Preset("reference", "Reference run (all defaults)", {}),
        Preset("fig3_25", "Paper Fig. 3 valve errors, 25 kg", {"payload_kg": 25.0, "valves": fig3}),
        Preset("fig3_0", "Paper Fig. 3 valve errors, 0 kg", {"payload_kg": 0.0, "valves": fig3}),
        Preset(
            "quick",
            "Quick check (3 s, Fig. 3 valve errors, 25 kg)",
            {"duration_s": 3.0, "payload_kg": 25.0, "valves": fig3},
        ),
        Preset(
            "standard",
            "Standard modes only (no regeneration), Fig. 3 valve errors",
            {"modes": "standard", "valves": fig3},
        ),
        Preset(
            "ideal_25",
            "Ideal model (the paper's, no hardware imperfections), Fig. 3 valve errors, 25 kg",
            {"profile": "ideal", "payload_kg": 25.0, "valves": fig3},
        ),
    )


def theta_reference(
    cfg: RunConfig,
    boom: BoomParams | None = None,
    theta_true: Mapping[str, float | None] | None = None,
) -> dict[str, Any]:
    """Bounds of θ̂ and the true θ, known from the config before the run and from the run's
    ``metrics["theta_true"]`` once it has ended.

    Also the machine's constant pressures (supply P_s, tank, the off-side set-point P0).

    ``true`` has θ1 … θ4 and θ_Q (``thetaq``), the values that make the controller's model equal
    to the run's plant (docs/model/rig.md, §True parameters). Before the run only what the
    config fixes (:func:`progvalve.sim.true_theta`): θ1; on the ideal profile θ2, and with exact
    valves θ3, θ4, θ_Q. ``theta_true``, a finished run's metrics entry, fills in the rest; a
    value still unknown is None. Flows in m³/s.
    """
    b = boom or BoomParams()
    bounds = ThetaBounds.from_config(b, cfg)
    truth = true_theta(b, cfg)
    for key in THETA_KEYS:
        if truth[key] is None and theta_true is not None:
            value = theta_true.get(key)
            truth[key] = None if value is None else float(value)
    return {
        "lo": list(bounds.lo),
        "hi": list(bounds.hi),
        "q_lo": bounds.q_lo,
        "q_hi": bounds.q_hi,
        "true": truth,
        "p_supply_pa": b.p_supply_pa,
        "p_tank_pa": b.p_tank_pa,
        "p0_pa": b.p0_pa,
    }


def vocabulary() -> dict[str, Any]:
    """Everything above as one JSON-ready mapping (the body of ``GET /api/vocabulary``)."""
    return {
        "modes": [{"value": int(m), "name": m.name, "title": MODE_TITLES[m]} for m in Mode],
        "valves": [{"index": i, "label": VALVE_LABELS[i]} for i in range(N_VALVES)],
        "series": [{"name": n, "quantity": SERIES_QUANTITIES[n]} for n in SERIES_NAMES],
        "field_units": dict(FIELD_UNITS),
        "presets": [{"key": p.key, "label": p.label, "config": p.config} for p in presets()],
        "fig3_valves": fig3_valve_errors(),
    }


def _pct(v: float) -> str:
    return f"{100.0 * v:g}"


def describe_valves(valves: Sequence[ValveDeviation]) -> str:
    """Short description of a run config's true valves (``RunConfig.valves``); hysteresis and
    lag count where set explicitly (not the profile's defaults)."""
    entries = list(valves)
    gains = [v.gain_error for v in entries]
    shifts = [v.deadband_shift_pct for v in entries]
    others = any((v.hysteresis_pct or 0.0) or (v.lag_s or 0.0) for v in entries)
    fig3 = fig3_valve_errors()
    if (
        not others
        and len(entries) == len(fig3)
        and all(
            g == f["gain_error"] and s == f["deadband_shift_pct"]
            for g, s, f in zip(gains, shifts, fig3, strict=True)
        )
    ):
        return "Fig. 3 valve errors"
    if not others and not any(gains) and not any(shifts):
        return "exact valves"
    parts = []
    if any(gains):
        parts.append(f"gain errors up to {_pct(max(abs(g) for g in gains))} %")
    if any(shifts):
        parts.append(f"shifts up to {max(abs(s) for s in shifts):g} %")
    if others:
        parts.append("hysteresis/lag")
    return "valve " + ", ".join(parts)


DEFAULT_PROFILE = next(f.default for f in fields(RunConfig) if f.name == "profile")
"""The run config's default profile: a label names the profile only when it is another."""


def run_label(
    config: RunConfig, map_name: str | None = None, *, calibrated_maps: bool = False
) -> str:
    """A run's default label: controller, payload, map, valve errors, profile, calibrated maps.

    ``map_name`` is the catalogue map's name (None: the library's default map);
    ``calibrated_maps`` says that the controller believes maps of its own per valve. The
    dashboard adds the creation time.
    """
    parts = [
        config.controller.upper(),
        f"{config.payload_kg:g} kg",
        map_name or "default map",
        describe_valves(config.valves),
    ]
    if config.profile != DEFAULT_PROFILE:
        parts.append(f"profile {config.profile}")
    if config.modes == "standard":
        parts.append("standard modes")
    if calibrated_maps:
        parts.append("calibrated maps")
    return " · ".join(parts)
