"""Industrial baseline: PID with gravity feed-forward on the standard valve pairs.

This is the kind of controller a machine builder ships with a spool-like valve set: a position
PID with velocity feed-forward gives the head flow; the meter-out valve of the standard pair
(SE: 2 in, 5 out; SR: 4 in, 1 out) gets the matching rod flow A2/A1 of it, as a spool with
area-ratio metering would. No pressure sensors are used: the pressure drops at which the
catalogue map is inverted are predicted from the nominal gravity load of the arm (the gravity
feed-forward), with the rod side at P0.

Its gains are not guessed: :func:`progvalve.experiments.tune_pid` searches them for the lowest
``e_rms_rad`` on the no-payload case and the defaults below are the result (README, "Baseline").
"""

from __future__ import annotations

from progvalve.arc import ControlOutput, Reference
from progvalve.boom import BoomParams, arm_gravity_nm, kinematics
from progvalve.config import PIDGains, RunConfig
from progvalve.flowmap import FlowMap
from progvalve.modes import Mode


class PIDController:
    """PID + velocity and gravity feed-forward driving the standard pairs (SE/SR)."""

    def __init__(
        self,
        boom: BoomParams,
        maps: tuple[FlowMap, ...],
        cfg: RunConfig,
    ) -> None:
        self.boom = boom
        self.maps = maps
        self.gains: PIDGains = cfg.pid
        self.dt_s = cfg.dt_control_s
        self.integral = 0.0
        self.theta0 = cfg.adaptation.theta0

    def step(
        self, t_s: float, q: float, qdot: float, p1: float, p2: float, ref: Reference
    ) -> ControlOutput:
        b, g = self.boom, self.gains
        e = ref.q_rad - q
        e_dot = ref.qdot_rad_s - qdot
        v_cmd = g.kff * ref.qdot_rad_s + g.kp_1_s * e + g.ki_1_s2 * self.integral + g.kd * e_dot
        kin = kinematics(b, q)
        q_head = b.a1_m2 * kin.dxdq_m * v_cmd
        q_rod = b.a2_m2 / b.a1_m2 * q_head
        # gravity feed-forward: the head pressure that holds the nominal arm, rod at P0
        p1_ff = (arm_gravity_nm(b, q) / kin.dxdq_m + b.p0_pa * b.a2_m2) / b.a1_m2
        u = [0.0] * 5
        if q_head > 0.0:
            mode = Mode.SE
            u[1] = self.maps[1].command_for_flow_scalar(q_head, b.p_supply_pa - p1_ff)
            u[4] = self.maps[4].command_for_flow_scalar(q_rod, b.p0_pa - b.p_tank_pa)
        else:
            mode = Mode.SR
            u[0] = self.maps[0].command_for_flow_scalar(-q_head, p1_ff - b.p_tank_pa)
            u[3] = self.maps[3].command_for_flow_scalar(-q_rod, b.p_supply_pa - b.p0_pa)
        # anti-windup: integrate only while no valve is saturated
        if max(u) < 100.0:
            self.integral += e * self.dt_s
        z1 = q - ref.q_rad
        return ControlOutput(
            u,
            int(mode),
            q_head,
            q_rod,
            z1,
            qdot - ref.qdot_rad_s,
            0.0,
            0.0,
            (self.theta0[0], self.theta0[1], self.theta0[2], self.theta0[3]),
            0.0,
        )
