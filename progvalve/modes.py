"""Task level: working-mode selection and valve allocation (docs/model/modes.md, §Working modes).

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
drops, with hysteresis and a minimum dwell so that modes do not chatter. What a mode can
deliver is computed from the full-open pressure drop of its valves, the root of
f_m(ΔP, 100 %) = Q (:func:`progvalve.flowmap.full_open_dp`).

The selection and the allocation are kernels (:mod:`progvalve.jit`); the selector's memory is a
float vector with the columns :data:`MODE_STATE`. :class:`ModeSelector` and :func:`allocate`
are their entry points for Python callers.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from progvalve.boom import BoomParams
from progvalve.flowmap import (
    FlowMap,
    MapBank,
    command_for_flow,
    flow,
    full_open_dp,
    map_bank,
)
from progvalve.jit import inlined_kernel, kernel
from progvalve.records import index, to_record

FloatArray = NDArray[np.float64]


class Mode(enum.IntEnum):
    """Working modes; the integer is the value logged in the ``mode`` series."""

    HOLD = 0
    SE = 1
    HSRE = 2
    SR = 3
    LSRR = 4


MODE_LABELS = {m.value: m.name for m in Mode}
HOLD, SE, HSRE, SR, LSRR = (int(m) for m in Mode)
"""The modes as plain integers, as the kernels compare them."""

MODE_STATE = index(
    (
        "mode",
        "last_switch_s",
        "has_still",
        "still_since_s",
        "last_motion",
        "dp2_full_pa",
        "dp3_full_pa",
        "head_side",
        "rod_side",
        "head_last",
        "rod_last",
        "rod_rising",
    ),
    "ModeStateColumns",
)
"""Columns of the selector's memory: current mode, time of the last switch, whether and since
when the motion has been still (for HOLD), the last motion mode, and the last full-open
pressure drops of valves 2 and 3 (where the next sample's root search starts)."""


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
    p2_ref_rate_bar_s: float = 600.0
    """Rate at which the off-side set-point returns to P0 after regeneration (bar/s): fast
    enough that, leaving HSRE under a heavy load, the rod's pressure does not hold the head's
    supply valve wide open (docs/model/controller.md, §Off-side pressure regulator)."""
    hold_settle_s: float = 0.05
    """... for this long; leave hold when |z1| exceeds twice the tolerance. 0 disables hold."""
    flow_band_lpm: float = 0.3
    """A chamber's metering passes from one of its valves to the other only once the desired
    flow exceeds this the other way (docs/model/modes.md, §Allocation); 0 switches at zero."""
    preview_s: float = 0.2
    """How far ahead the task level reads the reference: a move about to start is prepared at
    rest (docs/model/modes.md, §Selection)."""
    hsre_join_dp_pa: float = 0.0
    """When positive, HSRE joins the chambers only once the rod's pressure is within this of
    the head's: until then the rod is raised to it in SE, at rest before the move where the
    preview allows it, so that opening valve 3 does not drop the head's pressure under the
    load. 0 (the default) joins at once: raising the rod costs pump energy at rest and, before
    the estimates have learnt the valves, lets the boom sag while the head's valve follows
    (docs/model/modes.md, §Selection)."""
    bumpless_s: float = 0.1
    """Leaving HOLD, the force error the held pressures had is faded out over this time
    constant rather than acted on at once (docs/model/controller.md, §Leaving hold)."""
    rod_min_fraction: float = 0.3
    """In LSRR the rod is fed from the head through valve 3: where the head's pressure cannot
    hold the rod at P0, the rod is held at what it can, down to this fraction of P0
    (docs/model/modes.md, §Selection)."""
    park_valves: bool = True
    """A chamber's metering valve waits below its cracking point, by the shift bound and half
    the datasheet's play, while it passes no flow (docs/model/modes.md, §Allocation)."""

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


def new_mode_state() -> FloatArray:
    """The selector's memory at the start of a run: HOLD, never switched."""
    ms = np.zeros(len(MODE_STATE))
    ms[MODE_STATE.mode] = HOLD
    ms[MODE_STATE.last_switch_s] = -math.inf
    ms[MODE_STATE.last_motion] = HOLD
    return ms


# -- kernels ----------------------------------------------------------------------------------


@inlined_kernel
def hsre_capacity_n(b: Any, m: MapBank, ms: FloatArray, xdot_m_s: float) -> float:
    """Largest load force P_L that HSRE can hold while extending at ``xdot_m_s``.

    The head is fed through valve 2 with (A1 − A2)ẋ and the rod regenerates A2 ẋ through
    valve 3, both fully open: P_L ≤ (P_s − ΔP2)(A1 − A2) − A2 ΔP3.
    """
    dp2 = full_open_dp(m, 1, (b.a1_m2 - b.a2_m2) * xdot_m_s, ms[MODE_STATE.dp2_full_pa])
    dp3 = full_open_dp(m, 2, b.a2_m2 * xdot_m_s, ms[MODE_STATE.dp3_full_pa])
    ms[MODE_STATE.dp2_full_pa] = dp2
    ms[MODE_STATE.dp3_full_pa] = dp3
    p1_max = b.p_supply_pa - dp2
    cap: float = p1_max * (b.a1_m2 - b.a2_m2) - b.a2_m2 * dp3
    return cap


@inlined_kernel
def lsrr_rod_pa(b: Any, m: MapBank, ms: FloatArray, p_l_req_n: float, xdot_m_s: float) -> float:
    """Highest rod pressure LSRR can hold while the head, loaded with ``p_l_req_n``, pushes the
    rod's inflow A2|ẋ| through valve 3 fully open (Pa): P1 A1 − P2 A2 = P_L with
    P2 = P1 − ΔP3 gives P2 = (P_L − ΔP3 A1)/(A1 − A2)."""
    dp3 = full_open_dp(m, 2, b.a2_m2 * abs(xdot_m_s), ms[MODE_STATE.dp3_full_pa])
    ms[MODE_STATE.dp3_full_pa] = dp3
    p2: float = (p_l_req_n - dp3 * b.a1_m2) / (b.a1_m2 - b.a2_m2)
    return p2


@kernel
def switch_mode(ms: FloatArray, mode: int, t_s: float) -> None:
    """Enter ``mode`` at ``t_s`` (no-op if already in it); remembers the last motion mode."""
    if mode != ms[MODE_STATE.mode]:
        ms[MODE_STATE.mode] = mode
        ms[MODE_STATE.last_switch_s] = t_s
        if mode != HOLD:
            ms[MODE_STATE.last_motion] = mode


@inlined_kernel
def select_mode(
    task: Any,
    standard_only: bool,
    b: Any,
    m: MapBank,
    ms: FloatArray,
    t_s: float,
    qd_dot_rad_s: float,
    dxdq_m: float,
    p_l_req_n: float,
    z1_rad: float,
    qdot_rad_s: float,
    qd_dot_ahead_rad_s: float,
    dp3_pa: float,
) -> int:
    """Mode for this sample, from the reference velocity and the predicted load force.

    ``p_l_req_n`` is the load force the desired motion needs under the current estimates;
    ``qd_dot_ahead_rad_s`` the reference velocity ``task.preview_s`` ahead; ``dp3_pa`` the
    measured P1 − P2; ``task`` the record of :class:`ModeParams`; ``ms`` the memory
    (:data:`MODE_STATE`; ``rod_rising`` is 1 while HSRE waits for the rod's pressure).
    """
    mode = int(ms[MODE_STATE.mode])
    ms[MODE_STATE.rod_rising] = 0.0
    moving = abs(qd_dot_rad_s) > task.v_moving_rad_s
    if (
        not moving
        and not standard_only
        and qd_dot_ahead_rad_s > task.v_moving_rad_s
        and mode in (HOLD, SE)
        and task.hsre_join_dp_pa > 0.0
        and dp3_pa > task.hsre_join_dp_pa
    ):
        # an extension is about to start: join the chambers for HSRE at rest, raising the rod
        # to the head's pressure in SE first
        cap = hsre_capacity_n(b, m, ms, dxdq_m * qd_dot_ahead_rad_s)
        if p_l_req_n <= task.enter_margin * cap:
            switch_mode(ms, SE, t_s)
            ms[MODE_STATE.has_still] = 0.0
            ms[MODE_STATE.rod_rising] = 1.0
            return SE
    if not moving:
        # dwell: regeneration has nothing to save without motion, so HSRE hands over to SE
        # (the rod returns to P0 under the off-side regulator); otherwise keep the last
        # motion mode (both flow signs are covered in every mode) and lock the load with
        # all valves closed once the error has settled.
        if mode == HSRE:
            switch_mode(ms, SE, t_s)
            mode = SE
        small = (
            task.hold_tol_rad > 0.0
            and task.hold_settle_s > 0.0
            and abs(z1_rad) < task.hold_tol_rad
            and abs(qdot_rad_s) < task.hold_vel_rad_s
        )
        if mode == HOLD:
            if abs(z1_rad) > 2.0 * task.hold_tol_rad:
                last = int(ms[MODE_STATE.last_motion])
                switch_mode(ms, last if last != HOLD else SE, t_s)
                ms[MODE_STATE.has_still] = 0.0
            return int(ms[MODE_STATE.mode])
        if small:
            if ms[MODE_STATE.has_still] == 0.0:
                ms[MODE_STATE.has_still] = 1.0
                ms[MODE_STATE.still_since_s] = t_s
            elif t_s - ms[MODE_STATE.still_since_s] >= task.hold_settle_s:
                switch_mode(ms, HOLD, t_s)
        else:
            ms[MODE_STATE.has_still] = 0.0
        return int(ms[MODE_STATE.mode])
    ms[MODE_STATE.has_still] = 0.0
    extending = qd_dot_rad_s > 0.0
    xdot = dxdq_m * qd_dot_rad_s
    if extending:
        want = SE
        if not standard_only:
            cap = hsre_capacity_n(b, m, ms, xdot)
            margin = task.leave_margin if mode == HSRE else task.enter_margin
            if p_l_req_n <= margin * cap:
                want = HSRE
    else:
        want = SR
        if not standard_only:
            # LSRR while the head can hold the rod at least at its lowest set-point
            margin_pa = lsrr_rod_pa(b, m, ms, p_l_req_n, xdot) - task.rod_min_fraction * b.p0_pa
            need = 0.0 if mode == LSRR else 0.2 * b.p0_pa
            if margin_pa > need:
                want = LSRR
    if want == HSRE and mode != HSRE:
        if task.hsre_join_dp_pa > 0.0 and dp3_pa > task.hsre_join_dp_pa:
            # raise the rod to the head's pressure first, in SE
            want = SE
            ms[MODE_STATE.rod_rising] = 1.0
        elif mode == SE:
            switch_mode(ms, HSRE, t_s)  # the rod has been raised for it
            return HSRE
    if want != mode:
        same_direction = (mode in (SE, HSRE)) == extending
        if (
            mode == HOLD
            or not same_direction
            or t_s - ms[MODE_STATE.last_switch_s] >= task.min_dwell_s
        ):
            switch_mode(ms, want, t_s)
    return int(ms[MODE_STATE.mode])


@kernel
def chamber_side(ms: FloatArray, col: int, last: int, flow_m3_s: float, band_m3_s: float) -> float:
    """Which of a chamber's two valves meters its flow: +1 the one for a positive flow, −1 the
    other, 0 neither (kept in ``ms[col]``, the last one to meter in ``ms[last]``).

    A valve starts metering once the desired flow ``flow_m3_s`` of its sign exceeds
    ``band_m3_s`` and stops once that flow has fallen to zero: a desired flow that dithers
    about zero neither opens the valves in turn nor opens and closes one.
    """
    side: float = ms[col]
    if (side > 0.0 and flow_m3_s <= 0.0) or (side < 0.0 and flow_m3_s >= 0.0):
        side = 0.0
    if side == 0.0:
        if flow_m3_s > band_m3_s:
            side = 1.0
        elif flow_m3_s < -band_m3_s:
            side = -1.0
    ms[col] = side
    if side != 0.0:
        ms[last] = side
    return side


class ValveBelief(NamedTuple):
    """What the allocation believes of the five valves (each an array of 5)."""

    gain: FloatArray
    """1 + ĝ_i: the valve's flow over the catalogue's (1 = the catalogue)."""
    shift: FloatArray
    """ŝ_i, %: how much later than the catalogue the valve opens (0 = the catalogue)."""
    park: FloatArray
    """Command, %, at which a chamber's metering valve waits while it passes no flow: below
    its cracking point by the shift bound and half the play, so it stays closed whatever its
    true shift, and opens with a small step instead of one from 0 %."""


def new_valve_belief(park_pct: FloatArray | None = None) -> ValveBelief:
    """The catalogue's valves (no parking unless ``park_pct`` is given)."""
    park = np.zeros(5) if park_pct is None else np.asarray(park_pct, dtype=np.float64).copy()
    return ValveBelief(gain=np.ones(5), shift=np.zeros(5), park=park)


@kernel
def valve_command(m: MapBank, i: int, q_m3_s: float, dp_pa: float, belief: ValveBelief) -> float:
    """Command (%) at which valve i passes ``q_m3_s`` at ``dp_pa`` if its flow is
    ``gain[i]``·f_m(ΔP, u − ``shift[i]``): the inverse map (:func:`command_for_flow`) of the
    flow over the gain, shifted; where it would stay closed, its parking command."""
    u: float = command_for_flow(m, i, q_m3_s / belief.gain[i], dp_pa)
    if u > 0.0:
        return min(max(u + belief.shift[i], belief.park[i]), 100.0)
    park: float = belief.park[i]
    return park


@inlined_kernel
def allocate_commands(
    mode: int,
    q1m_m3_s: float,
    q2m_m3_s: float,
    p1_pa: float,
    p2_pa: float,
    b: Any,
    m: MapBank,
    belief: ValveBelief,
    ms: FloatArray,
    band_m3_s: float,
    u: FloatArray,
) -> None:
    """Five valve commands ``u`` (%) that deliver the desired chamber flows under ``mode``.

    ``q1m_m3_s`` is the desired flow into the head, ``q2m_m3_s`` the desired flow out of the rod
    (the signs of eq. 3). Each valve flow is turned into a command by the inverse map of
    ``gain[i]``·f_m(ΔP, u − ``shift[i]``) at the measured pressure drop
    (:func:`valve_command`, with the valves as ``belief`` has them; gain 1 and shift 0 = the
    catalogue); within a mode a chamber flow of the opposite sign uses that chamber's other
    valve. In HSRE valve 3 is fully open and passes the rod's outflow ``q2m_m3_s`` into the head.

    Each chamber's metering passes from one of its valves to the other only once its desired
    flow exceeds ``band_m3_s`` the other way (:func:`chamber_side`, the selector's memory
    ``ms``): a desired flow that dithers about zero leaves the other valve closed instead of
    opening each valve to its cracking point in turn. The metering valve of each chamber waits
    at its parking command while it passes nothing; the other is closed (0 %).
    """
    for i in range(5):
        u[i] = 0.0
    if mode == HOLD:
        ms[MODE_STATE.head_side] = 0.0
        ms[MODE_STATE.rod_side] = 0.0
        ms[MODE_STATE.head_last] = 0.0
        ms[MODE_STATE.rod_last] = 0.0
        return
    ps, pr = b.p_supply_pa, b.p_tank_pa
    qv3 = 0.0
    if mode == HSRE:
        # valve 3 fully open passes the rod's outflow Q2M into the head
        u[2] = 100.0
        qv3 = -q2m_m3_s
        ms[MODE_STATE.rod_side] = 0.0
    else:
        # rod side: out by valve 5, in by valve 4, or in LSRR from the head by valve 3
        side = chamber_side(ms, MODE_STATE.rod_side, MODE_STATE.rod_last, q2m_m3_s, band_m3_s)
        q = q2m_m3_s if side != 0.0 else 0.0
        if ms[MODE_STATE.rod_last] > 0.0:
            u[4] = valve_command(m, 4, max(q, 0.0), p2_pa - pr, belief)
        elif mode == LSRR and p1_pa > p2_pa:
            # the rod inflow comes from the head through the cross-port valve
            u[2] = valve_command(m, 2, max(-q, 0.0), p1_pa - p2_pa, belief)
            qv3 = belief.gain[2] * flow(m, 2, p1_pa - p2_pa, u[2] - belief.shift[2])
        elif ms[MODE_STATE.rod_last] < 0.0:
            u[3] = valve_command(m, 3, max(-q, 0.0), ps - p2_pa, belief)
    # head side: Qv2 − Qv1 = Q1M + Qv3, in by valve 2, out by valve 1
    r = q1m_m3_s + qv3
    side = chamber_side(ms, MODE_STATE.head_side, MODE_STATE.head_last, r, band_m3_s)
    q = r if side != 0.0 else 0.0
    if ms[MODE_STATE.head_last] > 0.0:
        u[1] = valve_command(m, 1, max(q, 0.0), ps - p1_pa, belief)
    elif ms[MODE_STATE.head_last] < 0.0:
        u[0] = valve_command(m, 0, max(-q, 0.0), p1_pa - pr, belief)


# -- entry points for Python callers ------------------------------------------------------


def full_open_dp_pa(fm: FlowMap, q_m3_s: float) -> float:
    """Pressure drop at which the fully open valve passes ``q_m3_s`` (:func:`full_open_dp`)."""
    return fm.full_open_dp_pa(q_m3_s)


class ModeSelector:
    """The task-level state machine (the kernel :func:`select_mode` with its memory).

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
        self.state = new_mode_state()
        self._task = to_record(self.p)
        self._bank = map_bank(maps)

    @property
    def mode(self) -> Mode:
        return Mode(int(self.state[MODE_STATE.mode]))

    def select(
        self,
        t_s: float,
        qd_dot_rad_s: float,
        dxdq_m: float,
        p_l_req_n: float,
        z1_rad: float,
        qdot_rad_s: float,
        qd_dot_ahead_rad_s: float = 0.0,
        dp3_pa: float = 0.0,
    ) -> Mode:
        """Mode for this sample (see :func:`select_mode`): ``qd_dot_ahead_rad_s`` is the
        reference velocity ``preview_s`` ahead, ``dp3_pa`` the measured P1 − P2."""
        return Mode(
            select_mode(
                self._task,
                self.standard_only,
                self.boom.record,
                self._bank,
                self.state,
                float(t_s),
                float(qd_dot_rad_s),
                float(dxdq_m),
                float(p_l_req_n),
                float(z1_rad),
                float(qdot_rad_s),
                float(qd_dot_ahead_rad_s),
                float(dp3_pa),
            )
        )


def allocate(
    mode: Mode,
    q1m_m3_s: float,
    q2m_m3_s: float,
    p1_pa: float,
    p2_pa: float,
    boom: BoomParams,
    maps: tuple[FlowMap, ...],
    gain: tuple[float, ...] | None = None,
    shift: tuple[float, ...] | None = None,
    state: FloatArray | None = None,
    band_m3_s: float = 0.0,
) -> list[float]:
    """Five valve commands (%) for the chamber flows under ``mode`` (:func:`allocate_commands`).

    ``gain`` (1 + ĉ_i per valve) scales the catalogue maps when the controller estimates each
    valve's gain error; ``state`` is the selector's memory (:data:`MODE_STATE`, which valve of
    each chamber meters: a fresh one by default) and ``band_m3_s`` the flow beyond which a
    chamber's metering passes to its other valve.
    """
    u = np.zeros(5)
    belief = new_valve_belief()
    if gain is not None:
        belief.gain[:] = gain
    if shift is not None:
        belief.shift[:] = shift
    ms = new_mode_state() if state is None else state
    allocate_commands(
        int(mode),
        float(q1m_m3_s),
        float(q2m_m3_s),
        float(p1_pa),
        float(p2_pa),
        boom.record,
        map_bank(maps),
        belief,
        ms,
        float(band_m3_s),
        u,
    )
    return [float(x) for x in u]
