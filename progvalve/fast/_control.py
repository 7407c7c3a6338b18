"""Compiled controllers: trajectory, working modes, ARC/DRC and the PID baseline (SPEC §4-5).

Ports, with the same floating-point operations in the same order, of
:meth:`Trajectory.eval_scalar`, :class:`progvalve.modes.ModeSelector` and
:func:`progvalve.modes.allocate`, :func:`progvalve.arc.load_force_law` and
:meth:`ARCController.step` (paper eq. 7-31), and :meth:`PIDController.step`. The controller's
memory (θ̂, θ̂_Q, the off-side set-point, the mode state machine, the PID integral) and one
sample's output (``O_*``) live in the ``state`` vector: ``p``, ``m``, ``s`` point at the run's
``par``, ``maps`` and ``state`` (:mod:`.layout`).
"""

from __future__ import annotations

import math

import numpy as np

from progvalve.fast._flowmap import command_for_flow, flow, flow_full_open, full_open_dp_bounds
from progvalve.fast._flowmap import full_open_dp as _full_open_dp
from progvalve.fast._jit import Ptr, kernel
from progvalve.fast._plant import arm_gravity, kinematics, payload_arm
from progvalve.fast.layout import (
    MODE_HOLD,
    MODE_HSRE,
    MODE_LSRR,
    MODE_SE,
    MODE_SR,
    O_MODE,
    O_THETA,
    O_THETAQ,
    O_U,
    O_Z1,
    O_Z2,
    O_Z3,
    P_A1,
    P_A1_MINUS_A2,
    P_A1_SQ,
    P_A2,
    P_A2_OVER_A1,
    P_A2_SQ,
    P_BETA,
    P_DELTA,
    P_DELTA_Q,
    P_DF,
    P_DT,
    P_ENTER_MARGIN,
    P_EPS2,
    P_EPS3,
    P_EPS_P,
    P_G,
    P_GAMMA,
    P_GAMMA_Q,
    P_GC_PHASE,
    P_HI,
    P_HOLD_SETTLE,
    P_HOLD_TOL,
    P_HOLD_VEL,
    P_JC,
    P_K1,
    P_K2,
    P_K3,
    P_KP,
    P_KPS_NUM,
    P_LE,
    P_LE2,
    P_LEAVE_MARGIN,
    P_LG_PHASE,
    P_LO,
    P_MAP_ROW,
    P_MIN_DWELL,
    P_NEG_MGR,
    P_P0,
    P_P0_NEED,
    P_P2_REF_RATE,
    P_P2_REF_STEP,
    P_PID_KD,
    P_PID_KFF,
    P_PID_KI,
    P_PID_KP,
    P_PR,
    P_PS,
    P_Q_HI,
    P_Q_LO,
    P_SF2,
    P_STANDARD_ONLY,
    P_THETA0,
    P_THETA_M_SQ,
    P_THM,
    P_TR_CONSTANT,
    P_TR_CYCLE,
    P_TR_HOLD,
    P_TR_N_SEG,
    P_TR_Q_START,
    P_TWO_HOLD_TOL,
    P_V_MOVING,
    S_HAS_STILL,
    S_LAST_MOTION,
    S_LAST_SWITCH,
    S_MODE,
    S_P2_REF,
    S_PID_INTEGRAL,
    S_STILL_SINCE,
    S_THETA,
    S_THETAQ,
)

# -- reference trajectory (SPEC §4) ----------------------------------------------------------


