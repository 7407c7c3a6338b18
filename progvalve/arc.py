"""Valve level: adaptive robust control (ARC) of the programmable valves (paper §III).

The valve-level controller has two parts, one per chamber:

* the off-side (rod) pressure regulator of eq. (10)-(14), which computes the desired rod flow
  Q2M that keeps P2 at P0 and adapts θ̂_Q, the slow flow-map error of that chamber;
* the working-side (head) backstepping motion controller of eq. (15)-(31), which computes the
  desired load force P_Ld (step 1) and the head flow Q1M that makes P_L follow it (step 2).

Both use the discontinuous projection adaptation of eq. (7)-(9). With all rates zero the same
controller is the deterministic robust controller (DRC) of the paper's experiment.

Notation follows the paper, with its typos fixed
(docs/model/interpretations.md, §Corrections of misprints): ψ uses g l_g/l_e², θ_Q is in
flow units, θ̂1 (not θ1) appears in eq. (27). One interpretation is ours: the robust gain
k3s of eq. (30) uses the componentwise bound h3 = Σ|φ3,i|·θM,i + B with k3s = h3²/(4ε3),
which meets the same robust condition (28) as the paper's ‖φ3‖²‖θ_M‖² form but does not mix
the units of the four parameters (P_L is in N, θ1 is dimensionless, θ3 in m³/s).

The paper's V3 = ½(z1² + z2² + z3²) adds rad², rad²/s² and N². We keep its design but measure
z3 in units of a force scale s_F (``gains.z3_scale_n``), i.e. V3 = ½(z1² + z2² + (z3/s_F)²);
s_F = 1 N is the paper's design literally. Step 2 is then redone with this V3: the coupling
term of eq. (27) becomes s_F²·θ̂1/J_c ∂x/∂q z2, the adaptation function of eq. (31) becomes
τ = φ2 z2 + φ3 z3/s_F² with φ3,1 = s_F² ∂x/∂q z2/J_c − ∂P_Ld/∂q̇ ψ, and k3s = h3²/(4 ε3 s_F²).
Without it the N-sized z3 swamps every adaptation function, and θ̂1 learns the payload from
pressure transients instead of from the motion.

Each part is a kernel (:mod:`progvalve.jit`): :func:`arc_step` runs one sample on the
controller's memory (:class:`ArcMemory`: float vectors with the columns :data:`ARC_STATE` and
:data:`LS_STATE`, and the estimator's covariance) and writes the commands and logged values
into a vector with the columns :data:`CTRL_OUT`. Its constants come from :class:`ARCSetup`,
built once per run from the config. :class:`ARCController` is the entry point for Python
callers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from progvalve.boom import (
    G_M_S2,
    BoomParams,
    Kinematics,
    arm_gravity_dq_,
    arm_gravity_nm_,
    kinematics_,
    payload_arm_dq_,
    payload_arm_m_,
    valve_pressure_drops_,
)
from progvalve.config import Gains, RunConfig
from progvalve.flowmap import FlowMap, MapBank, flow, map_bank
from progvalve.jit import inlined_kernel, kernel
from progvalve.modes import (
    HOLD,
    HSRE,
    MODE_STATE,
    ModeParams,
    allocate_commands,
    new_mode_state,
    select_mode,
)
from progvalve.records import index, to_record
from progvalve.units import M3_S_PER_LPM

FloatArray = NDArray[np.float64]
N_THETA = 4
N_LS = 5
"""Parameters of the least-squares motion model: θ1, gravity, viscous, Coulomb, constant."""
S1 = (-1.0, 1.0, -1.0, 0.0, 0.0)
"""Sign of each valve flow in Q1 = Qv2 − Qv1 − Qv3 (eq. 3)."""
S2 = (0.0, 0.0, -1.0, -1.0, 1.0)
"""Sign of each valve flow in Q2 = −Qv3 − Qv4 + Qv5 (eq. 3)."""

ARC_STATE = index(
    (
        "theta1",
        "theta2",
        "theta3",
        "theta4",
        "thetaq",
        "p2_ref_pa",
        "c1",
        "c2",
        "c3",
        "c4",
        "c5",
        "u_prev1",
        "u_prev2",
        "u_prev3",
        "u_prev4",
        "u_prev5",
    ),
    "ArcStateColumns",
)
"""Columns of the ARC/DRC's own memory: θ̂ (eq. 7), θ̂_Q (eq. 14), the off-side set-point,
the per-valve gain corrections ĉ_i and the commands they were learnt at."""
LS_STATE = index(
    (
        "samples",
        "qf1",
        "qf2",
        "qf2_1",
        "qf2_2",
        *(f"rf1_{i}" for i in range(N_LS)),
        *(f"rf2_{i}" for i in range(N_LS)),
        *(f"phi_{i}" for i in range(N_LS)),
        *(f"pphi_{i}" for i in range(N_LS)),
        *(f"theta_{i}" for i in range(N_LS)),
    ),
    "LeastSquaresColumns",
)
"""Columns of the least-squares motion estimator's memory (docs/model/controller.md,
§Least-squares motion estimator): samples seen, filter states, the filtered and the
normalised regressor, P φ, and the normalised parameters; its covariance is a matrix of its
own (:class:`ArcMemory`)."""


class ArcMemory(NamedTuple):
    """What the ARC/DRC carries from one sample to the next."""

    arc: FloatArray
    """:data:`ARC_STATE`."""
    ls: FloatArray
    """:data:`LS_STATE`."""
    ls_p: FloatArray
    """(5, 5): the least-squares covariance of the normalised parameters."""
    modes: FloatArray
    """The task level's memory, :data:`~progvalve.modes.MODE_STATE`."""
    gain: FloatArray
    """Scratch: the allocation's valve gains 1 + ĉ_i of one sample."""


