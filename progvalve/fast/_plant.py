"""Compiled plant: kinematics, true valves and the boom derivative (SPEC §2-3, paper eq. 1-3).

Ports of :func:`progvalve.boom.kinematics`, :func:`progvalve.boom.boom_derivative`,
:class:`progvalve.valves.TrueValveBank`, ``_Run._deriv`` and the RK4 step of ``_Run.run``
(:mod:`progvalve.sim`), with the same floating-point operations in the same order. ``p``,
``m`` and ``s`` point at the run's ``par``, ``maps`` and ``state`` (:mod:`.layout`).

Two shortcuts keep the results identical: the sinusoidal disturbance is skipped when its
amplitude is 0 (it would add ±0.0), and so is the payload gravity term without payload.
"""

from __future__ import annotations

import math

from progvalve.fast._flowmap import hold_command, true_flow
from progvalve.fast._jit import Ptr, kernel
from progvalve.fast.layout import (
    O_U,
    P_A1,
    P_A2,
    P_A2_PLUS_B2,
    P_AB,
    P_ALPHA0,
    P_BETA,
    P_DF,
    P_DIST,
    P_DIST_AMP,
    P_DIST_OMEGA,
    P_GC_PHASE,
    P_H,
    P_H_OVER_6,
    P_HALF_H,
    P_HALF_PLAY,
    P_INERTIA,
    P_LAG,
    P_LAG_DECAY,
    P_LE,
    P_LG_PHASE,
    P_MAP_ROW,
    P_MGR,
    P_OFFSET1,
    P_OFFSET2,
    P_PAYLOAD_G,
    P_PR,
    P_PS,
    P_Q_MAX,
    P_Q_MIN,
    P_SHIFT,
    P_STROKE,
    P_SUBSTEPS,
    P_TWO_AB,
    P_VH1,
    P_VH2,
    P_X_MIN,
    S_U_EFF,
    S_U_PLAY,
)


@kernel
def kinematics(p: Ptr, q: float) -> tuple[float, float, float, float]:
    """∂x/∂q, ∂²x/∂q², V1, V2 at joint angle ``q`` (SPEC §2; piston clipped to the stroke)."""
    th = q + p[P_ALPHA0]
    ab = p[P_AB]
    cos_th = math.cos(th)
    x = math.sqrt(p[P_A2_PLUS_B2] - p[P_TWO_AB] * cos_th)
    dxdq = ab * math.sin(th) / x
    d2xdq2 = ab * cos_th / x - dxdq * dxdq / x
    s = x - p[P_X_MIN]
    s = 0.0 if s < 0.0 else s  # min(max(x − x_min, 0), L_s) as Python evaluates it
    stroke = p[P_STROKE]
    s = stroke if stroke < s else s
    return dxdq, d2xdq2, p[P_VH1] + p[P_A1] * s, p[P_VH2] + p[P_A2] * (stroke - s)


@kernel
def arm_gravity(p: Ptr, q: float) -> float:
    """G_c(q) = m g r cos(q − phase), N·m (SPEC §2)."""
    return p[P_MGR] * math.cos(q - p[P_GC_PHASE])


@kernel
def payload_arm(p: Ptr, q: float) -> float:
    """l_g(q) = l_e cos(q − 0.5), m (SPEC §2)."""
    return p[P_LE] * math.cos(q - p[P_LG_PHASE])


@kernel
def apply_command(p: Ptr, s: Ptr) -> None:
    """Hysteresis play and first-order lag of the five valves for the commands ``s[O_U:]``."""
    for i in range(5):
        h = p[P_HALF_PLAY + i]
        up = s[S_U_PLAY + i]
        u = s[O_U + i]
        if u > up + h:
            up = u - h
        elif u < up - h:
            up = u + h
        s[S_U_PLAY + i] = up
        if p[P_LAG + i] > 0.0:
            # exact response of the lag to a constant input over dt: factor e^(−dt/τ)
            s[S_U_EFF + i] = up + (s[S_U_EFF + i] - up) * p[P_LAG_DECAY + i]
        else:
            s[S_U_EFF + i] = up


@kernel
def hold_valves(p: Ptr, m: Ptr, s: Ptr) -> None:
    """Per valve, the open flag and the K of each ΔP curve at the held u_eff − shift."""
    for i in range(5):
        hold_command(m, int(p[P_MAP_ROW + i]), s[S_U_EFF + i], p[P_SHIFT + i])


