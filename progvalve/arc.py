"""Valve level: adaptive robust control (ARC) of the programmable valves (paper §III, SPEC §5).

The valve-level controller has two parts, one per chamber:

* the off-side (rod) pressure regulator of eq. (10)-(14), which computes the desired rod flow
  Q2M that keeps P2 at P0 and adapts θ̂_Q, the slow flow-map error of that chamber;
* the working-side (head) backstepping motion controller of eq. (15)-(31), which computes the
  desired load force P_Ld (step 1) and the head flow Q1M that makes P_L follow it (step 2).

Both use the discontinuous projection adaptation of eq. (7)-(9). With all rates zero the same
controller is the deterministic robust controller (DRC) of the paper's experiment.

Notation follows the paper, with the typos of SPEC §5 fixed: ψ uses g l_g/l_e², θ_Q is in flow
units, θ̂1 (not θ1) appears in eq. (27). One interpretation is ours: the robust gain k3s of
eq. (30) uses the componentwise bound h3 = Σ|φ3,i|·θM,i + B with k3s = h3²/(4ε3), which meets
the same robust condition (28) as the paper's ‖φ3‖²‖θ_M‖² form but does not mix the units of
the four parameters (P_L is in N, θ1 is dimensionless, θ3 in m³/s).

The paper's V3 = ½(z1² + z2² + z3²) adds rad², rad²/s² and N². We keep its design but measure
z3 in units of a force scale s_F (``gains.z3_scale_n``), i.e. V3 = ½(z1² + z2² + (z3/s_F)²);
s_F = 1 N is the paper's design literally. Step 2 is then redone with this V3: the coupling
term of eq. (27) becomes s_F²·θ̂1/J_c ∂x/∂q z2, the adaptation function of eq. (31) becomes
τ = φ2 z2 + φ3 z3/s_F² with φ3,1 = s_F² ∂x/∂q z2/J_c − ∂P_Ld/∂q̇ ψ, and k3s = h3²/(4 ε3 s_F²).
Without it the N-sized z3 swamps every adaptation function, and θ̂1 learns the payload from
pressure transients instead of from the motion.
"""

from __future__ import annotations

from dataclasses import dataclass

from progvalve.boom import (
    G_M_S2,
    BoomParams,
    Kinematics,
    arm_gravity_dq,
    arm_gravity_nm,
    kinematics,
    payload_arm_dq,
    payload_arm_m,
    valve_pressure_drops,
)
from progvalve.config import RunConfig
from progvalve.flowmap import FlowMap
from progvalve.modes import Mode, ModeSelector, allocate
from progvalve.units import M3_S_PER_LPM

N_THETA = 4
S1 = (-1.0, 1.0, -1.0, 0.0, 0.0)
"""Sign of each valve flow in Q1 = Qv2 − Qv1 − Qv3 (eq. 3)."""
S2 = (0.0, 0.0, -1.0, -1.0, 1.0)
"""Sign of each valve flow in Q2 = −Qv3 − Qv4 + Qv5 (eq. 3)."""


@dataclass(frozen=True)
class ThetaBounds:
    """θ_min ≤ θ ≤ θ_max of SPEC §5.2 (paper Assumptions 1-3)."""

    lo: tuple[float, float, float, float]
    hi: tuple[float, float, float, float]
    q_lo: float
    """Bounds of the off-side estimate θ̂_Q (m³/s)."""
    q_hi: float

    @property
    def width(self) -> tuple[float, ...]:
        """θ_M = θ_max − θ_min, componentwise."""
        return tuple(h - l for h, l in zip(self.hi, self.lo))

    @classmethod
    def from_config(cls, boom: BoomParams, cfg: RunConfig) -> ThetaBounds:
        """Bounds from the payload range, the disturbance bound and the flow-error bound."""
        u = cfg.uncertainty
        th1_min = boom.j_c_kg_m2 / (boom.j_c_kg_m2 + boom.payload_max_kg * boom.l_e_m**2)
        th2 = u.disturbance_bound_nm / boom.j_c_kg_m2
        qb = u.flow_error_bound_lpm * M3_S_PER_LPM
        return cls(lo=(th1_min, -th2, -qb, -qb), hi=(1.0, th2, qb, qb), q_lo=-qb, q_hi=qb)

    def contains(self, theta: tuple[float, ...] | list[float]) -> bool:
        return all(lo <= t <= hi for t, lo, hi in zip(theta, self.lo, self.hi))


