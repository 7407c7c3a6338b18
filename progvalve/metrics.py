"""What a run records: the logged series and the metrics (docs/model/simulation.md,
§Simulation): tracking errors, supply energy and pump volume."""

from __future__ import annotations

from typing import Any

import numpy as np

from progvalve.records import index

SERIES_NAMES = (
    "t_s",
    "q_rad",
    "qd_rad",
    "e_rad",
    "qdot_rad_s",
    "p1_pa",
    "p2_pa",
    "pl_n",
    "u1_pct",
    "u2_pct",
    "u3_pct",
    "u4_pct",
    "u5_pct",
    "q1_m3_s",
    "q2_m3_s",
    "mode",
    "theta1_hat",
    "theta2_hat",
    "theta3_hat",
    "theta4_hat",
    "thetaq_hat",
    "pump_flow_m3_s",
    "z1",
    "z2",
    "z3",
    "q_meas_rad",
    "p1_meas_pa",
    "p2_meas_pa",
    "qdot_est_rad_s",
    "ps_pa",
    "u1_eff_pct",
    "u2_eff_pct",
    "u3_eff_pct",
    "u4_eff_pct",
    "u5_eff_pct",
    "q1m_m3_s",
    "q2m_m3_s",
    "p_ld_n",
    *(f"v{i}_gain_hat" for i in range(1, 6)),
    *(f"v{i}_shift_hat_pct" for i in range(1, 6)),
)
"""Logged series (the service's names, plus the backstepping errors z1, z2, z3, and what the
controller saw, the supply pressure and the valves' effective openings, docs/model/rig.md)."""

LOG = index(SERIES_NAMES, "SeriesColumns")
"""Row of each series in the log array."""

VALVE_COMMANDS = ("u1_pct", "u2_pct", "u3_pct", "u4_pct", "u5_pct")
FINAL_WINDOW_S = 0.5
"""``e_final_rad`` is the largest |e| over the last 0.5 s of the run."""
RIPPLE_WINDOW_S = 0.025
"""``p_ripple_pa`` measures a pressure against its moving average over this window."""


def pressure_ripple_pa(t_s: np.ndarray, p_pa: np.ndarray) -> float:
    """RMS of a pressure minus its centred moving average over :data:`RIPPLE_WINDOW_S`
    (docs/model/simulation.md, §Metrics): what a limit cycle or valve chatter adds on top of
    the pressure the motion needs. NaN for a run shorter than the window."""
    if t_s.size < 2:
        return float("nan")
    dt = float(t_s[-1] - t_s[0]) / (t_s.size - 1)
    w = max(1, round(RIPPLE_WINDOW_S / dt)) | 1  # odd, so the average is centred
    if p_pa.size < w:
        return float("nan")
    c = np.concatenate(([0.0], np.cumsum(p_pa, dtype=np.float64)))
    mean = (c[w:] - c[:-w]) / w
    half = w // 2
    dev = p_pa[half : p_pa.size - half] - mean
    return float(np.sqrt(np.mean(dev * dev)))


def valve_travel_per_s(t_s: np.ndarray, u_pct: np.ndarray) -> float:
    """Full strokes per second of one valve's command: Σ|Δu| / 100 % / duration
    (docs/model/simulation.md, §Metrics)."""
    duration = float(t_s[-1] - t_s[0]) if t_s.size > 1 else 0.0
    if duration <= 0.0:
        return float("nan")
    return float(np.abs(np.diff(u_pct)).sum() / 100.0 / duration)


def compute_metrics(
    series: dict[str, np.ndarray],
    *,
    energy_j: float,
    pump_volume_m3: float,
    energy_rest_j: float = float("nan"),
) -> dict[str, Any]:
    """Metrics of docs/model/simulation.md, §Metrics from the logged series and the integrated
    supply energy (all of it, and the part spent while the reference rests)."""
    t, e = series["t_s"], series["e_rad"]
    if t.size == 0:
        nan = float("nan")
        return {
            "e_max_rad": nan,
            "e_final_rad": nan,
            "e_rms_rad": nan,
            "energy_j": energy_j,
            "pump_volume_m3": pump_volume_m3,
            "energy_rest_j": energy_rest_j,
            "p_ripple_pa": nan,
            "valve_travel_per_s": nan,
        }
    abs_e = np.abs(e)
    final = abs_e[t >= t[-1] - FINAL_WINDOW_S]
    return {
        "e_max_rad": float(abs_e.max()),
        "e_final_rad": float(final.max()),
        "e_rms_rad": float(np.sqrt(np.mean(e * e))),
        "energy_j": float(energy_j),
        "pump_volume_m3": float(pump_volume_m3),
        "duration_s": float(t[-1]),
        "energy_rest_j": float(energy_rest_j),
        "p_ripple_pa": max(
            (pressure_ripple_pa(t, series[k]) for k in ("p1_pa", "p2_pa") if k in series),
            default=float("nan"),
        ),
        "valve_travel_per_s": max(
            (valve_travel_per_s(t, series[k]) for k in VALVE_COMMANDS if k in series),
            default=float("nan"),
        ),
    }
