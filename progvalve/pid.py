"""Industrial baseline: PID with gravity feed-forward on the standard valve pairs.

This is the kind of controller a machine builder ships with a spool-like valve set: a position
PID with velocity feed-forward gives the head flow; the meter-out valve of the standard pair
(SE: 2 in, 5 out; SR: 4 in, 1 out) gets the matching rod flow A2/A1 of it, as a spool with
area-ratio metering would. No pressure sensors are used: the pressure drops at which the
catalogue map is inverted are predicted from the nominal gravity load of the arm (the gravity
feed-forward), with the rod side at P0.

Its gains are not guessed: :func:`progvalve.experiments.tune_pid` searches them on the rig
profile for the lowest worst-case ``e_rms_rad`` over 0 and 25 kg, and the defaults of
:class:`~progvalve.config.PIDGains` are the result (docs/tuning.md, §The PID baseline's gains).

The controller is the kernel :func:`pid_step` (:mod:`progvalve.jit`); :class:`PIDController`
is its entry point for Python callers.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from progvalve.arc import CTRL_OUT, ControlOutput, Reference
from progvalve.boom import BoomParams, arm_gravity_nm_, kinematics_
from progvalve.config import RunConfig
from progvalve.flowmap import FlowMap, MapBank, command_for_flow, map_bank
from progvalve.jit import inlined_kernel
from progvalve.modes import SE, SR
from progvalve.records import index, to_record

FloatArray = NDArray[np.float64]

PID_STATE = index(("integral",), "PidStateColumns")
"""The PID's memory between samples: the integral of the error."""


@inlined_kernel
def pid_step(
    g: Any,
    theta0: tuple[float, float, float, float],
    b: Any,
    m: MapBank,
    cs: FloatArray,
    dt_s: float,
    meas: tuple[float, float, float, float],
    ref: tuple[float, float, float, float],
    out: FloatArray,
) -> None:
    """One PID sample: head flow from PID + feed-forward, rod flow A2/A1 of it, standard pairs.

    ``g`` is the record of :class:`~progvalve.config.PIDGains`; ``meas`` what the controller
    measures (q, q̇, P1, P2; the pressures are not used) and ``ref`` the reference (q_d, q̇_d,
    …); commands and logged values go to ``out`` (:data:`~progvalve.arc.CTRL_OUT`), the
    integral lives in ``cs`` (:data:`PID_STATE`).
    """
    q, qdot = meas[0], meas[1]
    qd, qd_dot = ref[0], ref[1]
    e = qd - q
    e_dot = qd_dot - qdot
    v_cmd = g.kff * qd_dot + g.kp_1_s * e + g.ki_1_s2 * cs[PID_STATE.integral] + g.kd * e_dot
    dxdq = kinematics_(b, q)[1]
    q_head = b.a1_m2 * dxdq * v_cmd
    q_rod = b.a2_m2 / b.a1_m2 * q_head
    # gravity feed-forward: the head pressure that holds the nominal arm, rod at P0
    p1_ff = (arm_gravity_nm_(b, q) / dxdq + b.p0_pa * b.a2_m2) / b.a1_m2
    u = out[CTRL_OUT.u1_pct : CTRL_OUT.u5_pct + 1]
    for i in range(5):
        u[i] = 0.0
    if q_head > 0.0:
        out[CTRL_OUT.mode] = SE
        u[1] = command_for_flow(m, 1, q_head, b.p_supply_pa - p1_ff)
        u[4] = command_for_flow(m, 4, q_rod, b.p0_pa - b.p_tank_pa)
    else:
        out[CTRL_OUT.mode] = SR
        u[0] = command_for_flow(m, 0, -q_head, p1_ff - b.p_tank_pa)
        u[3] = command_for_flow(m, 3, -q_rod, b.p_supply_pa - b.p0_pa)
    # anti-windup: integrate only while no valve is saturated
    if max(u[0], u[1], u[2], u[3], u[4]) < 100.0:
        cs[PID_STATE.integral] += e * dt_s
    out[CTRL_OUT.q1m_m3_s] = q_head
    out[CTRL_OUT.q2m_m3_s] = q_rod
    out[CTRL_OUT.z1] = q - qd
    out[CTRL_OUT.z2] = qdot - qd_dot
    out[CTRL_OUT.z3] = 0.0
    out[CTRL_OUT.p_ld_n] = 0.0
    out[CTRL_OUT.theta1_hat] = theta0[0]
    out[CTRL_OUT.theta2_hat] = theta0[1]
    out[CTRL_OUT.theta3_hat] = theta0[2]
    out[CTRL_OUT.theta4_hat] = theta0[3]
    out[CTRL_OUT.thetaq_hat] = 0.0


class PIDController:
    """PID + velocity and gravity feed-forward driving the standard pairs (SE/SR).

    The kernel :func:`pid_step` with its integral, for Python callers.
    """

    def __init__(
        self,
        boom: BoomParams,
        maps: tuple[FlowMap, ...],
        cfg: RunConfig,
    ) -> None:
        self.boom = boom
        self.maps = maps
        self.gains = cfg.pid
        self.dt_s = cfg.dt_control_s
        self.theta0 = cfg.adaptation.theta0
        self._rec = to_record(cfg.pid)
        th = cfg.adaptation.theta0
        self._theta0 = (float(th[0]), float(th[1]), float(th[2]), float(th[3]))
        self._bank = map_bank(maps)
        self.state = np.zeros(len(PID_STATE))
        self._out = np.zeros(len(CTRL_OUT))

    @property
    def integral(self) -> float:
        return float(self.state[PID_STATE.integral])

    def step(
        self, t_s: float, q: float, qdot: float, p1: float, p2: float, ref: Reference
    ) -> ControlOutput:
        """One sample (:func:`pid_step`); ``t_s``, ``p1``, ``p2`` are not used."""
        meas = (float(q), float(qdot), float(p1), float(p2))
        r = (float(ref.q_rad), float(ref.qdot_rad_s), float(ref.qddot_rad_s2), 0.0)
        b = self.boom.record
        pid_step(self._rec, self._theta0, b, self._bank, self.state, self.dt_s, meas, r, self._out)
        return ControlOutput.from_vector(self._out)