def proj(
    theta_hat: list[float] | tuple[float, ...],
    v: list[float] | tuple[float, ...],
    lo: tuple[float, ...],
    hi: tuple[float, ...],
) -> list[float]:
    """Discontinuous projection Proj_θ̂(•) of eq. (8), componentwise.

    A component at (or beyond) its upper bound may not grow, one at its lower bound may not
    shrink; otherwise the update passes unchanged.
    """
    out = list(v)
    for i, (th, vi) in enumerate(zip(theta_hat, v)):
        if (th >= hi[i] and vi > 0.0) or (th <= lo[i] and vi < 0.0):
            out[i] = 0.0
    return out


def adapt_step(
    theta_hat: list[float],
    gamma: tuple[float, ...],
    tau: list[float],
    lo: tuple[float, ...],
    hi: tuple[float, ...],
    dt_s: float,
) -> list[float]:
    """One sampled step of θ̂̇ = Proj(Γτ), eq. (7).

    The Euler step is followed by a clamp to [θ_min, θ_max]: in discrete time a component can
    step past its bound within one sample, and P1 of eq. (9) must hold at every sample.
    """
    rate = proj(theta_hat, [g * t for g, t in zip(gamma, tau)], lo, hi)
    return [min(max(th + dt_s * r, lo[i]), hi[i]) for i, (th, r) in enumerate(zip(theta_hat, rate))]


@dataclass(frozen=True)
class Reference:
    """The desired trajectory at one instant (SPEC §4): q_d and its first three derivatives."""

    q_rad: float
    qdot_rad_s: float
    qddot_rad_s2: float
    qdddot_rad_s3: float


@dataclass(frozen=True)
class LoadForceLaw:
    """The virtual control P_Ld of step 1 (eq. 16-21) and its partial derivatives.

    ``dq``, ``dqdot`` and ``dt`` are ∂P_Ld/∂q, ∂P_Ld/∂q̇ and ∂P_Ld/∂t (the last through the
    reference q_d, q̇_d, q̈_d, q⃛_d), used in Ṗ_Ldc of eq. (24).
    """

    z1: float
    z2: float
    phi21: float
    """First entry of φ2 (eq. 20): ψ(q, q̇, P_Lda)."""
    k2s: float
    p_lda_n: float
    p_ld_n: float
    dq: float
    dqdot: float
    dt: float


def load_force_law(
    boom: BoomParams,
    k1: float,
    k2: float,
    eps2: float,
    delta: float,
    theta_m_sq: float,
    th1: float,
    th2: float,
    th1_min: float,
    q: float,
    qdot: float,
    ref: Reference,
    kin: Kinematics | None = None,
) -> LoadForceLaw:
    """P_Ld = P_Lda + P_Lds of eq. (18) and (21), with analytic partial derivatives.

    With w(q) = g l_g(q)/l_e² and a_d = q̈_r − z1, the adaptive part simplifies to
    ψ(q, q̇, P_Lda) = (w − θ̂2 + a_d)/θ̂1 and ∂x/∂q·P_Lda = G_c + D_f q̇ + J_c (ψ − w).
    k2s = (‖φ2‖²‖θ_M‖² + δ²)/(2ε2) with φ2 = [ψ, 1, 0, 0] (eq. 21).
    """
    k = kin if kin is not None else kinematics(boom, q)
    jc, le2 = boom.j_c_kg_m2, boom.l_e_m**2
    # reference errors, eq. (16)
    z1 = q - ref.q_rad
    e_dot = qdot - ref.qdot_rad_s
    z2 = e_dot + k1 * z1
    a_d = ref.qddot_rad_s2 - k1 * e_dot - z1  # q̈_r − z1
    # gravity terms
    w = G_M_S2 * payload_arm_m(boom, q) / le2
    w_q = G_M_S2 * payload_arm_dq(boom, q) / le2
    gc = arm_gravity_nm(boom, q)
    gc_q = arm_gravity_dq(boom, q)
    # φ21 and its partials
    phi21 = (w - th2 + a_d) / th1
    phi21_q = (w_q - 1.0) / th1
    phi21_qd = -k1 / th1
    phi21_t = (ref.qdddot_rad_s3 + k1 * ref.qddot_rad_s2 + ref.qdot_rad_s) / th1
    # adaptive model compensation P_Lda, eq. (18)
    jp, jpp = k.dxdq_m, k.d2xdq2_m
    n_a = gc + boom.d_f_nms_rad * qdot + jc * (phi21 - w)
    p_lda = n_a / jp
    n_a_q = gc_q + jc * (phi21_q - w_q)
    n_a_qd = boom.d_f_nms_rad + jc * phi21_qd
    n_a_t = jc * phi21_t
    p_lda_q = n_a_q / jp - n_a * jpp / (jp * jp)
    p_lda_qd = n_a_qd / jp
    p_lda_t = n_a_t / jp
    # robust part P_Lds = −(J_c/θ1min)(∂x/∂q)⁻¹ (k2 + k2s) z2, eq. (18), (21)
    k2s = ((phi21 * phi21 + 1.0) * theta_m_sq + delta * delta) / (2.0 * eps2)
    k2s_scale = phi21 * theta_m_sq / eps2  # ∂k2s/∂φ21
    c = jc / th1_min
    kk = k2 + k2s
    p_lds = -c * kk * z2 / jp
    z2_q, z2_qd = k1, 1.0
    z2_t = -ref.qddot_rad_s2 - k1 * ref.qdot_rad_s
    p_lds_q = -c * (k2s_scale * phi21_q * z2 + kk * z2_q) / jp + c * kk * z2 * jpp / (jp * jp)
    p_lds_qd = -c * (k2s_scale * phi21_qd * z2 + kk * z2_qd) / jp
    p_lds_t = -c * (k2s_scale * phi21_t * z2 + kk * z2_t) / jp
    return LoadForceLaw(
        z1=z1,
        z2=z2,
        phi21=phi21,
        k2s=k2s,
        p_lda_n=p_lda,
        p_ld_n=p_lda + p_lds,
        dq=p_lda_q + p_lds_q,
        dqdot=p_lda_qd + p_lds_qd,
        dt=p_lda_t + p_lds_t,
    )


