"""Unit conversions at the edges of the library (docs/model/flowmaps.md, §Flow maps, style practice
5).

Everything inside progvalve is SI: pressures in Pa, flows in m³/s, commands in % of the full
command. bar, psi, MPa, L/min, US gpm and mA appear only where data enters or leaves (CSV
files, the API, the dashboard); these constants and functions convert at that boundary.

Each function works on a Python float or elementwise on a numpy array and returns the same kind.
Sources: 1 bar = 1e5 Pa exactly; 1 psi = 6894.757293168 Pa and 1 US gallon = 3.785411784 L
(both exact by definition of the international pound, foot and inch, NIST SP 811).
"""

from __future__ import annotations

import math
from typing import TypeVar

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "M3_S_PER_GPM",
    "M3_S_PER_LPM",
    "PA_PER_BAR",
    "PA_PER_MPA",
    "PA_PER_PSI",
    "bar_to_pa",
    "gpm_to_m3_s",
    "lpm_to_m3_s",
    "m3_s_to_gpm",
    "m3_s_to_lpm",
    "ma_to_pct",
    "mpa_to_pa",
    "pa_to_bar",
    "pa_to_mpa",
    "pa_to_psi",
    "pct_to_ma",
    "psi_to_pa",
]

PA_PER_BAR = 1.0e5
"""Pa in one bar (exact)."""
PA_PER_PSI = 6894.757293168
"""Pa in one pound-force per square inch (exact)."""
PA_PER_MPA = 1.0e6
"""Pa in one MPa (exact)."""
M3_S_PER_LPM = 1.0e-3 / 60.0
"""m³/s in one litre per minute."""
M3_S_PER_GPM = 3.785411784e-3 / 60.0
"""m³/s in one US gallon per minute."""

_Value = TypeVar("_Value", float, NDArray[np.float64])


def bar_to_pa(p_bar: _Value) -> _Value:
    """Pressure in bar → Pa."""
    return p_bar * PA_PER_BAR


def pa_to_bar(p_pa: _Value) -> _Value:
    """Pressure in Pa → bar."""
    return p_pa / PA_PER_BAR


def psi_to_pa(p_psi: _Value) -> _Value:
    """Pressure in psi → Pa."""
    return p_psi * PA_PER_PSI


def pa_to_psi(p_pa: _Value) -> _Value:
    """Pressure in Pa → psi."""
    return p_pa / PA_PER_PSI


def mpa_to_pa(p_mpa: _Value) -> _Value:
    """Pressure in MPa → Pa."""
    return p_mpa * PA_PER_MPA


def pa_to_mpa(p_pa: _Value) -> _Value:
    """Pressure in Pa → MPa."""
    return p_pa / PA_PER_MPA


def lpm_to_m3_s(q_lpm: _Value) -> _Value:
    """Flow in L/min → m³/s."""
    return q_lpm * M3_S_PER_LPM


def m3_s_to_lpm(q_m3_s: _Value) -> _Value:
    """Flow in m³/s → L/min."""
    return q_m3_s / M3_S_PER_LPM


def gpm_to_m3_s(q_gpm: _Value) -> _Value:
    """Flow in US gal/min → m³/s."""
    return q_gpm * M3_S_PER_GPM


def m3_s_to_gpm(q_m3_s: _Value) -> _Value:
    """Flow in m³/s → US gal/min."""
    return q_m3_s / M3_S_PER_GPM


def ma_to_pct(i_ma: _Value, max_current_ma: float) -> _Value:
    """Coil current in mA → command in % of ``max_current_ma`` (mA, > 0)."""
    _check_max_current(max_current_ma)
    return i_ma / max_current_ma * 100.0


def pct_to_ma(u_pct: _Value, max_current_ma: float) -> _Value:
    """Command in % of ``max_current_ma`` (mA, > 0) → coil current in mA."""
    _check_max_current(max_current_ma)
    return u_pct / 100.0 * max_current_ma


def _check_max_current(max_current_ma: float) -> None:
    if not (math.isfinite(max_current_ma) and max_current_ma > 0.0):
        raise ValueError(f"max_current_ma must be finite and > 0, got {max_current_ma!r}")