@kernel
def reference(p: Ptr, tr: Ptr, t_s: float) -> tuple[float, float, float, float]:
    """(q_d, q̇_d, q̈_d, q⃛_d) at ``t_s`` from the cycle's cubic segments (eval_scalar).

    ``tr`` points at the segment table, 8 entries per segment (t0, c0, c1, c2, c3, 2c2, 3c3,
    6c3).
    """
    if t_s < 0.0:
        t_s = 0.0
    tau = t_s - p[P_TR_HOLD]
    if tau < 0.0 or p[P_TR_CONSTANT] != 0.0:
        return p[P_TR_Q_START], 0.0, 0.0, 0.0
    tau = np.fmod(tau, p[P_TR_CYCLE])  # C fmod, as math.fmod (exact either way)
    # bisect_right over the segment start times
    lo = 0
    hi = int(p[P_TR_N_SEG])
    while lo < hi:
        mid = (lo + hi) // 2
        if tau < tr[8 * mid]:
            hi = mid
        else:
            lo = mid + 1
    o = 8 * (lo - 1)
    x = tau - tr[o]
    c0, c1, c2, c3 = tr[o + 1], tr[o + 2], tr[o + 3], tr[o + 4]
    d2, d3, e3 = tr[o + 5], tr[o + 6], tr[o + 7]
    return c0 + x * (c1 + x * (c2 + x * c3)), c1 + x * (d2 + x * d3), d2 + x * e3, e3


# -- task level: working modes (SPEC §5.1) ---------------------------------------------------


@kernel
def _switch(s: Ptr, mode: int, t_s: float) -> None:
    if mode != s[S_MODE]:
        s[S_MODE] = mode
        s[S_LAST_SWITCH] = t_s
        if mode != MODE_HOLD:
            s[S_LAST_MOTION] = mode


@kernel
def select_mode(
    p: Ptr,
    m: Ptr,
    s: Ptr,
    t_s: float,
    qd_dot: float,
    dxdq: float,
    p_l_req: float,
    z1: float,
    qdot: float,
) -> int:
    """Mode of this sample: :meth:`ModeSelector.select` (hysteresis, dwell, hold)."""
    mode = int(s[S_MODE])
    moving = abs(qd_dot) > p[P_V_MOVING]
    if not moving:
        # dwell: HSRE hands over to SE; keep the last motion mode, hold once settled
        if mode == MODE_HSRE:
            _switch(s, MODE_SE, t_s)
            mode = MODE_SE
        hold_tol = p[P_HOLD_TOL]
        small = hold_tol > 0.0 and abs(z1) < hold_tol and abs(qdot) < p[P_HOLD_VEL]
        if mode == MODE_HOLD:
            if abs(z1) > p[P_TWO_HOLD_TOL]:
                last = int(s[S_LAST_MOTION])
                _switch(s, last if last != MODE_HOLD else MODE_SE, t_s)
                s[S_HAS_STILL] = 0.0
            return int(s[S_MODE])
        if small:
            if s[S_HAS_STILL] == 0.0:
                s[S_HAS_STILL] = 1.0
                s[S_STILL_SINCE] = t_s
            elif t_s - s[S_STILL_SINCE] >= p[P_HOLD_SETTLE]:
                _switch(s, MODE_HOLD, t_s)
        else:
            s[S_HAS_STILL] = 0.0
        return int(s[S_MODE])
    s[S_HAS_STILL] = 0.0
    extending = qd_dot > 0.0
    xdot = dxdq * qd_dot
    a1, a2, p0 = p[P_A1], p[P_A2], p[P_P0]
    standard_only = p[P_STANDARD_ONLY] != 0.0
    if extending:
        want = MODE_SE
        if not standard_only:
            # largest P_L that HSRE holds at this speed (ModeSelector._hsre_capacity_n):
            # P_L ≤ margin·((P_s − ΔP2)(A1 − A2) − A2 ΔP3), decided on bounds of the two
            # full-open pressure drops where it can be (every operation is monotone in them)
            a12 = p[P_A1_MINUS_A2]
            q2_full = a12 * xdot
            q3_full = a2 * xdot
            lo2, hi2 = full_open_dp_bounds(m, int(p[P_MAP_ROW + 1]), q2_full)
            lo3, hi3 = full_open_dp_bounds(m, int(p[P_MAP_ROW + 2]), q3_full)
            margin = p[P_LEAVE_MARGIN] if mode == MODE_HSRE else p[P_ENTER_MARGIN]
            ps = p[P_PS]
            if p_l_req <= margin * ((ps - hi2) * a12 - a2 * hi3):
                want = MODE_HSRE
            elif not p_l_req > margin * ((ps - lo2) * a12 - a2 * lo3):
                dp2 = _full_open_dp(m, int(p[P_MAP_ROW + 1]), q2_full)
                dp3 = _full_open_dp(m, int(p[P_MAP_ROW + 2]), q3_full)
                p1_max = ps - dp2
                cap = p1_max * a12 - a2 * dp3
                if p_l_req <= margin * cap:
                    want = MODE_HSRE
    else:
        want = MODE_SR
        if not standard_only:
            # head pressure left for the rod inflow through valve 3 (_lsrr_margin_pa),
            # P1 − P0 − ΔP3 > need, decided on bounds of ΔP3 where it can be
            p1 = (p_l_req + p0 * a2) / a1
            q3_full = a2 * abs(xdot)
            lo3, hi3 = full_open_dp_bounds(m, int(p[P_MAP_ROW + 2]), q3_full)
            need = 0.0 if mode == MODE_LSRR else p[P_P0_NEED]
            if p1 - p0 - hi3 > need:
                want = MODE_LSRR
            elif not p1 - p0 - lo3 <= need:
                margin_pa = p1 - p0 - _full_open_dp(m, int(p[P_MAP_ROW + 2]), q3_full)
                if margin_pa > need:
                    want = MODE_LSRR
    if want != mode:
        same_direction = (mode in (MODE_SE, MODE_HSRE)) == extending
        if mode == MODE_HOLD or not same_direction or t_s - s[S_LAST_SWITCH] >= p[P_MIN_DWELL]:
            _switch(s, want, t_s)
    return int(s[S_MODE])