@dataclass
class ControlOutput:
    """What one controller sample produces (commands plus the values worth logging)."""

    u_pct: list[float]
    mode: int
    q1m_m3_s: float
    q2m_m3_s: float
    z1: float
    z2: float
    z3: float
    p_ld_n: float
    theta_hat: tuple[float, float, float, float]
    thetaq_hat: float


class ARCController:
    """Two-level controller: task-level modes plus the valve-level ARC (or DRC).

    Parameters
    ----------
    boom:
        The machine model the controller believes (nominal parameters, no payload).
    maps:
        The catalogue map of each valve; the controller never sees the true valve errors.
    cfg:
        Gains, adaptation rates and initial estimates, bounds, modes setting.
    adaptive:
        False gives DRC: θ̂ stays at its initial value.
    """

    def __init__(
        self,
        boom: BoomParams,
        maps: tuple[FlowMap, ...],
        cfg: RunConfig,
        adaptive: bool = True,
    ) -> None:
        self.boom = boom
        self.maps = maps
        self.g = cfg.gains
        self.bounds = ThetaBounds.from_config(boom, cfg)
        self.gamma = cfg.adaptation.gamma if adaptive else (0.0,) * N_THETA
        self.gamma_q = cfg.adaptation.gamma_q if adaptive else 0.0
        lo, hi = self.bounds.lo, self.bounds.hi
        self.theta_hat = [min(max(t, lo[i]), hi[i]) for i, t in enumerate(cfg.adaptation.theta0)]
        self.thetaq_hat = min(max(cfg.adaptation.theta0[3], self.bounds.q_lo), self.bounds.q_hi)
        self.theta_m = self.bounds.width
        self.theta_m_sq = sum(w * w for w in self.theta_m)
        u = cfg.uncertainty
        self.delta = u.fast_accel_bound_rad_s2
        self.delta_q = u.fast_flow_bound_lpm * M3_S_PER_LPM
        self.selector = ModeSelector(boom, maps, cfg.modes == "standard", cfg.task)
        self.dt_s = cfg.dt_control_s
        self.p2_ref_pa = boom.p0_pa
        """Off-side set-point: P0, or on its way back to P0 after HSRE."""
        self.p2_ref_rate_pa_s = cfg.task.p2_ref_rate_bar_s * 1.0e5
        # per-valve gain corrections (replace the lumped θ3, θ4, θ_Q when enabled)
        a = cfg.adaptation
        self.per_valve = a.flow_errors == "per_valve"
        self.c_hat = [0.0] * 5
        self.u_prev = [0.0] * 5
        self.c_bound = cfg.uncertainty.valve_gain_error_bound
        self.gamma_c = a.gamma_valve if adaptive else 0.0
        self.kappa = a.gamma_q / a.gamma[3] if a.gamma[3] > 0.0 else 0.0
        if self.per_valve:
            self.gamma = (self.gamma[0], self.gamma[1], 0.0, 0.0)
            self.gamma_q = 0.0

    def required_load_force_n(self, ref: Reference) -> float:
        """Load force the reference motion needs under the current estimates (P_Lda at z = 0)."""
        b = self.boom
        th1, th2 = self.theta_hat[0], self.theta_hat[1]
        k = kinematics(b, ref.q_rad)
        w = G_M_S2 * payload_arm_m(b, ref.q_rad) / b.l_e_m**2
        psi = (w - th2 + ref.qddot_rad_s2) / th1
        n = arm_gravity_nm(b, ref.q_rad) + b.d_f_nms_rad * ref.qdot_rad_s + b.j_c_kg_m2 * (psi - w)
        return n / k.dxdq_m

    def step(
        self, t_s: float, q: float, qdot: float, p1: float, p2: float, ref: Reference
    ) -> ControlOutput:
        """One controller sample: mode, Q2M (eq. 11), P_Ld (eq. 18), Q1M (eq. 27), adaptation."""
        b, g = self.boom, self.g
        beta = b.beta_e_pa
        kin = kinematics(b, q)
        jp, v1, v2 = kin.dxdq_m, kin.v1_m3, kin.v2_m3
        th = self.theta_hat
        law = load_force_law(
            b,
            g.k1,
            g.k2,
            g.eps2,
            self.delta,
            self.theta_m_sq,
            th[0],
            th[1],
            self.bounds.lo[0],
            q,
            qdot,
            ref,
            kin,
        )
        p_l = p1 * b.a1_m2 - p2 * b.a2_m2
        z3 = p_l - law.p_ld_n

        mode = self.selector.select(
            t_s, ref.qdot_rad_s, jp, self.required_load_force_n(ref), law.z1, qdot
        )
        if mode == Mode.HOLD:
            return ControlOutput(
                [0.0] * 5,
                int(mode),
                0.0,
                0.0,
                law.z1,
                law.z2,
                z3,
                law.p_ld_n,
                (th[0], th[1], th[2], th[3]),
                self.thetaq_hat,
            )

        # off-side: rod pressure regulator, eq. (10)-(14); in HSRE the rod follows the head
        e_p = 0.0
        if mode == Mode.HSRE:
            q2m = -self.maps[2].flow_scalar(p1 - p2, 100.0)
            if self.per_valve:
                q2m *= 1.0 + self.c_hat[2]
            self.p2_ref_pa = p2
        else:
            # Leaving HSRE the rod is far above P0; its set-point returns to P0 at a bounded
            # rate instead of as a step, so e_p stays a regulation error and θ̂_Q does not
            # integrate a mode-switch transient. With a constant set-point this is eq. (11).
            step = self.p2_ref_rate_pa_s * self.dt_s
            p2_ref_dot = 0.0
            if self.p2_ref_pa > b.p0_pa + step:
                p2_ref_dot = -self.p2_ref_rate_pa_s
            elif self.p2_ref_pa < b.p0_pa - step:
                p2_ref_dot = self.p2_ref_rate_pa_s
            self.p2_ref_pa = (
                self.p2_ref_pa + p2_ref_dot * self.dt_s if p2_ref_dot != 0.0 else b.p0_pa
            )
            e_p = p2 - self.p2_ref_pa
            bv2 = beta / v2
            theta_qm = self.bounds.q_hi - self.bounds.q_lo
            kps = bv2 * bv2 * (theta_qm**2 + self.delta_q**2) / (2.0 * g.eps_p)
            q2m = (
                b.a2_m2 * jp * qdot
                - self.thetaq_hat
                + v2 / beta * ((g.kp + kps) * e_p - p2_ref_dot)
            )
            tau_q = -bv2 * e_p
            self.thetaq_hat = adapt_step(
                [self.thetaq_hat],
                (self.gamma_q,),
                [tau_q],
                (self.bounds.q_lo,),
                (self.bounds.q_hi,),
                self.dt_s,
            )[0]

        # working side, step 2: Q1M of eq. (27) with Ṗ_Ldc of eq. (24)-(25)
        w = G_M_S2 * payload_arm_m(b, q) / b.l_e_m**2
        psi_pl = (jp * p_l - arm_gravity_nm(b, q) - b.d_f_nms_rad * qdot) / b.j_c_kg_m2 + w
        qddot_hat = th[0] * psi_pl + th[1] - w
        p_ldc_dot = law.dq * qdot + law.dqdot * qddot_hat + law.dt
        sf2 = g.z3_scale_n * g.z3_scale_n
        phi3 = (
            sf2 * jp * law.z2 / b.j_c_kg_m2 - law.dqdot * psi_pl,
            -law.dqdot,
            beta * b.a1_m2 / v1,
            beta * b.a2_m2 / v2,
        )
        big_b = beta * (b.a1_m2 / v1 + b.a2_m2 / v2) * self.delta_q + abs(law.dqdot) * self.delta
        h3 = sum(abs(f) * m for f, m in zip(phi3, self.theta_m)) + big_b
        k3s = h3 * h3 / (4.0 * g.eps3 * sf2)
        q1m = (
            -th[2]
            + v1
            / b.a1_m2
            * (
                (b.a1_m2**2 / v1 + b.a2_m2**2 / v2) * jp * qdot
                - b.a2_m2 / v2 * (q2m + th[3])
                + (p_ldc_dot - sf2 * th[0] / b.j_c_kg_m2 * jp * law.z2) / beta
            )
            - v1 / (b.a1_m2 * beta) * (g.k3 + k3s) * z3
        )

        # adaptation, eq. (7) and (31): τ = φ2 z2 + φ3 z3/s_F²
        z3w = z3 / sf2
        tau = [
            law.phi21 * law.z2 + phi3[0] * z3w,
            law.z2 + phi3[1] * z3w,
            phi3[2] * z3w,
            phi3[3] * z3w,
        ]
        self.theta_hat = adapt_step(th, self.gamma, tau, self.bounds.lo, self.bounds.hi, self.dt_s)
        if not self.per_valve:
            u = allocate(mode, q1m, q2m, p1, p2, b, self.maps)
            return ControlOutput(
                u,
                int(mode),
                q1m,
                q2m,
                law.z1,
                law.z2,
                z3,
                law.p_ld_n,
                (th[0], th[1], th[2], th[3]),
                self.thetaq_hat,
            )
        eq3, eq4 = self._adapt_valve_gains(p1, p2, v1, v2, z3w, e_p, mode)
        u = allocate(mode, q1m, q2m, p1, p2, b, self.maps, tuple(1.0 + c for c in self.c_hat))
        self.u_prev = u
        return ControlOutput(
            u,
            int(mode),
            q1m,
            q2m,
            law.z1,
            law.z2,
            z3,
            law.p_ld_n,
            (th[0], th[1], eq3, eq4),
            self.thetaq_hat,
        )

    def _adapt_valve_gains(
        self, p1: float, p2: float, v1: float, v2: float, z3w: float, e_p: float, mode: Mode
    ) -> tuple[float, float]:
        """Per-valve gain corrections ĉ_i in place of the lumped θ3, θ4 (and θ_Q).

        The controller's valve model is (1 + ĉ_i) f_m(ΔP_i, u_i). Its error enters the chamber
        flows of eq. (5) as Q̃1 = Σ s1_i c̃_i f_m,i and Q̃2 = Σ s2_i c̃_i f_m,i, with the signs
        s1, s2 of eq. (3), so the regressor of ĉ_i in ż3 (eq. 23) is
        φ_ci = β (A1/V1 s1_i + A2/V2 s2_i) f_m,i, and in ė_p (eq. 10) −β/V2 s2_i f_m,i. Its
        adaptation function adds both, the regulator's part weighted by γ_Q/γ4 as in the lumped
        design: τ_ci = φ_ci z3/s_F² − κ β/V2 e_p s2_i f_m,i, with projection onto ±bound.
        Returns the equivalent lumped errors Σ s1_i ĉ_i f_m,i and Σ s2_i ĉ_i f_m,i (m³/s).
        """
        b = self.boom
        beta = b.beta_e_pa
        dps = valve_pressure_drops(b, p1, p2)
        fm = [
            self.maps[i].flow_scalar(dps[i], self.u_prev[i]) if self.u_prev[i] > 0.0 else 0.0
            for i in range(5)
        ]
        k1, k2 = beta * b.a1_m2 / v1, beta * b.a2_m2 / v2
        reg = 0.0 if mode == Mode.HSRE else -self.kappa * beta / v2 * e_p
        tau = [(k1 * S1[i] + k2 * S2[i]) * fm[i] * z3w + reg * S2[i] * fm[i] for i in range(5)]
        lo, hi = (-self.c_bound,) * 5, (self.c_bound,) * 5
        self.c_hat = adapt_step(self.c_hat, (self.gamma_c,) * 5, tau, lo, hi, self.dt_s)
        eq3 = sum(S1[i] * self.c_hat[i] * fm[i] for i in range(5))
        eq4 = sum(S2[i] * self.c_hat[i] * fm[i] for i in range(5))
        return eq3, eq4