CTRL_OUT = index(
    (
        "u1_pct",
        "u2_pct",
        "u3_pct",
        "u4_pct",
        "u5_pct",
        "mode",
        "z1",
        "z2",
        "z3",
        "p_ld_n",
        "q1m_m3_s",
        "q2m_m3_s",
        "theta1_hat",
        "theta2_hat",
        "theta3_hat",
        "theta4_hat",
        "thetaq_hat",
    ),
    "ControllerOutputColumns",
)
"""Columns of one sample's output: the five commands and the values worth logging."""


@dataclass(frozen=True)
class ThetaBounds:
    """θ_min ≤ θ ≤ θ_max (paper Assumptions 1-3)."""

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

    def to_dict(self) -> dict[str, list[float]]:
        """``{"lo": θ_min, "hi": θ_max, "q": [θ_Q min, θ_Q max]}`` (the run metrics' form)."""
        return {"lo": list(self.lo), "hi": list(self.hi), "q": [self.q_lo, self.q_hi]}


@dataclass(frozen=True)
class LoadLawSetup:
    """What step 1, the load force law of eq. (16)-(21), reads besides the estimates."""

    k1: float
    k2: float
    eps2: float
    delta: float
    """δ: bound of the fast disturbance as an acceleration (eq. 21)."""
    theta_m_sq: float
    """‖θ_M‖²."""
    th1_min: float
    """θ1's lower bound, the J_c/θ1min of the robust part P_Lds (eq. 18)."""


@dataclass(frozen=True)
class ARCSetup:
    """The constants of one run's ARC/DRC: gains, bounds, rates, robust-term bounds.

    Built by :meth:`from_config`; the kernels take its record (:mod:`progvalve.records`).
    """

    gains: Gains
    law: LoadLawSetup
    task: ModeParams
    lo: tuple[float, float, float, float]
    hi: tuple[float, float, float, float]
    q_lo: float
    q_hi: float
    theta_m: tuple[float, float, float, float]
    """θ_M = θ_max − θ_min."""
    theta_m_sq: float
    """‖θ_M‖²."""
    gamma: tuple[float, float, float, float]
    """Γ (zero for DRC; θ3, θ4 zero with per-valve adaptation)."""
    gamma_q: float
    delta: float
    """δ: bound of the fast disturbance as an acceleration (eq. 21)."""
    delta_q: float
    """δ_Q: bound of the fast flow error of a chamber, m³/s (eq. 13)."""
    p2_ref_rate_pa_s: float
    per_valve: bool
    c_bound: float
    gamma_c: float
    kappa: float
    """γ_Q/γ4: weight of the regulator's part in the per-valve adaptation function."""
    standard_only: bool
    dt_s: float
    ls_on: bool
    """θ̂1 from the least-squares estimator instead of the gradient law."""
    ls_alpha: float
    """Step of the discrete first-order filters, 1 − e^(−2π f Δt)."""
    ls_lambda: float
    """Forgetting factor per sample."""
    ls_p0: float
    ls_p_max: float
    ls_v_s_m_s: float
    ls_scale: tuple[float, float, float, float, float]
    """Normalising scale of each regressor (the normalised parameter is θ_i·s_i)."""

    @classmethod
    def from_config(cls, boom: BoomParams, cfg: RunConfig) -> ARCSetup:
        a, u = cfg.adaptation, cfg.uncertainty
        adaptive = cfg.controller == "arc"
        per_valve = a.flow_errors == "per_valve"
        bounds = ThetaBounds.from_config(boom, cfg)
        width = bounds.width
        gamma = a.gamma if adaptive else (0.0,) * N_THETA
        gamma_q = a.gamma_q if adaptive else 0.0
        if per_valve:
            gamma = (gamma[0], gamma[1], 0.0, 0.0)
            gamma_q = 0.0
        theta_m_sq = sum(w * w for w in width)
        g = cfg.gains
        law = LoadLawSetup(
            k1=g.k1,
            k2=g.k2,
            eps2=g.eps2,
            delta=u.fast_accel_bound_rad_s2,
            theta_m_sq=theta_m_sq,
            th1_min=bounds.lo[0],
        )
        return cls(
            gains=cfg.gains,
            law=law,
            task=cfg.task,
            lo=bounds.lo,
            hi=bounds.hi,
            q_lo=bounds.q_lo,
            q_hi=bounds.q_hi,
            theta_m=(width[0], width[1], width[2], width[3]),
            theta_m_sq=theta_m_sq,
            gamma=(gamma[0], gamma[1], gamma[2], gamma[3]),
            gamma_q=gamma_q,
            delta=u.fast_accel_bound_rad_s2,
            delta_q=u.fast_flow_bound_lpm * M3_S_PER_LPM,
            p2_ref_rate_pa_s=cfg.task.p2_ref_rate_bar_s * 1.0e5,
            per_valve=per_valve,
            c_bound=u.valve_gain_error_bound,
            gamma_c=a.gamma_valve if adaptive else 0.0,
            kappa=a.gamma_q / a.gamma[3] if a.gamma[3] > 0.0 else 0.0,
            standard_only=cfg.modes == "standard",
            dt_s=cfg.dt_control_s,
            ls_on=adaptive and a.resolved_estimator(cfg.profile) == "least_squares",
            ls_alpha=1.0 - math.exp(-2.0 * math.pi * a.ls_filter_hz * cfg.dt_control_s),
            ls_lambda=math.exp(-cfg.dt_control_s / a.ls_memory_s),
            ls_p0=a.ls_p0,
            ls_p_max=a.ls_p_max,
            ls_v_s_m_s=a.ls_friction_velocity_m_s,
            ls_scale=motion_ls_scales(boom, cfg),
        )