@kernel
def derivative(
    p: Ptr, m: Ptr, t: float, q: float, qdot: float, p1: float, p2: float
) -> tuple[float, float, float, float, float, float, float, float]:
    """(q̇, q̈, Ṗ1, Ṗ2) of paper eq. (1)-(3) with the cavitation clamp, plus the flows.

    Returns the four derivatives, then Qv2 and Qv4 (the supply flows) and the chamber flows
    Q1 = Qv2 − Qv1 − Qv3, Q2 = −Qv3 − Qv4 + Qv5 before the configured flow offsets.
    """
    ps, pr = p[P_PS], p[P_PR]
    # signed pressure drops of valves 1..5 (SPEC §2) and their true flows; one call site,
    # so the flow evaluation is compiled into the derivative once
    qv1 = qv2 = qv3 = qv4 = qv5 = 0.0
    for v in range(5):
        if v == 0:
            dp = p1 - pr
        elif v == 1:
            dp = ps - p1
        elif v == 2:
            dp = p1 - p2
        elif v == 3:
            dp = ps - p2
        else:
            dp = p2 - pr
        qv = true_flow(m, int(p[P_MAP_ROW + v]), dp)
        if v == 0:
            qv1 = qv
        elif v == 1:
            qv2 = qv
        elif v == 2:
            qv3 = qv
        elif v == 3:
            qv4 = qv
        else:
            qv5 = qv
    q1_raw = qv2 - qv1 - qv3
    q2_raw = -qv3 - qv4 + qv5
    q1 = q1_raw + p[P_OFFSET1]
    q2 = q2_raw + p[P_OFFSET2]
    torque_nm = p[P_DIST]
    if p[P_DIST_AMP] != 0.0:
        torque_nm = p[P_DIST] + p[P_DIST_AMP] * math.sin(p[P_DIST_OMEGA] * t)
    # eq. (1)-(2)
    dxdq, _, v1, v2 = kinematics(p, q)
    a1, a2 = p[P_A1], p[P_A2]
    p_l = p1 * a1 - p2 * a2
    torque = dxdq * p_l - arm_gravity(p, q)
    if p[P_PAYLOAD_G] != 0.0:
        torque = torque - p[P_PAYLOAD_G] * payload_arm(p, q)
    torque = torque - p[P_DF] * qdot + torque_nm
    qddot = torque / p[P_INERTIA]
    xdot = dxdq * qdot
    beta = p[P_BETA]
    dp1 = beta / v1 * (-a1 * xdot + q1)
    dp2 = beta / v2 * (a2 * xdot - q2)
    # cavitation clamp: a pressure at 0 cannot fall further
    if not (p1 > 0.0 or dp1 > 0.0):
        dp1 = 0.0
    if not (p2 > 0.0 or dp2 > 0.0):
        dp2 = 0.0
    return qdot, qddot, dp1, dp2, qv2, qv4, q1_raw, q2_raw


@kernel
def hold_interval(
    p: Ptr,
    m: Ptr,
    t: float,
    x0: float,
    x1: float,
    x2: float,
    x3: float,
    pump_volume: float,
    energy: float,
) -> tuple[float, float, float, float, float, float, float, float, float]:
    """RK4 over one controller sample with the commands held (SPEC §6), as ``_Run.run``.

    ``plant_substeps`` classic RK4 steps, each followed by the hard end stops at s = 0 and
    s = L_s and the cavitation clamp (SPEC §2); the supply volume and energy are integrated
    by the trapezoidal rule over each substep. Returns the new (q, q̇, P1, P2), the updated
    pump volume and energy, and the valve flows of the first stage (the sample's own flows,
    for the log): Q1 and Q2 before offsets and the supply flow Qv2 + Qv4.
    """
    h, half_h, h_over_6 = p[P_H], p[P_HALF_H], p[P_H_OVER_6]
    ps, q_min, q_max = p[P_PS], p[P_Q_MIN], p[P_Q_MAX]
    log_q1 = log_q2 = log_supply = 0.0
    for j in range(int(p[P_SUBSTEPS])):
        ts = t + j * h
        k1_0, k1_1, k1_2, k1_3, qa2, qa4, q1_raw, q2_raw = derivative(p, m, ts, x0, x1, x2, x3)
        if j == 0:
            log_q1, log_q2, log_supply = q1_raw, q2_raw, qa2 + qa4
        k2_0, k2_1, k2_2, k2_3, _, _, _, _ = derivative(
            p,
            m,
            ts + half_h,
            x0 + half_h * k1_0,
            x1 + half_h * k1_1,
            x2 + half_h * k1_2,
            x3 + half_h * k1_3,
        )
        k3_0, k3_1, k3_2, k3_3, _, _, _, _ = derivative(
            p,
            m,
            ts + half_h,
            x0 + half_h * k2_0,
            x1 + half_h * k2_1,
            x2 + half_h * k2_2,
            x3 + half_h * k2_3,
        )
        k4_0, k4_1, k4_2, k4_3, qb2, qb4, _, _ = derivative(
            p, m, ts + h, x0 + h * k3_0, x1 + h * k3_1, x2 + h * k3_2, x3 + h * k3_3
        )
        x0 = x0 + h_over_6 * (k1_0 + 2.0 * k2_0 + 2.0 * k3_0 + k4_0)
        x1 = x1 + h_over_6 * (k1_1 + 2.0 * k2_1 + 2.0 * k3_1 + k4_1)
        x2 = x2 + h_over_6 * (k1_2 + 2.0 * k2_2 + 2.0 * k3_2 + k4_2)
        x3 = x3 + h_over_6 * (k1_3 + 2.0 * k2_3 + 2.0 * k3_3 + k4_3)
        # supply flow by the trapezoidal rule over the substep
        qs = 0.5 * (qa2 + qa4 + qb2 + qb4)
        pump_volume += qs * h
        energy += ps * qs * h
        # hard end stops at s = 0 and s = L_s, cavitation clamp (SPEC §2)
        if x0 < q_min:
            x0 = q_min
            x1 = 0.0 if x1 < 0.0 else x1
        elif x0 > q_max:
            x0 = q_max
            x1 = 0.0 if x1 > 0.0 else x1
        x2 = 0.0 if x2 < 0.0 else x2
        x3 = 0.0 if x3 < 0.0 else x3
    return x0, x1, x2, x3, pump_volume, energy, log_q1, log_q2, log_supply