@kernel
def allocate(
    p: Ptr,
    m: Ptr,
    s: Ptr,
    mode: int,
    q1m: float,
    q2m: float,
    p1: float,
    p2: float,
) -> None:
    """Five commands for the chamber flows Q1M, Q2M under ``mode``: modes.allocate."""
    for i in range(5):
        s[O_U + i] = 0.0
    if mode == MODE_HOLD:
        return
    ps, pr = p[P_PS], p[P_PR]
    qv3 = 0.0
    if mode == MODE_HSRE:
        s[O_U + 2] = 100.0
        qv3 = flow_full_open(m, int(p[P_MAP_ROW + 2]), p1 - p2)
    elif mode == MODE_LSRR and q2m < 0.0 and p1 > p2:
        # the rod inflow comes from the head through the cross-port valve
        qv3 = -q2m
        u3 = command_for_flow(m, int(p[P_MAP_ROW + 2]), qv3, p1 - p2)
        s[O_U + 2] = u3
        qv3 = flow(m, int(p[P_MAP_ROW + 2]), p1 - p2, u3)
    elif q2m >= 0.0:
        s[O_U + 4] = command_for_flow(m, int(p[P_MAP_ROW + 4]), q2m, p2 - pr)
    else:
        s[O_U + 3] = command_for_flow(m, int(p[P_MAP_ROW + 3]), -q2m, ps - p2)
    # head side: Qv2 − Qv1 = Q1M + Qv3
    r = q1m + qv3
    if r >= 0.0:
        s[O_U + 1] = command_for_flow(m, int(p[P_MAP_ROW + 1]), r, ps - p1)
    else:
        s[O_U + 0] = command_for_flow(m, int(p[P_MAP_ROW]), -r, p1 - pr)


# -- valve level: ARC (SPEC §5.2-5.4) --------------------------------------------------------


@kernel
def _adapt(th: float, rate: float, lo: float, hi: float, dt_s: float) -> float:
    """One step of θ̂̇ = Proj(Γτ), eq. (7)-(8), then the clamp of arc.adapt_step."""
    if (th >= hi and rate > 0.0) or (th <= lo and rate < 0.0):
        rate = 0.0
    v = th + dt_s * rate
    if lo > v:
        v = lo
    if hi < v:
        v = hi
    return v


