"""True cartridge valves: the catalogue map plus each real valve's deviation (docs/model/valves.md).

A real proportional poppet valve differs from its catalogue curves. Each of the five valves has

    Q_true = (1 + gain_error) · f_m(ΔP, u_eff − deadband_shift)

where ``u_eff`` is the command after an optional magnetic hysteresis (a play of width
``hysteresis_pct``) and an optional first-order lag with time constant ``lag_s``. The plant uses
these valves; the controller only ever sees the catalogue map ``f_m``.

The kernels take the five deviations as one record of arrays (``dev``, the
:func:`~progvalve.records.to_record` form of ``RunConfig.valves``: ``dev.gain_error[i]``, ...)
and the catalogue maps as a :class:`~progvalve.flowmap.MapBank`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from progvalve.errors import ConfigError
from progvalve.flowmap import (
    FlowMap,
    MapBank,
    command_segment,
    command_segment_near,
    curve_conductance,
    dp_segment_near,
    flow_between,
    map_bank,
)
from progvalve.jit import inlined_kernel, kernel, python_version
from progvalve.records import to_array_record

N_VALVES = 5
VALVE_NAMES = ("head→tank", "supply→head", "head→rod", "supply→rod", "rod→tank")
"""Valves 1..5 of the programmable-valve manifold (paper Fig. 1)."""

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class ValveDeviation:
    """How one real valve deviates from the catalogue map.

    ``gain_error`` is a fraction (+0.12 = 12 % more flow), ``deadband_shift_pct`` shifts the
    command axis in % (+3 = the valve cracks 3 % later), ``hysteresis_pct`` is the full width of
    the command play, ``lag_s`` the time constant of a first-order lag (0 = none). ``None``
    (the default) for the last two means the run's profile default (docs/model/rig.md):
    0 on the ideal profile, :data:`RIG_HYSTERESIS_PCT` and :data:`RIG_LAG_S` on the rig.
    """

    gain_error: float = 0.0
    deadband_shift_pct: float = 0.0
    hysteresis_pct: float | None = None
    lag_s: float | None = None

    def resolved(self, rig: bool) -> ValveDeviation:
        """This deviation with the profile defaults filled in (no ``None`` left)."""
        return ValveDeviation(
            gain_error=self.gain_error,
            deadband_shift_pct=self.deadband_shift_pct,
            hysteresis_pct=_or(self.hysteresis_pct, RIG_HYSTERESIS_PCT if rig else 0.0),
            lag_s=_or(self.lag_s, RIG_LAG_S if rig else 0.0),
        )

    def validate(self, prefix: str) -> None:
        """Raise :class:`ConfigError` naming ``prefix.field`` for an unusable setting."""
        d = self.resolved(False)
        for name in ("gain_error", "deadband_shift_pct", "hysteresis_pct", "lag_s"):
            v = getattr(d, name)
            if not isinstance(v, int | float) or not math.isfinite(v):
                raise ConfigError(f"{prefix}.{name}", f"must be a finite number, got {v!r}")
        if not -0.9 <= d.gain_error <= 2.0:
            raise ConfigError(f"{prefix}.gain_error", f"must be in [-0.9, 2.0], got {d.gain_error}")
        if not -50.0 <= d.deadband_shift_pct <= 50.0:
            raise ConfigError(
                f"{prefix}.deadband_shift_pct",
                f"must be in [-50, 50] %, got {d.deadband_shift_pct}",
            )
        hyst, lag = _or(d.hysteresis_pct, 0.0), _or(d.lag_s, 0.0)
        if not 0.0 <= hyst <= 50.0:
            raise ConfigError(f"{prefix}.hysteresis_pct", f"must be in [0, 50] %, got {hyst}")
        if not 0.0 <= lag <= 1.0:
            raise ConfigError(f"{prefix}.lag_s", f"must be in [0, 1] s, got {lag}")


RIG_LAG_S = 0.006
"""Rig default valve time constant: ≈ 27 Hz bandwidth, an estimate for small proportional
poppet cartridges (docs/model/rig.md, §Valve dynamics)."""
RIG_HYSTERESIS_PCT = 2.0
"""Rig default command play, full width (docs/model/rig.md, §Valve hysteresis)."""


def _or(value: float | None, default: float) -> float:
    return default if value is None else value


# -- kernels ----------------------------------------------------------------------------------


@kernel
def valve_play(u_pct: float, u_play: float, half_play_pct: float) -> float:
    """Command after a play (backlash) of half-width ``half_play_pct`` around ``u_play``."""
    if u_pct > u_play + half_play_pct:
        return u_pct - half_play_pct
    if u_pct < u_play - half_play_pct:
        return u_pct + half_play_pct
    return u_play


@kernel
def valve_lag(u_in: float, u_eff: float, lag_s: float, dt_s: float) -> float:
    """First-order lag over ``dt_s`` with the input held: the exact response, e^(−dt/τ)."""
    if lag_s > 0.0:
        return u_in + (u_eff - u_in) * math.exp(-dt_s / lag_s)
    return u_in


@inlined_kernel
def catalogue_command(dev: Any, i: int, u_eff_pct: Any) -> Any:
    """u_eff − s_i: the catalogue command at which the map gives real valve i's opening at
    ``u_eff_pct`` (the deadband shift of the true-valve law, docs/model/valves.md).

    Scalars, or arrays uncompiled (:func:`~progvalve.jit.python_version`).
    """
    return u_eff_pct - dev.deadband_shift_pct[i]


@inlined_kernel
def true_gain(dev: Any, i: int, q_catalogue_m3_s: Any) -> Any:
    """(1 + g_i)·f_m: real valve i's flow from the catalogue's flow ``q_catalogue_m3_s`` at
    :func:`catalogue_command` (the gain error of the true-valve law, docs/model/valves.md).

    Scalars, or arrays uncompiled (:func:`~progvalve.jit.python_version`).
    """
    return (1.0 + dev.gain_error[i]) * q_catalogue_m3_s


@kernel
def apply_play(dev: Any, u_pct: FloatArray, u_play: FloatArray) -> None:
    """The five valves' commands ``u_pct`` through their plays (hysteresis)."""
    for i in range(u_pct.shape[0]):
        u_play[i] = valve_play(u_pct[i], u_play[i], 0.5 * dev.hysteresis_pct[i])


