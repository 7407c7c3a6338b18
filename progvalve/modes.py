"""Task level: working-mode selection and valve allocation (SPEC §5.1).

The head chamber is the working side of this boom in every mode (gravity always loads it), the
rod chamber the off-side. Modes:

=======  =======  ==================  ==========================================
mode     valves   pump flow           off-side
=======  =======  ==================  ==========================================
SE       2, 5     A1·ẋ                rod at P0 through valve 5
HSRE     2, 3     (A1 − A2)·ẋ         rod regenerates into the head through valve 3
SR       4, 1     A2·|ẋ|              rod at P0, fed from supply by valve 4
LSRR     3, 1     0                   rod at P0, fed from the head by valve 3
HOLD     —        0                   all valves closed
=======  =======  ==================  ==========================================

Selection predicts the load force the motion needs from the desired trajectory and the current
estimates, and picks the cheapest mode whose valves can deliver it at the available pressure
drops, with hysteresis and a minimum dwell so that modes do not chatter.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from progvalve.boom import BoomParams
from progvalve.flowmap import FlowMap


class Mode(enum.IntEnum):
    """Working modes; the integer is the value logged in the ``mode`` series."""

    HOLD = 0
    SE = 1
    HSRE = 2
    SR = 3
    LSRR = 4


MODE_LABELS = {m.value: m.name for m in Mode}


@dataclass(frozen=True)
class ModeParams:
    """Tuning of the task level."""

    v_moving_rad_s: float = 1.0e-3
    """|q̇_d| above which the reference counts as moving."""
    min_dwell_s: float = 0.15
    """Shortest time between two mode changes while moving."""
    enter_margin: float = 0.80
    """Enter a regeneration mode only if it needs ≤ this fraction of what it can deliver."""
    leave_margin: float = 0.95
    """Leave it once it needs more than this fraction (hysteresis band between the two)."""
    hold_tol_rad: float = 2.0e-4
    """Close all valves in a dwell once |z1| and |q̇| have stayed this small ..."""
    hold_vel_rad_s: float = 2.0e-3
    p2_ref_rate_bar_s: float = 200.0
    """Rate at which the off-side set-point returns to P0 after regeneration (bar/s)."""
    hold_settle_s: float = 0.05
    """... for this long; leave hold when |z1| exceeds twice the tolerance. 0 disables hold."""

    def validate(self) -> None:
        """Raise :class:`ConfigError` naming ``task.<field>`` for a negative or non-finite value."""
        from dataclasses import fields

        from progvalve.errors import ConfigError

        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0.0):
                raise ConfigError(f"task.{f.name}", f"must be a finite number >= 0, got {v!r}")
        if self.enter_margin > self.leave_margin:
            raise ConfigError("task.enter_margin", "must not exceed task.leave_margin")


def full_open_dp_pa(fm: FlowMap, q_m3_s: float) -> float:
    """Smallest pressure drop at which the fully open valve passes ``q_m3_s`` (bisection)."""
    if q_m3_s <= 0.0:
        return 0.0
    lo, hi = 0.0, 4.0e7
    if fm.flow_scalar(hi, 100.0) < q_m3_s:
        return math.inf
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if fm.flow_scalar(mid, 100.0) >= q_m3_s:
            hi = mid
        else:
            lo = mid
    return hi


class ModeSelector:
    """The task-level state machine (SPEC §5.1).

    Parameters
    ----------
    boom:
        Machine parameters (areas, supply and off-side pressures).
    maps:
        The catalogue map of each of the five valves (what the controller knows).
    standard_only:
        Use SE/SR only (no regeneration), to measure the energy regeneration saves.
    """

    def __init__(
        self,
        boom: BoomParams,
        maps: tuple[FlowMap, ...],
        standard_only: bool,
        params: ModeParams | None = None,
    ) -> None:
        self.boom = boom
        self.maps = maps
        self.standard_only = standard_only
        self.p = params or ModeParams()
        self.mode = Mode.HOLD
        self.last_switch_s = -math.inf
        self._still_since_s: float | None = None
        self.last_motion_mode = Mode.HOLD

    def _hsre_capacity_n(self, xdot_m_s: float) -> float:
        """Largest load force P_L that HSRE can hold while extending at ``xdot_m_s``."""
        b = self.boom
        dp2 = full_open_dp_pa(self.maps[1], (b.a1_m2 - b.a2_m2) * xdot_m_s)
        dp3 = full_open_dp_pa(self.maps[2], b.a2_m2 * xdot_m_s)
        p1_max = b.p_supply_pa - dp2
        return p1_max * (b.a1_m2 - b.a2_m2) - b.a2_m2 * dp3

    def _lsrr_margin_pa(self, p_l_req_n: float, xdot_m_s: float) -> float:
        """Head pressure left over in LSRR to push the rod inflow through valve 3 (Pa)."""
        b = self.boom
        p1 = (p_l_req_n + b.p0_pa * b.a2_m2) / b.a1_m2
        dp3 = full_open_dp_pa(self.maps[2], b.a2_m2 * abs(xdot_m_s))
        return p1 - b.p0_pa - dp3

    def select(
        self,
        t_s: float,
        qd_dot_rad_s: float,
        dxdq_m: float,
        p_l_req_n: float,
        z1_rad: float,
        qdot_rad_s: float,
    ) -> Mode:
        """Mode for this sample, from the reference velocity and the predicted load force.

        ``p_l_req_n`` is the load force the desired motion needs under the current estimates.
        """
        p = self.p
        moving = abs(qd_dot_rad_s) > p.v_moving_rad_s
        if not moving:
            # dwell: regeneration has nothing to save without motion, so HSRE hands over to SE
            # (the rod returns to P0 under the off-side regulator); otherwise keep the last
            # motion mode (both flow signs are covered in every mode) and lock the load with
            # all valves closed once the error has settled.
            if self.mode == Mode.HSRE:
                self._switch(Mode.SE, t_s)
            small = (
                p.hold_tol_rad > 0.0
                and abs(z1_rad) < p.hold_tol_rad
                and abs(qdot_rad_s) < p.hold_vel_rad_s
            )
            if self.mode == Mode.HOLD:
                if abs(z1_rad) > 2.0 * p.hold_tol_rad:
                    self._switch(
                        self.last_motion_mode if self.last_motion_mode != Mode.HOLD else Mode.SE,
                        t_s,
                    )
                    self._still_since_s = None
                return self.mode
            if small:
                if self._still_since_s is None:
                    self._still_since_s = t_s
                elif t_s - self._still_since_s >= p.hold_settle_s:
                    self._switch(Mode.HOLD, t_s)
            else:
                self._still_since_s = None
            return self.mode
        self._still_since_s = None
        extending = qd_dot_rad_s > 0.0
        xdot = dxdq_m * qd_dot_rad_s
        if extending:
            want = Mode.SE
            if not self.standard_only:
                cap = self._hsre_capacity_n(xdot)
                margin = p.leave_margin if self.mode == Mode.HSRE else p.enter_margin
                if p_l_req_n <= margin * cap:
                    want = Mode.HSRE
        else:
            want = Mode.SR
            if not self.standard_only:
                m = self._lsrr_margin_pa(p_l_req_n, xdot)
                need = 0.0 if self.mode == Mode.LSRR else 0.2 * self.boom.p0_pa
                if m > need:
                    want = Mode.LSRR
        if want != self.mode:
            same_direction = (self.mode in (Mode.SE, Mode.HSRE)) == extending
            if (
                self.mode == Mode.HOLD
                or not same_direction
                or t_s - self.last_switch_s >= p.min_dwell_s
            ):
                self._switch(want, t_s)
        return self.mode

    def _switch(self, mode: Mode, t_s: float) -> None:
        if mode != self.mode:
            self.mode = mode
            self.last_switch_s = t_s
            if mode != Mode.HOLD:
                self.last_motion_mode = mode


def allocate(
    mode: Mode,
    q1m_m3_s: float,
    q2m_m3_s: float,
    p1_pa: float,
    p2_pa: float,
    boom: BoomParams,
    maps: tuple[FlowMap, ...],
    gain: tuple[float, ...] | None = None,
) -> list[float]:
    """Five valve commands (%) that deliver the desired chamber flows under ``mode``.

    ``q1m_m3_s`` is the desired flow into the head, ``q2m_m3_s`` the desired flow out of the rod
    (the signs of eq. 3). Each valve flow is turned into a command by the inverse catalogue map
    at the measured pressure drop; within a mode a chamber flow of the opposite sign uses that
    chamber's other valve (SPEC §5.1). In HSRE valve 3 is fully open and ``q2m_m3_s`` is ignored
    (the rod follows the head). ``gain`` (1 + ĉ_i per valve) scales the catalogue maps when
    the controller estimates each valve's gain error.
    """
    if gain is not None:
        return _allocate_scaled(mode, q1m_m3_s, q2m_m3_s, p1_pa, p2_pa, boom, maps, gain)
    u = [0.0, 0.0, 0.0, 0.0, 0.0]
    if mode == Mode.HOLD:
        return u
    ps, pr = boom.p_supply_pa, boom.p_tank_pa
    qv3 = 0.0
    if mode == Mode.HSRE:
        u[2] = 100.0
        qv3 = maps[2].flow_scalar(p1_pa - p2_pa, 100.0)
    elif mode == Mode.LSRR and q2m_m3_s < 0.0 and p1_pa > p2_pa:
        # the rod inflow comes from the head through the cross-port valve
        qv3 = -q2m_m3_s
        u[2] = maps[2].command_for_flow_scalar(qv3, p1_pa - p2_pa)
        qv3 = maps[2].flow_scalar(p1_pa - p2_pa, u[2])
    else:
        # rod side by valves 5 (out) and 4 (in)
        if q2m_m3_s >= 0.0:
            u[4] = maps[4].command_for_flow_scalar(q2m_m3_s, p2_pa - pr)
        else:
            u[3] = maps[3].command_for_flow_scalar(-q2m_m3_s, ps - p2_pa)
    # head side: Qv2 − Qv1 = Q1M + Qv3
    r = q1m_m3_s + qv3
    if r >= 0.0:
        u[1] = maps[1].command_for_flow_scalar(r, ps - p1_pa)
    else:
        u[0] = maps[0].command_for_flow_scalar(-r, p1_pa - pr)
    return u


class _ScaledMap:
    """A catalogue map scaled by an estimated gain: Q = k · f_m(ΔP, u)."""

    def __init__(self, fm: FlowMap, k: float) -> None:
        self.fm, self.k = fm, k

    def flow_scalar(self, dp_pa: float, u_pct: float) -> float:
        return self.k * self.fm.flow_scalar(dp_pa, u_pct)

    def command_for_flow_scalar(self, q_m3_s: float, dp_pa: float) -> float:
        return self.fm.command_for_flow_scalar(q_m3_s / self.k, dp_pa)


def _allocate_scaled(
    mode: Mode,
    q1m: float,
    q2m: float,
    p1: float,
    p2: float,
    boom: BoomParams,
    maps: tuple[FlowMap, ...],
    gain: tuple[float, ...],
) -> list[float]:
    scaled = tuple(_ScaledMap(fm, k) for fm, k in zip(maps, gain))
    return allocate(mode, q1m, q2m, p1, p2, boom, scaled)  # type: ignore[arg-type]