@kernel
def load_force_law(
    p: Ptr,
    th1: float,
    th2: float,
    q: float,
    qdot: float,
    qd: float,
    qd_dot: float,
    qd_ddot: float,
    qd_dddot: float,
    jp: float,
    jpp: float,
) -> tuple[float, float, float, float, float, float, float]:
    """P_Ld of eq. (16)-(21) with ∂P_Ld/∂q, ∂P_Ld/∂q̇, ∂P_Ld/∂t: arc.load_force_law.

    Returns (z1, z2, φ21, P_Ld, ∂P_Ld/∂q, ∂P_Ld/∂q̇, ∂P_Ld/∂t).
    """
    k1 = p[P_K1]
    jc, le2, g, df = p[P_JC], p[P_LE2], p[P_G], p[P_DF]
    # reference errors, eq. (16)
    z1 = q - qd
    e_dot = qdot - qd_dot
    z2 = e_dot + k1 * z1
    a_d = qd_ddot - k1 * e_dot - z1  # q̈_r − z1
    # gravity terms
    w = g * payload_arm(p, q) / le2
    w_q = g * (-p[P_LE] * math.sin(q - p[P_LG_PHASE])) / le2
    gc = arm_gravity(p, q)
    gc_q = p[P_NEG_MGR] * math.sin(q - p[P_GC_PHASE])
    # φ21 = ψ(q, q̇, P_Lda) and its partials
    phi21 = (w - th2 + a_d) / th1
    phi21_q = (w_q - 1.0) / th1
    phi21_qd = -k1 / th1
    phi21_t = (qd_dddot + k1 * qd_ddot + qd_dot) / th1
    # adaptive model compensation P_Lda, eq. (18)
    n_a = gc + df * qdot + jc * (phi21 - w)
    p_lda = n_a / jp
    n_a_q = gc_q + jc * (phi21_q - w_q)
    n_a_qd = df + jc * phi21_qd
    n_a_t = jc * phi21_t
    p_lda_q = n_a_q / jp - n_a * jpp / (jp * jp)
    p_lda_qd = n_a_qd / jp
    p_lda_t = n_a_t / jp
    # robust part P_Lds = −(J_c/θ1min)(∂x/∂q)⁻¹ (k2 + k2s) z2, eq. (18), (21)
    theta_m_sq, eps2, delta = p[P_THETA_M_SQ], p[P_EPS2], p[P_DELTA]
    k2s = ((phi21 * phi21 + 1.0) * theta_m_sq + delta * delta) / (2.0 * eps2)
    k2s_scale = phi21 * theta_m_sq / eps2  # ∂k2s/∂φ21
    c = jc / p[P_LO]
    kk = p[P_K2] + k2s
    p_lds = -c * kk * z2 / jp
    z2_t = -qd_ddot - k1 * qd_dot
    p_lds_q = -c * (k2s_scale * phi21_q * z2 + kk * k1) / jp + c * kk * z2 * jpp / (jp * jp)
    p_lds_qd = -c * (k2s_scale * phi21_qd * z2 + kk * 1.0) / jp
    p_lds_t = -c * (k2s_scale * phi21_t * z2 + kk * z2_t) / jp
    return (
        z1,
        z2,
        phi21,
        p_lda + p_lds,
        p_lda_q + p_lds_q,
        p_lda_qd + p_lds_qd,
        p_lda_t + p_lds_t,
    )