def new_arc_memory(boom: BoomParams, cfg: RunConfig) -> ArcMemory:
    """The controller's memory at t = 0: θ̂(0) clamped to its bounds, set-point P0, the
    least-squares estimator at θ̂1(0) with P = p0 I, the task level in HOLD."""
    bounds = ThetaBounds.from_config(boom, cfg)
    arc = np.zeros(len(ARC_STATE))
    th0 = cfg.adaptation.theta0
    for i in range(N_THETA):
        arc[ARC_STATE.theta1 + i] = min(max(th0[i], bounds.lo[i]), bounds.hi[i])
    arc[ARC_STATE.thetaq] = min(max(th0[3], bounds.q_lo), bounds.q_hi)
    arc[ARC_STATE.p2_ref_pa] = boom.p0_pa
    ls = np.zeros(len(LS_STATE))
    ls[LS_STATE.theta_0] = arc[ARC_STATE.theta1]
    return ArcMemory(
        arc=arc,
        ls=ls,
        ls_p=np.eye(N_LS) * cfg.adaptation.ls_p0,
        modes=new_mode_state(),
        gain=np.ones(5),
    )


def motion_ls_scales(boom: BoomParams, cfg: RunConfig) -> tuple[float, float, float, float, float]:
    """Typical size of each least-squares regressor (docs/model/controller.md,
    §Least-squares motion estimator): g/l_e for the two accelerations, 1 rad/s, ∂x/∂q at
    mid-range, 1 rad/s²."""
    q_mid = 0.5 * (boom.q_min_rad + boom.q_max_rad)
    acc = G_M_S2 / boom.l_e_m
    return (acc, acc, 1.0, abs(kinematics_(boom.record, q_mid)[1]), 1.0)


# -- kernels: projection and adaptation (eq. 7-9) ------------------------------------------


@kernel
def proj_rate(theta_hat: float, rate: float, lo: float, hi: float) -> float:
    """Discontinuous projection Proj_θ̂(•) of eq. (8), one component.

    A component at (or beyond) its upper bound may not grow, one at its lower bound may not
    shrink; otherwise the update passes unchanged.
    """
    if (theta_hat >= hi and rate > 0.0) or (theta_hat <= lo and rate < 0.0):
        return 0.0
    return rate


@kernel
def adapt(theta_hat: float, rate: float, lo: float, hi: float, dt_s: float) -> float:
    """One sampled step of θ̂̇ = Proj(Γτ), eq. (7), one component (``rate`` = Γτ).

    The Euler step is followed by a clamp to [θ_min, θ_max]: in discrete time a component can
    step past its bound within one sample, and P1 of eq. (9) must hold at every sample.
    """
    return min(max(theta_hat + dt_s * proj_rate(theta_hat, rate, lo, hi), lo), hi)