@kernel
def apply_commands(
    dev: Any, u_pct: FloatArray, u_play: FloatArray, u_eff: FloatArray, dt_s: float
) -> None:
    """Advance play and lag of the five valves over one hold interval with commands ``u_pct``.

    The lag's value at the end of the interval is applied over the whole interval (the ideal
    profile's held lag, kept as it was; the rig integrates the lag as a plant state,
    docs/model/rig.md, §Valve dynamics).
    """
    apply_play(dev, u_pct, u_play)
    for i in range(u_pct.shape[0]):
        u_eff[i] = valve_lag(u_play[i], u_eff[i], dev.lag_s[i], dt_s)


@kernel
def hold_segments(
    m: MapBank, dev: Any, u_eff: FloatArray, seg_j: IntArray, seg_w: FloatArray, kc: FloatArray
) -> None:
    """Per valve, what the plant's flow evaluations of one sample share at the held command.

    The command segment (j, w) of u_eff − shift (``seg_j[i] < 0`` marks a closed valve,
    u_eff ≤ 0) and each curve's conductance there, ``kc[i, c]``
    (:func:`~progvalve.flowmap.curve_conductance`).
    """
    for i in range(u_eff.shape[0]):
        if u_eff[i] <= 0.0:
            seg_j[i] = -1
            seg_w[i] = 0.0
        else:
            j, w = command_segment(m, i, catalogue_command(dev, i, u_eff[i]))
            seg_j[i] = j
            seg_w[i] = w
            for c in range(m.n_dp[i]):
                kc[i, c] = curve_conductance(m, i, c, j, w)


@inlined_kernel
def true_flow(
    m: MapBank,
    dev: Any,
    seg_j: IntArray,
    kc: FloatArray,
    seg_i: IntArray,
    i: int,
    dp_pa: float,
) -> float:
    """Q_true of valve i = (1 + gain_error)·f_m(ΔP, u_eff − shift) at the held command.

    From the held curve conductances ``kc`` (:func:`hold_segments`); ``seg_i[i]`` remembers
    the valve's last |ΔP| segment (:func:`~progvalve.flowmap.dp_segment_near`).
    """
    if seg_j[i] < 0:
        return 0.0
    c, t = dp_segment_near(m, i, -dp_pa if dp_pa < 0.0 else dp_pa, seg_i[i])
    seg_i[i] = c
    q: float = true_gain(dev, i, flow_between(m, i, kc[i, c], kc[i, c + 1], t, dp_pa))
    return q


@inlined_kernel
def true_flow_at(
    m: MapBank,
    dev: Any,
    seg_j: IntArray,
    seg_i: IntArray,
    i: int,
    u_eff_pct: float,
    dp_pa: float,
) -> float:
    """Q_true of valve i at opening ``u_eff_pct``: :func:`true_flow` without the held segments.

    For openings that change within a sample (the rig's valve states, docs/model/rig.md):
    the command segment and the two curve conductances the pressure drop needs, found here.
    ``seg_j[i]`` and ``seg_i[i]`` remember the valve's last command and |ΔP| segments
    (:func:`~progvalve.flowmap.command_segment_near`,
    :func:`~progvalve.flowmap.dp_segment_near`): only a lookup that leaves them searches.
    """
    if u_eff_pct <= 0.0:
        return 0.0
    j, w = command_segment_near(m, i, catalogue_command(dev, i, u_eff_pct), seg_j[i])
    seg_j[i] = j
    c, t = dp_segment_near(m, i, -dp_pa if dp_pa < 0.0 else dp_pa, seg_i[i])
    seg_i[i] = c
    k0 = curve_conductance(m, i, c, j, w)
    k1 = curve_conductance(m, i, c + 1, j, w)
    q: float = true_gain(dev, i, flow_between(m, i, k0, k1, t, dp_pa))
    return q