@kernel
def arc_step(
    p: Ptr,
    m: Ptr,
    s: Ptr,
    t_s: float,
    q: float,
    qdot: float,
    p1: float,
    p2: float,
    qd: float,
    qd_dot: float,
    qd_ddot: float,
    qd_dddot: float,
) -> None:
    """One ARC/DRC sample: mode, Q2M (eq. 11), P_Ld (eq. 18), Q1M (eq. 27), adaptation (31)."""
    beta = p[P_BETA]
    a1, a2, jc = p[P_A1], p[P_A2], p[P_JC]
    dt_s = p[P_DT]
    jp, jpp, v1, v2 = kinematics(p, q)
    th1 = s[S_THETA]
    th2 = s[S_THETA + 1]
    th3 = s[S_THETA + 2]
    th4 = s[S_THETA + 3]
    z1, z2, phi21, p_ld, ld_q, ld_qd, ld_t = load_force_law(
        p, th1, th2, q, qdot, qd, qd_dot, qd_ddot, qd_dddot, jp, jpp
    )
    p_l = p1 * a1 - p2 * a2
    z3 = p_l - p_ld

    # task level; the required load force matters only while the reference moves
    p_l_req = 0.0
    if abs(qd_dot) > p[P_V_MOVING]:
        # P_Lda at z = 0 under the current estimates (ARCController.required_load_force_n)
        jp_d = kinematics(p, qd)[0]
        w_d = p[P_G] * payload_arm(p, qd) / p[P_LE2]
        psi_d = (w_d - th2 + qd_ddot) / th1
        n_d = arm_gravity(p, qd) + p[P_DF] * qd_dot + jc * (psi_d - w_d)
        p_l_req = n_d / jp_d
    mode = select_mode(p, m, s, t_s, qd_dot, jp, p_l_req, z1, qdot)
    s[O_MODE] = mode
    s[O_Z1] = z1
    s[O_Z2] = z2
    s[O_Z3] = z3
    s[O_THETA] = th1
    s[O_THETA + 1] = th2
    s[O_THETA + 2] = th3
    s[O_THETA + 3] = th4
    if mode == MODE_HOLD:
        for i in range(5):
            s[O_U + i] = 0.0
        s[O_THETAQ] = s[S_THETAQ]
        return

    # off-side: rod pressure regulator, eq. (10)-(14); in HSRE the rod follows the head
    if mode == MODE_HSRE:
        q2m = -flow_full_open(m, int(p[P_MAP_ROW + 2]), p1 - p2)
        s[S_P2_REF] = p2
    else:
        # set-point back to P0 at a bounded rate after HSRE (arc.py); else eq. (11)
        p0 = p[P_P0]
        step = p[P_P2_REF_STEP]
        rate = p[P_P2_REF_RATE]
        p2_ref = s[S_P2_REF]
        p2_ref_dot = 0.0
        if p2_ref > p0 + step:
            p2_ref_dot = -rate
        elif p2_ref < p0 - step:
            p2_ref_dot = rate
        p2_ref = p2_ref + p2_ref_dot * dt_s if p2_ref_dot != 0.0 else p0
        s[S_P2_REF] = p2_ref
        e_p = p2 - p2_ref
        bv2 = beta / v2
        kps = bv2 * bv2 * p[P_KPS_NUM] / (2.0 * p[P_EPS_P])
        thq = s[S_THETAQ]
        q2m = a2 * jp * qdot - thq + v2 / beta * ((p[P_KP] + kps) * e_p - p2_ref_dot)
        tau_q = -bv2 * e_p
        s[S_THETAQ] = _adapt(thq, p[P_GAMMA_Q] * tau_q, p[P_Q_LO], p[P_Q_HI], dt_s)
    s[O_THETAQ] = s[S_THETAQ]

    # working side, step 2: Q1M of eq. (27) with Ṗ_Ldc of eq. (24)-(25)
    g = p[P_G]
    w = g * payload_arm(p, q) / p[P_LE2]
    psi_pl = (jp * p_l - arm_gravity(p, q) - p[P_DF] * qdot) / jc + w
    qddot_hat = th1 * psi_pl + th2 - w
    p_ldc_dot = ld_q * qdot + ld_qd * qddot_hat + ld_t
    sf2 = p[P_SF2]
    phi3_1 = sf2 * jp * z2 / jc - ld_qd * psi_pl
    phi3_2 = -ld_qd
    phi3_3 = beta * a1 / v1
    phi3_4 = beta * a2 / v2
    big_b = beta * (a1 / v1 + a2 / v2) * p[P_DELTA_Q] + abs(ld_qd) * p[P_DELTA]
    h3 = (
        abs(phi3_1) * p[P_THM]
        + abs(phi3_2) * p[P_THM + 1]
        + abs(phi3_3) * p[P_THM + 2]
        + abs(phi3_4) * p[P_THM + 3]
    ) + big_b
    k3s = h3 * h3 / (4.0 * p[P_EPS3] * sf2)
    q1m = (
        -th3
        + v1
        / a1
        * (
            (p[P_A1_SQ] / v1 + p[P_A2_SQ] / v2) * jp * qdot
            - a2 / v2 * (q2m + th4)
            + (p_ldc_dot - sf2 * th1 / jc * jp * z2) / beta
        )
        - v1 / (a1 * beta) * (p[P_K3] + k3s) * z3
    )

    # adaptation, eq. (7) and (31): τ = φ2 z2 + φ3 z3/s_F²
    z3w = z3 / sf2
    tau1 = phi21 * z2 + phi3_1 * z3w
    tau2 = z2 + phi3_2 * z3w
    tau3 = phi3_3 * z3w
    tau4 = phi3_4 * z3w
    gm = P_GAMMA
    s[S_THETA] = _adapt(th1, p[gm] * tau1, p[P_LO], p[P_HI], dt_s)
    s[S_THETA + 1] = _adapt(th2, p[gm + 1] * tau2, p[P_LO + 1], p[P_HI + 1], dt_s)
    s[S_THETA + 2] = _adapt(th3, p[gm + 2] * tau3, p[P_LO + 2], p[P_HI + 2], dt_s)
    s[S_THETA + 3] = _adapt(th4, p[gm + 3] * tau4, p[P_LO + 3], p[P_HI + 3], dt_s)

    allocate(p, m, s, mode, q1m, q2m, p1, p2)


