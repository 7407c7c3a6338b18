"""The true parameters: what the controller's model must learn to equal the run's plant.

Each estimate θ̂ of the controller (eq. 15 and the regulator's θ_Q of eq. 10) has a true value
that makes the controller's model equal to the plant it runs on
(docs/model/rig.md, §True parameters). :func:`true_theta` gives those the config alone fixes;
:func:`run_true_theta` computes the others from a finished run's log with
:func:`model_residuals`, the plant's own derivative against the controller's model at the
logged states.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from progvalve.boom import (
    G_M_S2,
    BoomParams,
    boom_acceleration_,
    chamber_flows,
    inertia_kg_m2,
    kinematics_,
    payload_arm_m_,
    valve_pressure_drops_,
)
from progvalve.config import RunConfig, TrueBoom
from progvalve.flowmap import MapBank, flow
from progvalve.jit import kernel, python_version
from progvalve.metrics import FINAL_WINDOW_S, LOG
from progvalve.modes import HOLD, HSRE
from progvalve.plant import (
    N_IDEAL_STATES,
    P_VAPOUR_PA,
    PLANT_STATE,
    PlantSetup,
    Stages,
    ValveHold,
    plant_derivative,
)
from progvalve.records import index
from progvalve.units import M3_S_PER_LPM
from progvalve.valves import N_VALVES, hold_segments

FloatArray = NDArray[np.float64]

ARITHMETIC_ERRORS = (ZeroDivisionError, OverflowError, ValueError, FloatingPointError)
"""What the uncompiled engine raises where the compiled one produces inf or NaN."""

RESIDUAL = index(("torque_nm", "head_m3_s", "rod_m3_s"), "ModelResidualColumns")
"""Rows of :func:`model_residuals`' output: what the true plant has beyond the controller's
model, as a torque and as the head and rod chamber flows."""


@kernel
def model_residuals(
    plant: PlantSetup,
    ctrl_boom: Any,
    ctrl_maps: MapBank,
    hold: ValveHold,
    st: Stages,
    x: FloatArray,
    log: FloatArray,
    col0: int,
    res: FloatArray,
) -> None:
    """Per logged column ``col0 + j``: what the true plant has beyond the controller's model.

    The plant's derivative at the logged true state and commands, against the controller's
    model of eq. (15) with the nominal parameters (docs/model/rig.md, §True parameters):
    ``res[RESIDUAL.torque_nm, j]`` is τ_r = J q̈ − J_n q̈_n + (J_c,true − J_c) g l_g/l_e² (J, q̈
    the plant's inertia and acceleration, J_n, q̈_n the nominal machine's with the payload),
    ``res[RESIDUAL.head_m3_s, j]`` and
    ``res[RESIDUAL.rod_m3_s, j]`` the θ3 and θ4 that close the two pressure equations with the
    catalogue map's flows at the commands (eq. 4-5).

    The derivative is the first evaluation of :func:`~progvalve.plant.plant_step`:
    :func:`~progvalve.plant.plant_derivative` of ``plant`` at that state. The log holds no void
    volumes: the state is rebuilt with none. ``ctrl_boom`` and ``ctrl_maps`` are the machine
    and the maps the controller believes; ``hold``, ``st`` and ``x`` are scratch (a finished
    run's), ``log`` the run's log (rows :data:`~progvalve.metrics.LOG`).
    """
    P, L, R = PLANT_STATE, LOG, RESIDUAL
    b, bp, loads = ctrl_boom, plant.boom, plant.loads
    u_eff, dxdt, qm = hold.u_eff, st.k[0], st.qv0
    m_kg = loads.payload_kg
    j_true = inertia_kg_m2(bp, m_kg)
    j_nom = inertia_kg_m2(b, m_kg)
    dj = bp.j_c_kg_m2 - b.j_c_kg_m2
    for j in range(res.shape[1]):
        c = col0 + j
        for i in range(x.shape[0]):
            x[i] = 0.0
        q, qdot = log[L.q_rad, c], log[L.qdot_rad_s, c]
        p1, p2 = log[L.p1_pa, c], log[L.p2_pa, c]
        x[P.q_rad], x[P.qdot_rad_s], x[P.p1_pa], x[P.p2_pa] = q, qdot, p1, p2
        if x.shape[0] > N_IDEAL_STATES:
            x[P.ps_pa] = log[L.ps_pa, c]
            for i in range(N_VALVES):
                x[P.u1_eff_pct + i] = log[L.u1_eff_pct + i, c]
        else:
            for i in range(N_VALVES):
                u_eff[i] = log[L.u1_eff_pct + i, c]
            hold_segments(plant.maps, plant.dev, u_eff, hold.seg_j, hold.seg_w, hold.kc)
        plant_derivative(plant, hold, log[L.t_s, c], x, dxdt, st.qv, st.aux, False)
        # the motion model, eq. (15) first line, with θ1 = J_c/J
        _, jp, _, v1, v2 = kinematics_(b, q)
        qddot_nom = boom_acceleration_(b, m_kg, q, qdot, jp, p1, p2, loads.torque_nm)
        w = G_M_S2 * payload_arm_m_(b, q) / (b.l_e_m * b.l_e_m)
        res[R.torque_nm, j] = j_true * dxdt[P.qdot_rad_s] - j_nom * qddot_nom + dj * w
        # the pressure equations, eq. (15), with Q1M, Q2M of eq. (4)-(5)
        dps = valve_pressure_drops_(b, p1, p2)
        for i in range(N_VALVES):
            u = log[L.u1_pct + i, c]
            qm[i] = flow(ctrl_maps, i, dps[i], u) if u > 0.0 else 0.0
        q1m, q2m = chamber_flows(qm)
        xdot = jp * qdot
        res[R.head_m3_s, j] = v1 / b.beta_e_pa * dxdt[P.p1_pa] + b.a1_m2 * xdot - q1m
        res[R.rod_m3_s, j] = -v2 / b.beta_e_pa * dxdt[P.p2_pa] + b.a2_m2 * xdot - q2m


# -- setup and driver -----------------------------------------------------------------------


THETA_KEYS = ("theta1", "theta2", "theta3", "theta4", "thetaq")
"""The keys of ``metrics["theta_true"]``: θ1 … θ4 of eq. (15) and the regulator's θ_Q."""


def true_theta(boom: BoomParams, cfg: RunConfig) -> dict[str, float | None]:
    """The true θ that the config alone fixes, before the run; None where it depends on the
    motion (docs/model/rig.md, §True parameters).

    θ1 = J_c/J with the plant's inertia J = J_c,true + m_L l_e². On the ideal profile the
    plant is the controller's model, so θ2 = T_n/J, and with every true valve equal to the
    catalogue map (no gain error, shift, hysteresis or lag) θ3 = θ4 = θ_Q are the constant flow
    offsets ``flow_offset_lpm``. Everything else is known only from the run
    (:func:`run_true_theta`).
    """
    plant = (cfg.plant.true_boom or TrueBoom()).apply(boom) if cfg.profile == "rig" else boom
    inertia = float(inertia_kg_m2(plant.record, cfg.payload_kg))
    out: dict[str, float | None] = dict.fromkeys(THETA_KEYS)
    out["theta1"] = boom.j_c_kg_m2 / inertia
    if cfg.profile == "ideal":
        out["theta2"] = cfg.disturbance_nm / inertia
        exact = all(
            v.gain_error == 0.0
            and v.deadband_shift_pct == 0.0
            and v.hysteresis_pct == 0.0
            and v.lag_s == 0.0
            for v in cfg.effective_valves()
        )
        if exact:
            out["theta3"] = cfg.flow_offset_lpm[0] * M3_S_PER_LPM
            out["theta4"] = out["thetaq"] = cfg.flow_offset_lpm[1] * M3_S_PER_LPM
    return out


def _last_window(t_s: FloatArray, mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """``mask`` within the last :data:`~progvalve.metrics.FINAL_WINDOW_S` of its samples."""
    if not mask.any():
        return mask
    t_last = t_s[mask][-1]
    out: NDArray[np.bool_] = mask & (t_s >= t_last - FINAL_WINDOW_S)
    return out


def _mean_or_none(values: FloatArray) -> float | None:
    if values.size == 0:
        return None
    v = float(np.mean(values))
    return v if math.isfinite(v) else None


def run_true_theta(
    consts: Any, state: Any, n_log: int, compiled: bool = True
) -> dict[str, float | None]:
    """``metrics["theta_true"]`` of a run from its log (docs/model/rig.md, §True parameters).

    ``consts`` and ``state`` are a finished run's :class:`~progvalve.sim.RunConstants` and
    :class:`~progvalve.sim.RunState` (their scratch is used), ``n_log`` its logged samples.

    θ1 = J_c/J (the nominal J_c, the plant's J). θ2 = (T_n + τ_r)/J, θ3 and θ4 are means,
    over the last 0.5 s of the samples in which the valve level ran (mode ≠ HOLD; all samples
    if it never did), of the values that close the controller's model at each sample
    (:func:`model_residuals`, τ_r the mean torque); θ_Q the same as θ4 over the samples in
    which the off-side regulator ran (also ≠ HSRE). A chamber at vapour pressure
    has no pressure equation to close: its samples are left out of θ3 (head) or θ4 and θ_Q
    (rod); a θ with no sample left, or not finite, is None.
    """
    b, bp, loads = consts.boom, consts.plant.boom, consts.plant.loads
    inertia = float(inertia_kg_m2(bp, loads.payload_kg))
    out: dict[str, float | None] = dict.fromkeys(THETA_KEYS)
    out["theta1"] = float(b.j_c_kg_m2) / inertia
    n = n_log
    if n == 0:
        return out
    t, mode = state.log[LOG.t_s, :n], state.log[LOG.mode, :n]
    ran = mode != HOLD
    if not ran.any():
        ran = np.ones(n, dtype=bool)
    motion = _last_window(t, ran)
    regulated = _last_window(t, ran & (mode != HSRE))
    cols = np.flatnonzero(motion | regulated)
    c0, c1 = int(cols[0]), int(cols[-1]) + 1
    res = np.zeros((len(RESIDUAL), c1 - c0))
    step = model_residuals if compiled else python_version(model_residuals)
    # the fast part Δ of eq. (6) is not θ2's
    plant = consts.plant._replace(loads=loads._replace(torque_amp_nm=0.0))
    try:
        with np.errstate(all="ignore"):
            step(plant, b, consts.ctrl_maps, state.hold, state.st, state.x_log, state.log, c0, res)
    except ARITHMETIC_ERRORS:
        return out
    head_liquid = state.log[LOG.p1_pa, c0:c1] > P_VAPOUR_PA
    rod_liquid = state.log[LOG.p2_pa, c0:c1] > P_VAPOUR_PA
    motion, regulated = motion[c0:c1], regulated[c0:c1]
    torque = _mean_or_none(res[RESIDUAL.torque_nm, motion])
    if torque is not None:
        theta2 = (loads.torque_nm + torque) / inertia
        out["theta2"] = theta2 if math.isfinite(theta2) else None
    out["theta3"] = _mean_or_none(res[RESIDUAL.head_m3_s, motion & head_liquid])
    out["theta4"] = _mean_or_none(res[RESIDUAL.rod_m3_s, motion & rod_liquid])
    out["thetaq"] = _mean_or_none(res[RESIDUAL.rod_m3_s, regulated & rod_liquid])
    return out