@kernel
def motion_ls_update(
    c: Any, mem: ArcMemory, q: float, qdot: float, jp: float, psi_a: float, w: float, qr_dot: float
) -> tuple[float, float]:
    """One sample of the least-squares estimate of the motion equation; returns (θ̂1, θ̂2).

    docs/model/controller.md, §Least-squares motion estimator: the boom's equation (1), divided
    by the true inertia J, is linear in five parameters,
    q̈ = θ1 ψ_a + θ_w w + θ_v q̇ + θ_c ∂x/∂q tanh(ẋ/v) + θ_0, with ψ_a = (∂x/∂q P_L − G_c −
    D_f q̇)/J_c and θ1 = J_c/J. Both sides pass through the same two first-order filters H;
    the filtered angle's central second difference gives H q̈ one sample late, so it is paired
    with the filtered regressors of the previous sample. Recursive least squares with
    forgetting λ, the covariance bounded by ``ls_p_max`` (no forgetting beyond it), on the
    normalised parameters θ_i s_i; θ̂1 is projected onto its bounds. θ̂2 is what the fitted
    equation adds to the controller's model θ1 ψ + θ2 − w, (θ_w + 1 − θ1) w + θ_v q̇ +
    θ_c ∂x/∂q tanh(ẋ/v) + θ_0, at the backstepping's reference velocity ``qr_dot`` = q̇_d −
    k1 z1 (a compensation of the friction the fit found), projected onto the bounds of θ2.
    ``psi_a`` and ``w`` are ψ_a and w at the sample, as :func:`arc_step` has them.
    """
    S, A = LS_STATE, ARC_STATE
    cs, ps, arc = mem.ls, mem.ls_p, mem.arc
    a = c.ls_alpha
    sc = c.ls_scale
    xdot = jp * qdot
    r0 = psi_a
    r1 = w
    r2 = qdot
    r3 = jp * math.tanh(xdot / c.ls_v_s_m_s)
    r4 = 1.0
    n = cs[S.samples]
    if n == 0.0:
        cs[S.qf1] = cs[S.qf2] = cs[S.qf2_1] = cs[S.qf2_2] = q
        for i, r in enumerate((r0, r1, r2, r3, r4)):
            cs[S.rf1_0 + i] = cs[S.rf2_0 + i] = cs[S.phi_0 + i] = r
        cs[S.samples] = 1.0
        return arc[A.theta1], arc[A.theta2]
    # the filters, H q and H φ
    cs[S.qf1] += a * (q - cs[S.qf1])
    cs[S.qf2] += a * (cs[S.qf1] - cs[S.qf2])
    y = (cs[S.qf2] - 2.0 * cs[S.qf2_1] + cs[S.qf2_2]) / (c.dt_s * c.dt_s)
    cs[S.qf2_2] = cs[S.qf2_1]
    cs[S.qf2_1] = cs[S.qf2]
    # recursive least squares on the normalised parameters, with the previous sample's
    # regressor (ls_phi, normalised here in place)
    run = n >= 2.0
    err = y
    for i in range(N_LS):
        cs[S.phi_0 + i] /= sc[i]
        err -= cs[S.phi_0 + i] * cs[S.theta_0 + i] * sc[i]
    den = c.ls_lambda
    for i in range(N_LS):
        acc = 0.0
        for j in range(N_LS):
            acc += ps[i, j] * cs[S.phi_0 + j]
        cs[S.pphi_0 + i] = acc
        den += cs[S.phi_0 + i] * acc
    for i, r in enumerate((r0, r1, r2, r3, r4)):
        cs[S.rf1_0 + i] += a * (r - cs[S.rf1_0 + i])
        cs[S.rf2_0 + i] += a * (cs[S.rf1_0 + i] - cs[S.rf2_0 + i])
        cs[S.phi_0 + i] = cs[S.rf2_0 + i]
    cs[S.samples] = n + 1.0
    if not run:
        return arc[A.theta1], arc[A.theta2]
    trace = 0.0
    for i in range(N_LS):
        cs[S.theta_0 + i] += cs[S.pphi_0 + i] / den * err / sc[i]
        for j in range(N_LS):
            ps[i, j] -= cs[S.pphi_0 + i] * cs[S.pphi_0 + j] / den
        trace += ps[i, i]
    if trace < c.ls_p_max:
        for i in range(N_LS):
            for j in range(N_LS):
                ps[i, j] /= c.ls_lambda
    th1: float = min(max(cs[S.theta_0], c.lo[0]), c.hi[0])
    cs[S.theta_0] = th1
    jp_d = jp
    th2 = (
        (cs[S.theta_1] + 1.0 - th1) * r1
        + cs[S.theta_2] * qr_dot
        + cs[S.theta_3] * jp_d * math.tanh(jp_d * qr_dot / c.ls_v_s_m_s)
        + cs[S.theta_4]
    )
    th2_clamped: float = min(max(th2, c.lo[1]), c.hi[1])
    return th1, th2_clamped


# -- kernels: step 1, the load force law (eq. 16-21) ---------------------------------------