# -- the law on arrays ---------------------------------------------------------------------


def deviation_record(gain_error: Any, deadband_shift_pct: Any) -> Any:
    """The deviations of valves with these gain errors and shifts (one entry per valve) as
    the kernels take them."""
    return _deviation_record(
        tuple(
            ValveDeviation(gain_error=float(g), deadband_shift_pct=float(s))
            for g, s in zip(gain_error, deadband_shift_pct, strict=True)
        )
    )


def true_flows(
    maps: tuple[FlowMap, ...], dev: Any, dp_pa: FloatArray, u_eff_pct: FloatArray
) -> FloatArray:
    """Q_true of every valve at every sample, shape (5, n) from ``dp_pa`` and ``u_eff_pct``
    of shape (5, n): (1 + g_i)·f_m(ΔP, u_eff − s_i) (:func:`true_gain` of the catalogue
    map at :func:`catalogue_command`, the kernels run uncompiled on arrays), 0 where a valve
    is closed (u_eff ≤ 0)."""
    shifted, gained = python_version(catalogue_command), python_version(true_gain)
    qv = np.zeros_like(u_eff_pct)
    for i in range(len(maps)):
        o = u_eff_pct[i] > 0.0
        if o.any():
            qv[i, o] = gained(dev, i, maps[i].flow(dp_pa[i, o], shifted(dev, i, u_eff_pct[i, o])))
    return qv


# -- a valve set for Python callers ------------------------------------------------------


class TrueValveBank:
    """The five real valves of one run: catalogue maps plus their deviations, with state.

    Parameters
    ----------
    maps:
        The catalogue flow map of each valve (five entries, may be the same object).
    errors:
        The deviation of each real valve from its catalogue map.
    """

    def __init__(self, maps: tuple[FlowMap, ...], errors: tuple[ValveDeviation, ...]) -> None:
        if len(maps) != N_VALVES or len(errors) != N_VALVES:
            raise ConfigError("valves", f"need exactly {N_VALVES} valves, got {len(errors)}")
        self.maps = maps
        self.errors = errors
        self._bank = map_bank(maps)
        self._dev = _deviation_record(errors)
        self.u_play = np.zeros(N_VALVES)
        """Command after the hysteresis play, %."""
        self.u_eff = np.zeros(N_VALVES)
        """Command seen by the poppet after play and lag, %."""
        self._j = np.full(N_VALVES, -1, dtype=np.int64)
        self._w = np.zeros(N_VALVES)
        self._i = np.zeros(N_VALVES, dtype=np.int64)
        self._kc = np.zeros((N_VALVES, int(self._bank.n_dp.max())))

    def apply_command(self, u_pct: list[float], dt_s: float) -> None:
        """Advance play and lag over one hold interval of ``dt_s`` with command ``u_pct``."""
        apply_commands(
            self._dev, np.asarray(u_pct, dtype=np.float64), self.u_play, self.u_eff, dt_s
        )
        hold_segments(self._bank, self._dev, self.u_eff, self._j, self._w, self._kc)

    def reset(self, u_pct: list[float]) -> None:
        """Set the valve state to a steady command (no play or lag transient)."""
        self.u_play[:] = u_pct
        self.u_eff[:] = u_pct
        hold_segments(self._bank, self._dev, self.u_eff, self._j, self._w, self._kc)

    def flows(self, dp_pa: tuple[float, ...]) -> list[float]:
        """True signed flows Qv1..Qv5 (m³/s) at the given valve pressure drops (Pa)."""
        return [
            float(true_flow(self._bank, self._dev, self._j, self._kc, self._i, i, float(dp_pa[i])))
            for i in range(N_VALVES)
        ]


def _deviation_record(errors: tuple[ValveDeviation, ...]) -> Any:
    """The five deviations as the kernels take them (a record of arrays)."""
    return to_array_record(ValveDeviation, tuple(v.resolved(False) for v in errors))


__all__ = [
    "N_VALVES",
    "VALVE_NAMES",
    "TrueValveBank",
    "ValveDeviation",
    "apply_commands",
    "apply_play",
    "catalogue_command",
    "deviation_record",
    "hold_segments",
    "true_flow",
    "true_flow_at",
    "true_flows",
    "true_gain",
    "valve_lag",
    "valve_play",
]
