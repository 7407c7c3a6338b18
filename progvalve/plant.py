"""The plant: the boom, its cylinder and the five true valves, as derivative kernels.

:func:`plant_derivative` is ẋ of the plant at (t, x) with the valves' commands held: the
ideal model of docs/model/boom.md (eq. 1-3 with the true valves of docs/model/valves.md), or
on the rig profile :func:`rig_plant_derivative` (docs/model/rig.md: valve lag states, seal
friction, leakage, line reliefs, entrained air, cavitation voids and a supply line fed by a
pressure-compensated pump). :func:`plant_step` is the one integrator step of the project,
classic RK4 or the Rosenbrock-W method ROS2
(docs/model/simulation.md, §Sampling and integration): the simulation loop
(:func:`progvalve.sim.hold_interval`) and the replay of a measured log
(:func:`progvalve.validation.replay_chambers`) both step the plant with it.

The kernels read three records (:mod:`progvalve.records` explains the form): a
:class:`PlantSetup` (what the plant's kernels read and never write), a :class:`ValveHold`
(the valves' state over one held command) and :class:`Stages` (the integrator's scratch).
The state is a float vector with the columns :data:`PLANT_STATE`.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from progvalve.boom import (
    BoomParams,
    arm_gravity_nm_,
    boom_acceleration_from_,
    boom_derivative,
    chamber_flows,
    chamber_net_flows_,
    kinematics_,
    payload_arm_m_,
    valve_pressure_drops_,
    valve_pressure_drops_at_,
)
from progvalve.config import PlantIntegrator, RunConfig
from progvalve.flowmap import MapBank
from progvalve.jit import inlined_kernel, kernel
from progvalve.records import codes, index
from progvalve.units import M3_S_PER_LPM
from progvalve.valves import (
    N_VALVES,
    apply_commands,
    apply_play,
    hold_segments,
    true_flow,
    true_flow_at,
)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

PLANT_STATE = index(
    (
        "q_rad",
        "qdot_rad_s",
        "p1_pa",
        "p2_pa",
        "ps_pa",
        "u1_eff_pct",
        "u2_eff_pct",
        "u3_eff_pct",
        "u4_eff_pct",
        "u5_eff_pct",
        "void1_m3",
        "void2_m3",
    ),
    "PlantStateColumns",
)
"""The integrated plant state: joint angle, velocity and the two chamber pressures (the ideal
profile's state is these four), and on the rig also the supply pressure, the five valves'
openings and the chambers' void volumes (docs/model/rig.md)."""
N_IDEAL_STATES = 4
AUX = index(
    (
        "pump_flow_m3_s",
        "pump_power_w",
        "dxdq_m",
        "v1_m3",
        "v2_m3",
        "torque_nm",
        "g_c_nm",
        "l_g_m",
    ),
    "PlantAuxColumns",
)
"""What one plant evaluation leaves beside ẋ: the rig's pump delivery and hydraulic power, and
the terms of the rig's derivative that depend on the angle, its speed and the time alone
(∂x/∂q, V1, V2, the torque of the disturbance and the friction, G_c(q), l_g(q)), which an
evaluation at the same motion reads back instead (:func:`rig_plant_derivative`)."""
P_ATM_PA = 101325.0
"""Atmospheric pressure: gauge pressures plus this are absolute (the air model)."""
P_VAPOUR_PA = 0.0
"""Gauge pressure of a cavitating chamber: the ideal model's floor (docs/model/rig.md,
§Cavitation)."""
RELIEF_OVERRIDE_PA = 0.5e6
"""Pressure override at which a relief passes the pump's full flow (estimate)."""
INTEGRATOR = codes(PlantIntegrator)
"""The plant's integrators as integer codes (``INTEGRATOR.ros2``, ...)."""
ROS2_GAMMA = 1.0 + 1.0 / math.sqrt(2.0)
"""γ of ROS2 (Verwer, Spee, Blom & Hundsdorfer 1999, eq. 2.3): L-stable for the exact
Jacobian (docs/model/simulation.md, §The ROS2 step)."""
JACOBIAN_COLUMNS = (PLANT_STATE.p1_pa, PLANT_STATE.p2_pa, PLANT_STATE.ps_pa)
"""The states whose columns of ∂f/∂x ROS2 takes by finite differences: the chamber
pressures, and on the rig the supply pressure (docs/model/simulation.md, §Stiffness); every
other column of its matrix J is zero."""
JACOBIAN_REL_STEP = 1.0e-6
JACOBIAN_ABS_STEP_PA = 1.0
"""Finite-difference step of a Jacobian column: 1e-6 of the pressure plus 1 Pa."""


def integrator_code(name: str) -> int:
    """The :data:`INTEGRATOR` code of ``name`` (``"rk4"`` or ``"ros2"``)."""
    code: int = getattr(INTEGRATOR, name)
    return code


class PlantLoads(NamedTuple):
    """What acts on the plant besides the valves, in SI units: the payload, the flow offsets
    added to Q1 and Q2 and the disturbance torque T(t) = T_n + A sin(ω t) of eq. (1)."""

    payload_kg: float
    q1_offset_m3_s: float
    q2_offset_m3_s: float
    torque_nm: float
    torque_amp_nm: float
    torque_omega_rad_s: float

    @classmethod
    def from_config(cls, cfg: RunConfig) -> PlantLoads:
        return cls(
            payload_kg=cfg.payload_kg,
            q1_offset_m3_s=cfg.flow_offset_lpm[0] * M3_S_PER_LPM,
            q2_offset_m3_s=cfg.flow_offset_lpm[1] * M3_S_PER_LPM,
            torque_nm=cfg.disturbance_nm,
            torque_amp_nm=cfg.disturbance_amp_nm,
            torque_omega_rad_s=2.0 * math.pi * cfg.disturbance_freq_hz,
        )


class RigSetup(NamedTuple):
    """The rig plant's numbers, SI (docs/model/rig.md); ``on == 0`` on the ideal profile."""

    on: int
    coulomb_friction_n: float
    friction_velocity_m_s: float
    leakage_m3_s_pa: float
    air_fraction: float
    relief_pa: float
    relief_conductance_m3_s_pa: float
    pump_max_flow_m3_s: float
    compensator_band_pa: float
    supply_volume_m3: float
    line_relief_pa: float

    @classmethod
    def from_config(cls, cfg: RunConfig, boom: BoomParams) -> RigSetup:
        v = cfg.plant.resolved(boom.p_supply_pa)
        q_max = v["pump_max_flow_lpm"] * M3_S_PER_LPM
        return cls(
            on=int(cfg.profile == "rig"),
            coulomb_friction_n=v["coulomb_friction_n"],
            friction_velocity_m_s=v["friction_velocity_m_s"],
            leakage_m3_s_pa=v["leakage_m3_s_pa"],
            air_fraction=v["air_fraction"],
            relief_pa=v["relief_pa"],
            relief_conductance_m3_s_pa=q_max / RELIEF_OVERRIDE_PA,
            pump_max_flow_m3_s=q_max,
            compensator_band_pa=v["compensator_band_pa"],
            supply_volume_m3=v["supply_volume_m3"],
            line_relief_pa=v["line_relief_pa"],
        )


class PlantSetup(NamedTuple):
    """What the plant's kernels read and never write."""

    loads: PlantLoads
    rig: RigSetup
    boom: Any
    """The record of the true machine (:class:`~progvalve.boom.BoomParams`)."""
    maps: MapBank
    """The catalogue maps the true valves are built on."""
    dev: Any
    """The true valves' deviations, a record of arrays (:mod:`progvalve.valves`)."""
    q_min_rad: float
    """The end stops as joint angles (docs/model/boom.md)."""
    q_max_rad: float
    integrator: int
    """The plant's integrator (:data:`INTEGRATOR`)."""
    substeps: int
    """Its steps per controller sample."""


class ValveHold(NamedTuple):
    """The five valves over one held command (:func:`command_valves`)."""

    u_play: FloatArray
    """Commands after the play (hysteresis), %."""
    u_eff: FloatArray
    """Held openings after play and held lag (ideal profile), %."""
    seg_j: IntArray
    """Per valve, the map's command segment of the opening (< 0: closed)."""
    seg_w: FloatArray
    """... and the position within it."""
    kc: FloatArray
    """Per valve, each curve's conductance at the held opening (ideal profile)."""
    seg_i: IntArray
    """Per valve, the last |ΔP| segment (where the next lookup starts)."""


def new_valve_hold(maps: MapBank) -> ValveHold:
    """The valves closed, before the first command."""
    return ValveHold(
        u_play=np.zeros(N_VALVES),
        u_eff=np.zeros(N_VALVES),
        seg_j=np.full(N_VALVES, -1, dtype=np.int64),
        seg_w=np.zeros(N_VALVES),
        kc=np.zeros((N_VALVES, int(maps.n_dp.max()))),
        seg_i=np.zeros(N_VALVES, dtype=np.int64),
    )


class Stages(NamedTuple):
    """Scratch of :func:`plant_step` for a state of ``n`` entries."""

    k: FloatArray
    """(4, n): RK4's stage derivatives k1 … k4; ROS2's f(x_n), k1, k2 and the latest
    evaluation."""
    xs: FloatArray
    """The stage state."""
    qv: FloatArray
    """The valve flows of the latest plant evaluation."""
    aux: FloatArray
    """:data:`AUX` of the latest plant evaluation."""
    qv0: FloatArray
    """The valve flows of the step's first stage (at its start)."""
    aux0: FloatArray
    """:data:`AUX` of the step's first stage."""
    motion: FloatArray
    """(3, 3): a motion imposed on the step, rows at its start, middle and end, columns angle,
    speed and supply pressure (:func:`plant_step`)."""
    jac: FloatArray
    """(3, n): ROS2's Jacobian columns, ∂f/∂x_c for c in :data:`JACOBIAN_COLUMNS`."""
    w: FloatArray
    """(3, 3): scratch of W = I − γhJ restricted to those columns' rows and columns."""
    w_inv: FloatArray
    """(3, 3): its inverse."""
    kc: FloatArray
    """(3,): scratch of :func:`ros2_solve`."""


def new_stages(n_x: int) -> Stages:
    """Scratch of :func:`plant_step` for a state of ``n_x`` entries."""
    nc = len(JACOBIAN_COLUMNS)
    return Stages(
        k=np.zeros((4, n_x)),
        xs=np.zeros(n_x),
        qv=np.zeros(N_VALVES),
        aux=np.zeros(len(AUX)),
        qv0=np.zeros(N_VALVES),
        aux0=np.zeros(len(AUX)),
        motion=np.zeros((3, 3)),
        jac=np.zeros((nc, n_x)),
        w=np.zeros((nc, nc)),
        w_inv=np.zeros((nc, nc)),
        kc=np.zeros(nc),
    )


@kernel
def disturbance_torque_nm(loads: PlantLoads, t_s: float) -> float:
    """T(t) = T_n + A sin(ω t), the disturbance torque of eq. (1)."""
    torque: float = loads.torque_nm
    if loads.torque_amp_nm != 0.0:
        torque = loads.torque_nm + loads.torque_amp_nm * math.sin(loads.torque_omega_rad_s * t_s)
    return torque


@kernel
def relief_flow_m3_s(p_pa: float, crack_pa: float, conductance_m3_s_pa: float) -> float:
    """Flow through a relief valve: linear above its cracking pressure (docs/model/rig.md)."""
    if p_pa > crack_pa:
        q: float = conductance_m3_s_pa * (p_pa - crack_pa)
        return q
    return 0.0


@inlined_kernel
def pump_delivery(rig: RigSetup, p_supply_pa: float, ps_pa: float, aux: FloatArray) -> float:
    """The pressure-compensated pump at supply pressure ``ps_pa`` (docs/model/rig.md,
    §Supply): its delivery and hydraulic power into ``aux`` (:data:`AUX`); returns the
    delivery, m³/s.

    Q_pump = Q_max clip((P_s − p_s)/Δp_c, 0, 1): the compensator's proportional band below
    P_s, and the check valve keeps the delivery >= 0."""
    q_pump: float = rig.pump_max_flow_m3_s * min(
        max((p_supply_pa - ps_pa) / rig.compensator_band_pa, 0.0), 1.0
    )
    aux[AUX.pump_flow_m3_s] = q_pump
    aux[AUX.pump_power_w] = ps_pa * q_pump
    return q_pump


@kernel
def air_bulk_modulus_pa(beta_liquid_pa: float, p_pa: float, air_fraction: float) -> float:
    """Effective bulk modulus of oil with entrained air at gauge pressure ``p_pa``.

    β = β_l (1 + r) / (1 + r β_l / (n p)),  r = α (p_a / p)^(1/n), p absolute, with the
    isothermal index n = 1 (docs/model/rig.md, §Entrained air; Yu, Chen & Lu 1994, after
    Merritt 1967).
    """
    if air_fraction <= 0.0:
        return beta_liquid_pa
    p_abs = max(p_pa, 0.0) + P_ATM_PA
    r = air_fraction * P_ATM_PA / p_abs
    beta: float = beta_liquid_pa * (1.0 + r) / (1.0 + r * beta_liquid_pa / p_abs)
    return beta


@kernel
def chamber_rates(
    rig: RigSetup, beta_liquid_pa: float, p_pa: float, void_m3: float, v_m3: float, net_m3_s: float
) -> tuple[float, float]:
    """(Ṗ, rate of the void volume) of one rig chamber with net inflow ``net_m3_s``.

    Mass-conserving cavitation (docs/model/rig.md, §Cavitation): a chamber at vapour pressure
    that loses volume, or that still holds a void, keeps its pressure and the void takes the
    difference, d(V − V_void)/dt = the liquid's net inflow; otherwise eq. (2) with the
    air-laden bulk modulus and the liquid volume V − V_void.
    """
    if void_m3 > 0.0 or (p_pa <= P_VAPOUR_PA and net_m3_s < 0.0):
        return 0.0, -net_m3_s
    beta = air_bulk_modulus_pa(beta_liquid_pa, p_pa, rig.air_fraction)
    return beta / (v_m3 - void_m3) * net_m3_s, 0.0


@inlined_kernel
def rig_plant_derivative(
    p: PlantSetup, hold: ValveHold, t_s: float, x: FloatArray, dx: FloatArray, qv: FloatArray,
    aux: FloatArray, same_motion: bool,
) -> None:  # fmt: skip
    """ẋ of the rig plant (docs/model/rig.md): the ideal plant's equations with valve lag
    states, seal friction, leakage, line reliefs, entrained air, cavitation voids and a
    supply line fed by a pressure-compensated pump through a check valve.

    The terms of the angle, its speed and the time (kinematics, friction, disturbance,
    gravity) go to ``aux`` (:data:`AUX`); with ``same_motion`` they are read from there
    instead, as the last evaluation left them: for a state that differs from that one's only
    in a pressure, at the same time (ROS2's Jacobian columns, :func:`plant_step`)."""
    P = PLANT_STATE
    loads, rig, b, m, dev = p.loads, p.rig, p.boom, p.maps, p.dev
    seg_j, seg_i, u_play = hold.seg_j, hold.seg_i, hold.u_play
    n_valves = u_play.shape[0]
    U = P.u1_eff_pct
    q, qdot, p1, p2, ps = x[P.q_rad], x[P.qdot_rad_s], x[P.p1_pa], x[P.p2_pa], x[P.ps_pa]
    dps = valve_pressure_drops_at_(b, ps, p1, p2)
    qv[0] = true_flow_at(m, dev, seg_j, seg_i, 0, x[U], dps[0])
    qv[1] = true_flow_at(m, dev, seg_j, seg_i, 1, x[U + 1], dps[1])
    qv[2] = true_flow_at(m, dev, seg_j, seg_i, 2, x[U + 2], dps[2])
    qv[3] = true_flow_at(m, dev, seg_j, seg_i, 3, x[U + 3], dps[3])
    qv[4] = true_flow_at(m, dev, seg_j, seg_i, 4, x[U + 4], dps[4])
    q1, q2 = chamber_flows(qv)
    leak = rig.leakage_m3_s_pa * (p1 - p2)
    k_r = rig.relief_conductance_m3_s_pa
    r1 = relief_flow_m3_s(p1, rig.line_relief_pa, k_r)
    r2 = relief_flow_m3_s(p2, rig.line_relief_pa, k_r)
    A = AUX
    if same_motion:
        dxdq, v1, v2 = aux[A.dxdq_m], aux[A.v1_m3], aux[A.v2_m3]
        torque, g_c, l_g = aux[A.torque_nm], aux[A.g_c_nm], aux[A.l_g_m]
    else:
        _, dxdq, _, v1, v2 = kinematics_(b, q)
        friction_n = rig.coulomb_friction_n * math.tanh(dxdq * qdot / rig.friction_velocity_m_s)
        torque = disturbance_torque_nm(loads, t_s) - dxdq * friction_n
        g_c, l_g = arm_gravity_nm_(b, q), payload_arm_m_(b, q)
        aux[A.dxdq_m], aux[A.v1_m3], aux[A.v2_m3] = dxdq, v1, v2
        aux[A.torque_nm], aux[A.g_c_nm], aux[A.l_g_m] = torque, g_c, l_g
    n1, n2 = chamber_net_flows_(
        b,
        dxdq,
        qdot,
        q1 + loads.q1_offset_m3_s - leak - r1,
        q2 + loads.q2_offset_m3_s - leak + r2,
    )
    dx[P.q_rad] = qdot
    dx[P.qdot_rad_s] = boom_acceleration_from_(
        b, loads.payload_kg, qdot, dxdq, p1, p2, torque, g_c, l_g
    )
    dx[P.p1_pa], dx[P.void1_m3] = chamber_rates(rig, b.beta_e_pa, p1, x[P.void1_m3], v1, n1)
    dx[P.p2_pa], dx[P.void2_m3] = chamber_rates(rig, b.beta_e_pa, p2, x[P.void2_m3], v2, n2)
    # supply line: what the valves return raises ps until the relief opens
    q_pump = pump_delivery(rig, b.p_supply_pa, ps, aux)
    q_out = qv[1] + qv[3] + relief_flow_m3_s(ps, rig.relief_pa, k_r)
    beta_s = air_bulk_modulus_pa(b.beta_e_pa, ps, rig.air_fraction)
    dx[P.ps_pa] = beta_s / rig.supply_volume_m3 * (q_pump - q_out)
    for i in range(n_valves):
        tau = dev.lag_s[i]
        dx[P.u1_eff_pct + i] = (u_play[i] - x[P.u1_eff_pct + i]) / tau if tau > 0.0 else 0.0


@inlined_kernel
def plant_derivative(
    p: PlantSetup, hold: ValveHold, t_s: float, x: FloatArray, dx: FloatArray, qv: FloatArray,
    aux: FloatArray, same_motion: bool,
) -> None:  # fmt: skip
    """ẋ of the plant at (t, x) with the valves' held commands; the valve flows go to ``qv``.

    True valve flows at the pressure drops (docs/model/valves.md), chamber flows of eq. (3)
    plus the flow offsets, eq. (1)-(2) (:func:`~progvalve.boom.boom_derivative`) on the true
    machine ``p.boom``, whose valves are the catalogue maps ``p.maps`` with the deviations
    ``p.dev``. On the rig profile, :func:`rig_plant_derivative` (``same_motion`` and ``aux``
    as there; the ideal plant ignores ``same_motion``).
    """
    if p.rig.on:
        rig_plant_derivative(p, hold, t_s, x, dx, qv, aux, same_motion)
        return
    P = PLANT_STATE
    loads, b, m, dev = p.loads, p.boom, p.maps, p.dev
    seg_j, kc, seg_i = hold.seg_j, hold.kc, hold.seg_i
    dps = valve_pressure_drops_(b, x[P.p1_pa], x[P.p2_pa])
    qv[0] = true_flow(m, dev, seg_j, kc, seg_i, 0, dps[0])
    qv[1] = true_flow(m, dev, seg_j, kc, seg_i, 1, dps[1])
    qv[2] = true_flow(m, dev, seg_j, kc, seg_i, 2, dps[2])
    qv[3] = true_flow(m, dev, seg_j, kc, seg_i, 3, dps[3])
    qv[4] = true_flow(m, dev, seg_j, kc, seg_i, 4, dps[4])
    q1, q2 = chamber_flows(qv)
    d = boom_derivative(
        b,
        loads.payload_kg,
        x[P.q_rad],
        x[P.qdot_rad_s],
        x[P.p1_pa],
        x[P.p2_pa],
        q1 + loads.q1_offset_m3_s,
        q2 + loads.q2_offset_m3_s,
        disturbance_torque_nm(loads, t_s),
    )
    dx[P.q_rad] = d[0]
    dx[P.qdot_rad_s] = d[1]
    dx[P.p1_pa] = d[2]
    dx[P.p2_pa] = d[3]


@kernel
def apply_constraints(q_min_rad: float, q_max_rad: float, x: FloatArray) -> None:
    """Hard end stops at s = 0 and s = L_s and the cavitation clamp (docs/model/boom.md); on
    the rig's longer state also the supply pressure >= 0 and void volumes >= 0."""
    P = PLANT_STATE
    if x[P.q_rad] < q_min_rad:
        x[P.q_rad] = q_min_rad
        x[P.qdot_rad_s] = max(x[P.qdot_rad_s], 0.0)
    elif x[P.q_rad] > q_max_rad:
        x[P.q_rad] = q_max_rad
        x[P.qdot_rad_s] = min(x[P.qdot_rad_s], 0.0)
    x[P.p1_pa] = max(x[P.p1_pa], 0.0)
    x[P.p2_pa] = max(x[P.p2_pa], 0.0)
    if x.shape[0] > N_IDEAL_STATES:
        x[P.ps_pa] = max(x[P.ps_pa], 0.0)
        x[P.void1_m3] = max(x[P.void1_m3], 0.0)
        x[P.void2_m3] = max(x[P.void2_m3], 0.0)


@inlined_kernel
def invert_small(a: FloatArray, inv: FloatArray, n: int) -> None:
    """``inv`` = a⁻¹ of the leading n × n block (n <= 3) by Gauss-Jordan elimination with
    partial pivoting; ``a`` is overwritten."""
    for r in range(n):
        for c in range(n):
            inv[r, c] = 1.0 if r == c else 0.0
    for c in range(n):
        piv = c
        for r in range(c + 1, n):
            if abs(a[r, c]) > abs(a[piv, c]):
                piv = r
        if piv != c:
            for j in range(n):
                a[c, j], a[piv, j] = a[piv, j], a[c, j]
                inv[c, j], inv[piv, j] = inv[piv, j], inv[c, j]
        d = 1.0 / a[c, c]
        for j in range(n):
            a[c, j] *= d
            inv[c, j] *= d
        for r in range(n):
            if r != c:
                f = a[r, c]
                if f != 0.0:
                    for j in range(n):
                        a[r, j] -= f * a[c, j]
                        inv[r, j] -= f * inv[c, j]


@inlined_kernel
def ros2_solve(st: Stages, nc: int, gamma_h: float, b: FloatArray, out: FloatArray) -> None:
    """``out`` = W⁻¹ b with W = I − γhJ and J nonzero in the :data:`JACOBIAN_COLUMNS` only
    (``st.jac``; ``st.w_inv`` is the inverse of W's block on those rows and columns).

    (W k)_C = (I − γh J_CC) k_C = b_C gives k_C = W_CC⁻¹ b_C; every other row reads
    k_r − γh Σ_c J_rc k_c = b_r, a back-substitution
    (docs/model/simulation.md, §The ROS2 step)."""
    C = JACOBIAN_COLUMNS
    kc = st.kc
    for a in range(nc):
        acc = 0.0
        for c in range(nc):
            acc += st.w_inv[a, c] * b[C[c]]
        kc[a] = acc
    for r in range(out.shape[0]):
        acc = b[r]
        for c in range(nc):
            acc += gamma_h * st.jac[c, r] * kc[c]
        out[r] = acc
    for a in range(nc):
        out[C[a]] = kc[a]


@inlined_kernel
def plant_step(
    p: PlantSetup, hold: ValveHold, t0_s: float, t_mid_s: float, t1_s: float, h: float,
    first: bool, last: bool, imposed: bool, x: FloatArray, st: Stages,
) -> None:  # fmt: skip
    """One step of length ``h`` of the plant from (t0, x) with ``p.integrator``, then the
    constraints.

    ``t_mid_s`` and ``t1_s`` are the times of the middle and the end of the step (computed by
    the caller). On return ``st.qv0`` and ``st.aux0`` hold the valve flows and :data:`AUX` at
    the step's start, ``st.qv`` and ``st.aux`` those at its end (RK4: of its last stage).

    RK4: the four stages of classic Runge-Kutta. ROS2
    (docs/model/simulation.md, §The ROS2 step; Verwer, Spee, Blom & Hundsdorfer 1999, eq. 2.3):
    W k1 = f(x_n), W k2 = f(x_n + h k1) − 2 k1, x_n+1 = x_n + h (3/2 k1 + 1/2 k2), with
    W = I − γhJ. ``first``: the step that starts the controller sample evaluates f(x_n) and
    builds J by forward differences of :func:`plant_derivative` in the
    :data:`JACOBIAN_COLUMNS` (a positive diagonal entry set to 0); the sample's later steps
    reuse that J and the f(x_n) that the step before evaluated at its end. ``last``: the
    sample's last step, which evaluates the end only where the totals need it (the ideal
    profile's valve flows; the rig's pump depends on p_s alone, :func:`pump_delivery`).

    With ``imposed`` (RK4 only), the angle, its speed and (on the rig) the supply pressure
    are not integrated but taken from ``st.motion`` (rows at the start, middle and end of the
    step) at every stage and at the end: a replay of a measured motion
    (:mod:`progvalve.validation`).
    """
    P = PLANT_STATE
    n = x.shape[0]
    k, xs, qv, aux, motion = st.k, st.xs, st.qv, st.aux, st.motion
    rk4 = p.integrator == INTEGRATOR.rk4
    nc = 2 + p.rig.on
    gamma_h = ROS2_GAMMA * h
    half_h = 0.5 * h
    # the evaluations of the step, in order: RK4 its four stages; ROS2 (first step of a
    # sample) f(x_n), the nc Jacobian columns, then the second stage and the end
    n_eval = 4
    e0 = 0
    if not rk4:
        n_eval = nc + 3
        if not first:
            # f(x_n) is the previous step's end; J and W⁻¹ are the sample's
            e0 = nc + 1
            for i in range(qv.shape[0]):
                st.qv0[i] = qv[i]
            for i in range(aux.shape[0]):
                st.aux0[i] = aux[i]
            ros2_solve(st, nc, gamma_h, k[0], k[1])
        if last and p.rig.on:
            n_eval = nc + 2
    for e in range(e0, n_eval):
        src = xs
        dst = k[3]
        tt = t0_s
        if rk4:
            dst = k[e]
            if e == 0:
                src = x
            else:
                step = h if e == 3 else half_h
                for i in range(n):
                    xs[i] = x[i] + step * k[e - 1, i]
            row = 0 if e == 0 else (2 if e == 3 else 1)
            if imposed:
                src[P.q_rad] = motion[row, 0]
                src[P.qdot_rad_s] = motion[row, 1]
                if p.rig.on:
                    src[P.ps_pa] = motion[row, 2]
            tt = t0_s if e == 0 else (t1_s if e == 3 else t_mid_s)
        elif e == 0 or e == nc + 2:
            src = x  # f(x_n); the end, f(x_n+1), the next step's f(x_n)
            dst = k[0]
            tt = t0_s if e == 0 else t1_s
        elif e <= nc:
            c = JACOBIAN_COLUMNS[e - 1]
            for i in range(n):
                xs[i] = x[i]
            xs[c] = x[c] + (JACOBIAN_REL_STEP * abs(x[c]) + JACOBIAN_ABS_STEP_PA)
        else:
            for i in range(n):
                xs[i] = x[i] + h * k[1, i]
            tt = t1_s
        # the Jacobian's columns change a pressure only: the motion's terms are f(x_n)'s
        plant_derivative(p, hold, tt, src, dst, qv, aux, not rk4 and 1 <= e <= nc)
        if e == 0:
            for i in range(qv.shape[0]):
                st.qv0[i] = qv[i]
            for i in range(aux.shape[0]):
                st.aux0[i] = aux[i]
        if rk4:
            continue
        if 1 <= e <= nc:
            # column e − 1 of J by a forward difference
            c = JACOBIAN_COLUMNS[e - 1]
            inv_d = 1.0 / (xs[c] - x[c])
            for i in range(n):
                st.jac[e - 1, i] = (k[3, i] - k[0, i]) * inv_d
            # only the damping part of ∂ṗ_c/∂p_c: a growing pressure (the air-laden modulus
            # rising with the pressure near vapour) is left to the explicit part, where it
            # would bring W = I − γhJ near singular (γhλ → 1)
            if st.jac[e - 1, c] > 0.0:
                st.jac[e - 1, c] = 0.0
            if e == nc:
                w = st.w
                for r in range(nc):
                    for q in range(nc):
                        w[r, q] = (1.0 if r == q else 0.0) - gamma_h * st.jac[
                            q, JACOBIAN_COLUMNS[r]
                        ]
                invert_small(w, st.w_inv, nc)
                ros2_solve(st, nc, gamma_h, k[0], k[1])
        elif e == nc + 1:
            for i in range(n):
                k[3, i] = k[3, i] - 2.0 * k[1, i]
            ros2_solve(st, nc, gamma_h, k[3], k[2])
            for i in range(n):
                x[i] = x[i] + h * (1.5 * k[1, i] + 0.5 * k[2, i])
            apply_constraints(p.q_min_rad, p.q_max_rad, x)
            if last and p.rig.on:
                pump_delivery(p.rig, p.boom.p_supply_pa, x[P.ps_pa], aux)
    if rk4:
        h6 = h / 6.0
        for i in range(n):
            x[i] = x[i] + h6 * (k[0, i] + 2.0 * k[1, i] + 2.0 * k[2, i] + k[3, i])
        if imposed:
            x[P.q_rad] = motion[2, 0]
            x[P.qdot_rad_s] = motion[2, 1]
            if p.rig.on:
                x[P.ps_pa] = motion[2, 2]
        apply_constraints(p.q_min_rad, p.q_max_rad, x)


@inlined_kernel
def command_valves(
    p: PlantSetup, u_pct: FloatArray, hold: ValveHold, x: FloatArray, dt_s: float
) -> None:
    """The valves take the commands ``u_pct`` that hold over the next ``dt_s``.

    On the rig the play acts per sample and the lag is a plant state
    (:func:`rig_plant_derivative`), so a valve without lag opens at once; on the ideal profile
    play and held lag give the held openings ``hold.u_eff`` and their map segments
    (:func:`~progvalve.valves.apply_commands`, :func:`~progvalve.valves.hold_segments`).
    Inlined, as :func:`~progvalve.sim.hold_interval`: no copy of ``p`` per sample.
    """
    dev = p.dev
    if p.rig.on:
        apply_play(dev, u_pct, hold.u_play)
        for i in range(hold.u_play.shape[0]):
            if dev.lag_s[i] <= 0.0:
                x[PLANT_STATE.u1_eff_pct + i] = hold.u_play[i]
    else:
        apply_commands(dev, u_pct, hold.u_play, hold.u_eff, dt_s)
        hold_segments(p.maps, dev, hold.u_eff, hold.seg_j, hold.seg_w, hold.kc)


def plant_setup(
    cfg: RunConfig, boom: BoomParams, true_boom: BoomParams, maps: MapBank, dev: Any
) -> PlantSetup:
    """The :class:`PlantSetup` of a run of ``cfg`` on the machine ``true_boom`` (the
    controller's ``boom`` with the rig's mismatch, or ``boom`` itself on the ideal profile)."""
    integrator, substeps = cfg.plant_steps()
    return PlantSetup(
        loads=PlantLoads.from_config(cfg),
        rig=RigSetup.from_config(cfg, boom),
        boom=true_boom.record,
        maps=maps,
        dev=dev,
        q_min_rad=boom.q_min_rad,
        q_max_rad=boom.q_max_rad,
        integrator=integrator_code(integrator),
        substeps=substeps,
    )
