"""Run metrics (docs/model/simulation.md, §Simulation): tracking errors, supply energy and pump
volume."""

from __future__ import annotations

from typing import Any

import numpy as np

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
