"""True cartridge valves: the catalogue map plus each real valve's deviation (SPEC §3).

A real proportional poppet valve differs from its catalogue curves. Each of the five valves has

    Q_true = (1 + gain_error) · f_m(ΔP, u_eff − deadband_shift)

where ``u_eff`` is the command after an optional magnetic hysteresis (a play of width
``hysteresis_pct``) and an optional first-order lag with time constant ``lag_s``. The plant uses
these valves; the controller only ever sees the catalogue map ``f_m``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from progvalve.errors import ConfigError
from progvalve.flowmap import FlowMap

N_VALVES = 5
VALVE_NAMES = ("head→tank", "supply→head", "head→rod", "supply→rod", "rod→tank")
"""Valves 1..5 of the programmable-valve manifold (paper Fig. 1)."""


@dataclass(frozen=True)
class ValveError:
    """How one real valve deviates from the catalogue map.

    ``gain_error`` is a fraction (+0.12 = 12 % more flow), ``deadband_shift_pct`` shifts the
    command axis in % (+3 = the valve cracks 3 % later), ``hysteresis_pct`` is the full width of
    the command play, ``lag_s`` the time constant of a first-order lag (0 = none).
    """

    gain_error: float = 0.0
    deadband_shift_pct: float = 0.0
    hysteresis_pct: float = 0.0
    lag_s: float = 0.0

    def validate(self, prefix: str) -> None:
        """Raise :class:`ConfigError` naming ``prefix.field`` for an unusable setting."""
        for name in ("gain_error", "deadband_shift_pct", "hysteresis_pct", "lag_s"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or not math.isfinite(v):
                raise ConfigError(f"{prefix}.{name}", f"must be a finite number, got {v!r}")
        if not -0.9 <= self.gain_error <= 2.0:
            raise ConfigError(
                f"{prefix}.gain_error", f"must be in [-0.9, 2.0], got {self.gain_error}"
            )
        if not -50.0 <= self.deadband_shift_pct <= 50.0:
            raise ConfigError(
                f"{prefix}.deadband_shift_pct",
                f"must be in [-50, 50] %, got {self.deadband_shift_pct}",
            )
        if not 0.0 <= self.hysteresis_pct <= 50.0:
            raise ConfigError(
                f"{prefix}.hysteresis_pct", f"must be in [0, 50] %, got {self.hysteresis_pct}"
            )
        if not 0.0 <= self.lag_s <= 1.0:
            raise ConfigError(f"{prefix}.lag_s", f"must be in [0, 1] s, got {self.lag_s}")


class TrueValveBank:
    """The five real valves of one run: catalogue maps plus their errors, with command state.

    Parameters
    ----------
    maps:
        The catalogue flow map of each valve (five entries, may be the same object).
    errors:
        The deviation of each real valve from its catalogue map.
    """

    def __init__(self, maps: tuple[FlowMap, ...], errors: tuple[ValveError, ...]) -> None:
        if len(maps) != N_VALVES or len(errors) != N_VALVES:
            raise ConfigError("valves", f"need exactly {N_VALVES} valves, got {len(errors)}")
        self.maps = maps
        self.errors = errors
        self._gain = [1.0 + e.gain_error for e in errors]
        self._shift = [e.deadband_shift_pct for e in errors]
        self._half_play = [0.5 * e.hysteresis_pct for e in errors]
        self._lag = [e.lag_s for e in errors]
        self.u_play = [0.0] * N_VALVES
        """Command after the hysteresis play, %."""
        self.u_eff = [0.0] * N_VALVES
        """Command seen by the poppet after play and lag, %."""

    def apply_command(self, u_pct: list[float], dt_s: float) -> None:
        """Advance play and lag over one hold interval of ``dt_s`` with command ``u_pct``."""
        for i in range(N_VALVES):
            h = self._half_play[i]
            up = self.u_play[i]
            if u_pct[i] > up + h:
                up = u_pct[i] - h
            elif u_pct[i] < up - h:
                up = u_pct[i] + h
            self.u_play[i] = up
            tau = self._lag[i]
            if tau > 0.0:
                # exact response of a first-order lag to a constant input over dt
                self.u_eff[i] = up + (self.u_eff[i] - up) * math.exp(-dt_s / tau)
            else:
                self.u_eff[i] = up

    def reset(self, u_pct: list[float]) -> None:
        """Set the valve state to a steady command (no play or lag transient)."""
        self.u_play = list(u_pct)
        self.u_eff = list(u_pct)

    def flows(self, dp_pa: tuple[float, ...]) -> list[float]:
        """True signed flows Qv1..Qv5 (m³/s) at the given valve pressure drops (Pa)."""
        out = [0.0] * N_VALVES
        for i in range(N_VALVES):
            u = self.u_eff[i]
            if u <= 0.0:
                continue
            out[i] = self._gain[i] * self.maps[i].flow_scalar(dp_pa[i], u - self._shift[i])
        return out
