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
)
"""Logged series (the service's names, plus the backstepping errors z1, z2, z3, and what the
controller saw, the supply pressure and the valves' effective openings, docs/model/rig.md)."""

LOG = index(SERIES_NAMES, "SeriesColumns")
"""Row of each series in the log array."""

FINAL_WINDOW_S = 0.5
"""``e_final_rad`` is the largest |e| over the last 0.5 s of the run."""


def compute_metrics(
    series: dict[str, np.ndarray], *, energy_j: float, pump_volume_m3: float
) -> dict[str, Any]:
    """Metrics of docs/model/simulation.md, §Simulation from the logged series and the integrated
    supply energy."""
    t, e = series["t_s"], series["e_rad"]
    if t.size == 0:
        nan = float("nan")
        return {
            "e_max_rad": nan,
            "e_final_rad": nan,
            "e_rms_rad": nan,
            "energy_j": energy_j,
            "pump_volume_m3": pump_volume_m3,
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
    }