@kernel
def load_force_law_(
    b: Any,
    law: Any,
    th1: float,
    th2: float,
    q: float,
    qdot: float,
    ref: tuple[float, float, float, float],
    jp: float,
    jpp: float,
) -> tuple[float, float, float, float, float, float, float, float, float]:
    """P_Ld = P_Lda + P_Lds of eq. (18) and (21), with analytic partial derivatives.

    ``jp``, ``jpp`` are ∂x/∂q and ∂²x/∂q² at q. With w(q) = g l_g(q)/l_e² and a_d = q̈_r − z1,
    the adaptive part simplifies to ψ(q, q̇, P_Lda) = (w − θ̂2 + a_d)/θ̂1 and
    ∂x/∂q·P_Lda = G_c + D_f q̇ + J_c (ψ − w). k2s = (‖φ2‖²‖θ_M‖² + δ²)/(2ε2) with
    φ2 = [ψ, 1, 0, 0] (eq. 21). Returns (z1, z2, φ21, k2s, P_Lda, P_Ld, ∂P_Ld/∂q,
    ∂P_Ld/∂q̇, ∂P_Ld/∂t), the last through the reference (q_d, q̇_d, q̈_d, q⃛_d) ``ref``.
    ``law`` is the record of :class:`LoadLawSetup`.
    """
    k1, k2, eps2, delta = law.k1, law.k2, law.eps2, law.delta
    theta_m_sq, th1_min = law.theta_m_sq, law.th1_min
    qd, qd_dot, qd_ddot, qd_dddot = ref
    jc, le2 = b.j_c_kg_m2, b.l_e_m * b.l_e_m
    # reference errors, eq. (16)
    z1 = q - qd
    e_dot = qdot - qd_dot
    z2 = e_dot + k1 * z1
    a_d = qd_ddot - k1 * e_dot - z1  # q̈_r − z1
    # gravity terms
    w = G_M_S2 * payload_arm_m_(b, q) / le2
    w_q = G_M_S2 * payload_arm_dq_(b, q) / le2
    gc = arm_gravity_nm_(b, q)
    gc_q = arm_gravity_dq_(b, q)
    # φ21 and its partials
    phi21 = (w - th2 + a_d) / th1
    phi21_q = (w_q - 1.0) / th1
    phi21_qd = -k1 / th1
    phi21_t = (qd_dddot + k1 * qd_ddot + qd_dot) / th1
    # adaptive model compensation P_Lda, eq. (18)
    n_a = gc + b.d_f_nms_rad * qdot + jc * (phi21 - w)
    p_lda = n_a / jp
    n_a_q = gc_q + jc * (phi21_q - w_q)
    n_a_qd = b.d_f_nms_rad + jc * phi21_qd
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
    z2_t = -qd_ddot - k1 * qd_dot
    p_lds_q = -c * (k2s_scale * phi21_q * z2 + kk * z2_q) / jp + c * kk * z2 * jpp / (jp * jp)
    p_lds_qd = -c * (k2s_scale * phi21_qd * z2 + kk * z2_qd) / jp
    p_lds_t = -c * (k2s_scale * phi21_t * z2 + kk * z2_t) / jp
    return (
        z1,
        z2,
        phi21,
        k2s,
        p_lda,
        p_lda + p_lds,
        p_lda_q + p_lds_q,
        p_lda_qd + p_lds_qd,
        p_lda_t + p_lds_t,
    )


@kernel
def required_load_force_n(
    b: Any, th1: float, th2: float, qd: float, qd_dot: float, qd_ddot: float
) -> float:
    """Load force the reference motion needs under the current estimates (P_Lda at z = 0)."""
    dxdq = kinematics_(b, qd)[1]
    w = G_M_S2 * payload_arm_m_(b, qd) / (b.l_e_m * b.l_e_m)
    psi = (w - th2 + qd_ddot) / th1
    n = arm_gravity_nm_(b, qd) + b.d_f_nms_rad * qd_dot + b.j_c_kg_m2 * (psi - w)
    p_l: float = n / dxdq
    return p_l


# -- kernels: the valve-level controller ----------------------------------------------------


@kernel
def off_side_regulator(
    c: Any,
    b: Any,
    cs: FloatArray,
    jp: float,
    v2: float,
    qdot: float,
    p2: float,
    excited: float,
) -> tuple[float, float]:
    """Desired rod flow Q2M of eq. (11) and the adaptation of θ̂_Q (eq. 14); returns (Q2M, e_p).

    ``excited`` (1 or 0) switches the adaptation on or off (:func:`arc_step`).

    Leaving HSRE the rod is far above P0; its set-point returns to P0 at a bounded rate
    instead of as a step, so e_p stays a regulation error and θ̂_Q does not integrate a
    mode-switch transient (docs/model/controller.md, §Off-side pressure regulator). With a constant
    set-point this is eq. (11); the robust gain kps is that of eq. (13).
    """
    g = c.gains
    beta = b.beta_e_pa
    dt_s = c.dt_s
    step = c.p2_ref_rate_pa_s * dt_s
    p2_ref = cs[ARC_STATE.p2_ref_pa]
    p2_ref_dot = 0.0
    if p2_ref > b.p0_pa + step:
        p2_ref_dot = -c.p2_ref_rate_pa_s
    elif p2_ref < b.p0_pa - step:
        p2_ref_dot = c.p2_ref_rate_pa_s
    p2_ref = p2_ref + p2_ref_dot * dt_s if p2_ref_dot != 0.0 else b.p0_pa
    cs[ARC_STATE.p2_ref_pa] = p2_ref
    e_p = p2 - p2_ref
    bv2 = beta / v2
    theta_qm = c.q_hi - c.q_lo
    kps = bv2 * bv2 * (theta_qm * theta_qm + c.delta_q * c.delta_q) / (2.0 * g.eps_p)
    thq = cs[ARC_STATE.thetaq]
    q2m = b.a2_m2 * jp * qdot - thq + v2 / beta * ((g.kp + kps) * e_p - p2_ref_dot)
    tau_q = -bv2 * e_p
    cs[ARC_STATE.thetaq] = adapt(thq, excited * c.gamma_q * tau_q, c.q_lo, c.q_hi, dt_s)
    return q2m, e_p