# -- industrial baseline (progvalve.pid) -----------------------------------------------------


@kernel
def pid_step(
    p: Ptr,
    m: Ptr,
    s: Ptr,
    q: float,
    qdot: float,
    qd: float,
    qd_dot: float,
) -> None:
    """PID + velocity and gravity feed-forward on the standard pairs: PIDController.step."""
    a1, a2, p0 = p[P_A1], p[P_A2], p[P_P0]
    e = qd - q
    e_dot = qd_dot - qdot
    v_cmd = (
        p[P_PID_KFF] * qd_dot
        + p[P_PID_KP] * e
        + p[P_PID_KI] * s[S_PID_INTEGRAL]
        + p[P_PID_KD] * e_dot
    )
    dxdq = kinematics(p, q)[0]
    q_head = a1 * dxdq * v_cmd
    q_rod = p[P_A2_OVER_A1] * q_head
    # gravity feed-forward: the head pressure that holds the nominal arm, rod at P0
    p1_ff = (arm_gravity(p, q) / dxdq + p0 * a2) / a1
    for i in range(5):
        s[O_U + i] = 0.0
    ps, pr = p[P_PS], p[P_PR]
    if q_head > 0.0:
        s[O_MODE] = MODE_SE
        s[O_U + 1] = command_for_flow(m, int(p[P_MAP_ROW + 1]), q_head, ps - p1_ff)
        s[O_U + 4] = command_for_flow(m, int(p[P_MAP_ROW + 4]), q_rod, p0 - pr)
    else:
        s[O_MODE] = MODE_SR
        s[O_U + 0] = command_for_flow(m, int(p[P_MAP_ROW]), -q_head, p1_ff - pr)
        s[O_U + 3] = command_for_flow(m, int(p[P_MAP_ROW + 3]), -q_rod, ps - p0)
    # anti-windup: integrate only while no valve is saturated
    u_max = s[O_U]
    for i in range(1, 5):
        if s[O_U + i] > u_max:
            u_max = s[O_U + i]
    if u_max < 100.0:
        s[S_PID_INTEGRAL] = s[S_PID_INTEGRAL] + e * p[P_DT]
    s[O_Z1] = q - qd
    s[O_Z2] = qdot - qd_dot
    s[O_Z3] = 0.0
    for i in range(4):
        s[O_THETA + i] = p[P_THETA0 + i]
    s[O_THETAQ] = 0.0