@kernel
def adapt_valve_gains(
    c: Any,
    b: Any,
    m: MapBank,
    cs: FloatArray,
    p1: float,
    p2: float,
    v1: float,
    v2: float,
    z3w: float,
    e_p: float,
    mode: int,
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
    beta = b.beta_e_pa
    dps = valve_pressure_drops_(b, p1, p2)
    k1, k2 = beta * b.a1_m2 / v1, beta * b.a2_m2 / v2
    reg = 0.0 if mode == HSRE else -c.kappa * beta / v2 * e_p
    eq3 = 0.0
    eq4 = 0.0
    for i in range(5):
        u_prev = cs[ARC_STATE.u_prev1 + i]
        fm = flow(m, i, dps[i], u_prev) if u_prev > 0.0 else 0.0
        tau = (k1 * S1[i] + k2 * S2[i]) * fm * z3w + reg * S2[i] * fm
        ci = adapt(cs[ARC_STATE.c1 + i], c.gamma_c * tau, -c.c_bound, c.c_bound, c.dt_s)
        cs[ARC_STATE.c1 + i] = ci
        eq3 += S1[i] * ci * fm
        eq4 += S2[i] * ci * fm
    return eq3, eq4


@inlined_kernel
def arc_step(
    c: Any,
    b: Any,
    m: MapBank,
    mem: ArcMemory,
    t_s: float,
    meas: tuple[float, float, float, float],
    ref: tuple[float, float, float, float],
    out: FloatArray,
) -> None:
    """One ARC/DRC sample: mode, Q2M (eq. 11), P_Ld (eq. 18), Q1M (eq. 27), adaptation (31).

    ``c`` is the :class:`ARCSetup` record, ``b`` the machine the controller believes, ``m``
    its maps, ``mem`` its memory; ``meas`` what it measures (q, q̇, P1, P2) and ``ref`` the
    reference (q_d, q̇_d, q̈_d, q⃛_d) at ``t_s``. The commands and logged values go to ``out``
    (:data:`CTRL_OUT`).
    """
    g = c.gains
    beta = b.beta_e_pa
    jc = b.j_c_kg_m2
    cs, ms, gain = mem.arc, mem.modes, mem.gain
    q, qdot, p1, p2 = meas
    qd, qd_dot, qd_ddot, _ = ref
    _, jp, jpp, v1, v2 = kinematics_(b, q)
    th1 = cs[ARC_STATE.theta1]
    th2 = cs[ARC_STATE.theta2]
    th3 = cs[ARC_STATE.theta3]
    th4 = cs[ARC_STATE.theta4]
    z1, z2, phi21, _, _, p_ld, ld_q, ld_qd, ld_t = load_force_law_(
        b, c.law, th1, th2, q, qdot, ref, jp, jpp
    )
    p_l = p1 * b.a1_m2 - p2 * b.a2_m2
    z3 = p_l - p_ld

    # task level; the required load force matters only while the reference moves
    p_l_req = 0.0
    if abs(qd_dot) > c.task.v_moving_rad_s:
        p_l_req = required_load_force_n(b, th1, th2, qd, qd_dot, qd_ddot)
    mode = select_mode(c.task, c.standard_only, b, m, ms, t_s, qd_dot, jp, p_l_req, z1, qdot)
    out[CTRL_OUT.mode] = mode
    out[CTRL_OUT.z1] = z1
    out[CTRL_OUT.z2] = z2
    out[CTRL_OUT.z3] = z3
    out[CTRL_OUT.p_ld_n] = p_ld
    out[CTRL_OUT.theta1_hat] = th1
    out[CTRL_OUT.theta2_hat] = th2
    out[CTRL_OUT.theta3_hat] = th3
    out[CTRL_OUT.theta4_hat] = th4
    if mode == HOLD:
        for i in range(5):
            out[CTRL_OUT.u1_pct + i] = 0.0
        out[CTRL_OUT.q1m_m3_s] = 0.0
        out[CTRL_OUT.q2m_m3_s] = 0.0
        out[CTRL_OUT.thetaq_hat] = cs[ARC_STATE.thetaq]
        return

    # the flow-map errors are excited only while the reference moves: with the least-squares
    # estimator, θ̂3, θ̂4 and θ̂_Q learn nothing at rest, where their regressors hold only
    # noise (docs/model/controller.md, §Least-squares motion estimator)
    excited = 1.0 if (not c.ls_on or abs(qd_dot) > c.task.v_moving_rad_s) else 0.0
    # off-side: rod pressure regulator, eq. (10)-(14); in HSRE the rod follows the head
    e_p = 0.0
    if mode == HSRE:
        q2m = -flow(m, 2, p1 - p2, 100.0)
        if c.per_valve:
            q2m *= 1.0 + cs[ARC_STATE.c3]
        cs[ARC_STATE.p2_ref_pa] = p2
    else:
        q2m, e_p = off_side_regulator(c, b, cs, jp, v2, qdot, p2, excited)
    out[CTRL_OUT.thetaq_hat] = cs[ARC_STATE.thetaq]

    # working side, step 2: Q1M of eq. (27) with Ṗ_Ldc of eq. (24)-(25)
    w = G_M_S2 * payload_arm_m_(b, q) / (b.l_e_m * b.l_e_m)
    psi_a = (jp * p_l - arm_gravity_nm_(b, q) - b.d_f_nms_rad * qdot) / jc  # ψ_a of the LS fit
    psi_pl = psi_a + w
    qddot_hat = th1 * psi_pl + th2 - w
    p_ldc_dot = ld_q * qdot + ld_qd * qddot_hat + ld_t
    sf2 = g.z3_scale_n * g.z3_scale_n
    phi3_1 = sf2 * jp * z2 / jc - ld_qd * psi_pl
    phi3_2 = -ld_qd
    phi3_3 = beta * b.a1_m2 / v1
    phi3_4 = beta * b.a2_m2 / v2
    big_b = beta * (b.a1_m2 / v1 + b.a2_m2 / v2) * c.delta_q + abs(ld_qd) * c.delta
    h3 = (
        abs(phi3_1) * c.theta_m[0]
        + abs(phi3_2) * c.theta_m[1]
        + abs(phi3_3) * c.theta_m[2]
        + abs(phi3_4) * c.theta_m[3]
    ) + big_b
    k3s = h3 * h3 / (4.0 * g.eps3 * sf2)
    q1m = (
        -th3
        + v1
        / b.a1_m2
        * (
            (b.a1_m2 * b.a1_m2 / v1 + b.a2_m2 * b.a2_m2 / v2) * jp * qdot
            - b.a2_m2 / v2 * (q2m + th4)
            + (p_ldc_dot - sf2 * th1 / jc * jp * z2) / beta
        )
        - v1 / (b.a1_m2 * beta) * (g.k3 + k3s) * z3
    )
    out[CTRL_OUT.q1m_m3_s] = q1m
    out[CTRL_OUT.q2m_m3_s] = q2m

    # adaptation, eq. (7) and (31): τ = φ2 z2 + φ3 z3/s_F²
    z3w = z3 / sf2
    dt_s = c.dt_s
    if c.ls_on:
        # the fitted friction and damping at the reference velocity q̇_r = q̇_d − k1 z1 (eq. 16)
        qr_dot = qd_dot - g.k1 * z1
        th1_ls, th2_ls = motion_ls_update(c, mem, q, qdot, jp, psi_a, w, qr_dot)
        cs[ARC_STATE.theta1] = th1_ls
        cs[ARC_STATE.theta2] = th2_ls
    else:
        cs[ARC_STATE.theta1] = adapt(
            th1, c.gamma[0] * (phi21 * z2 + phi3_1 * z3w), c.lo[0], c.hi[0], dt_s
        )
        cs[ARC_STATE.theta2] = adapt(th2, c.gamma[1] * (z2 + phi3_2 * z3w), c.lo[1], c.hi[1], dt_s)
    cs[ARC_STATE.theta3] = adapt(th3, excited * c.gamma[2] * (phi3_3 * z3w), c.lo[2], c.hi[2], dt_s)
    cs[ARC_STATE.theta4] = adapt(th4, excited * c.gamma[3] * (phi3_4 * z3w), c.lo[3], c.hi[3], dt_s)
    if c.per_valve:
        eq3, eq4 = adapt_valve_gains(c, b, m, cs, p1, p2, v1, v2, z3w, e_p, mode)
        out[CTRL_OUT.theta3_hat] = eq3
        out[CTRL_OUT.theta4_hat] = eq4
        for i in range(5):
            gain[i] = 1.0 + cs[ARC_STATE.c1 + i]
    else:
        for i in range(5):
            gain[i] = 1.0
    u = out[CTRL_OUT.u1_pct : CTRL_OUT.u5_pct + 1]
    allocate_commands(mode, q1m, q2m, p1, p2, b, m, gain, u)
    if c.per_valve:
        for i in range(5):
            cs[ARC_STATE.u_prev1 + i] = u[i]


# -- entry points for Python callers ------------------------------------------------------


@dataclass(frozen=True)
class Reference:
    """The desired trajectory at one instant: q_d and its first three derivatives."""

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
    """:class:`LoadForceLaw` at (q, q̇) for the reference ``ref`` (the kernel
    :func:`load_force_law_`)."""
    _, jp, jpp, _, _ = kinematics_(boom.record, float(q))
    if kin is not None:
        jp, jpp = kin.dxdq_m, kin.d2xdq2_m
    law = LoadLawSetup(
        k1=float(k1),
        k2=float(k2),
        eps2=float(eps2),
        delta=float(delta),
        theta_m_sq=float(theta_m_sq),
        th1_min=float(th1_min),
    )
    r = (
        float(ref.q_rad),
        float(ref.qdot_rad_s),
        float(ref.qddot_rad_s2),
        float(ref.qdddot_rad_s3),
    )
    vals = load_force_law_(
        boom.record, to_record(law), float(th1), float(th2), float(q), float(qdot), r,
        float(jp), float(jpp),
    )  # fmt: skip
    return LoadForceLaw(*(float(v) for v in vals))


def proj(
    theta_hat: list[float] | tuple[float, ...],
    v: list[float] | tuple[float, ...],
    lo: tuple[float, ...],
    hi: tuple[float, ...],
) -> list[float]:
    """Proj_θ̂(v) of eq. (8), componentwise (the kernel :func:`proj_rate`)."""
    return [
        float(proj_rate(float(th), float(vi), float(lo[i]), float(hi[i])))
        for i, (th, vi) in enumerate(zip(theta_hat, v))
    ]


def adapt_step(
    theta_hat: list[float],
    gamma: tuple[float, ...],
    tau: list[float],
    lo: tuple[float, ...],
    hi: tuple[float, ...],
    dt_s: float,
) -> list[float]:
    """One sampled step of θ̂̇ = Proj(Γτ), eq. (7), componentwise (the kernel :func:`adapt`)."""
    return [
        float(adapt(float(th), float(g) * float(t), float(lo[i]), float(hi[i]), float(dt_s)))
        for i, (th, g, t) in enumerate(zip(theta_hat, gamma, tau))
    ]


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

    @classmethod
    def from_vector(cls, out: FloatArray) -> ControlOutput:
        """From a :data:`CTRL_OUT` vector."""
        o = CTRL_OUT
        return cls(
            u_pct=[float(x) for x in out[o.u1_pct : o.u5_pct + 1]],
            mode=int(out[o.mode]),
            q1m_m3_s=float(out[o.q1m_m3_s]),
            q2m_m3_s=float(out[o.q2m_m3_s]),
            z1=float(out[o.z1]),
            z2=float(out[o.z2]),
            z3=float(out[o.z3]),
            p_ld_n=float(out[o.p_ld_n]),
            theta_hat=(
                float(out[o.theta1_hat]),
                float(out[o.theta2_hat]),
                float(out[o.theta3_hat]),
                float(out[o.theta4_hat]),
            ),
            thetaq_hat=float(out[o.thetaq_hat]),
        )


class ARCController:
    """Two-level controller: task-level modes plus the valve-level ARC (or DRC).

    The kernel :func:`arc_step` with its memory, for Python callers.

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
        self.setup = ARCSetup.from_config(
            boom, cfg if adaptive == (cfg.controller == "arc") else _as_kind(cfg, adaptive)
        )
        self._rec = to_record(self.setup)
        self._bank = map_bank(maps)
        self.memory = new_arc_memory(boom, cfg)
        self._out = np.zeros(len(CTRL_OUT))

    @property
    def theta_hat(self) -> list[float]:
        return [float(self.memory.arc[ARC_STATE.theta1 + i]) for i in range(N_THETA)]

    @property
    def thetaq_hat(self) -> float:
        return float(self.memory.arc[ARC_STATE.thetaq])

    @property
    def c_hat(self) -> list[float]:
        """Per-valve gain corrections ĉ_i (zero unless per-valve adaptation is on)."""
        return [float(self.memory.arc[ARC_STATE.c1 + i]) for i in range(5)]

    @property
    def mode(self) -> int:
        return int(self.memory.modes[MODE_STATE.mode])

    def step(
        self, t_s: float, q: float, qdot: float, p1: float, p2: float, ref: Reference
    ) -> ControlOutput:
        """One controller sample (:func:`arc_step`)."""
        meas = (float(q), float(qdot), float(p1), float(p2))
        r = (
            float(ref.q_rad),
            float(ref.qdot_rad_s),
            float(ref.qddot_rad_s2),
            float(ref.qdddot_rad_s3),
        )
        b = self.boom.record
        arc_step(self._rec, b, self._bank, self.memory, float(t_s), meas, r, self._out)
        return ControlOutput.from_vector(self._out)


def _as_kind(cfg: RunConfig, adaptive: bool) -> RunConfig:
    return cfg.replace(controller="arc" if adaptive else "drc")
