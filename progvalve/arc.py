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
)
from progvalve.config import Gains, RunConfig
from progvalve.flowmap import FlowMap, MapBank, load_default_flowmap, map_bank
from progvalve.jit import inlined_kernel, kernel
from progvalve.modes import (
    HOLD,
    HSRE,
    LSRR,
    MODE_STATE,
    ModeParams,
    ValveBelief,
    allocate_commands,
    new_mode_state,
    new_valve_belief,
    select_mode,
)
from progvalve.records import index, to_record
from progvalve.units import M3_S_PER_LPM
from progvalve.valveid import (
    N_PARAMS,
    VID_STATE,
    ValveIdMemory,
    identify_valves,
    model_valves,
    new_valve_id_memory,
    valve_estimates,
)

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
        "obs_started",
        "q_hat",
        "v_hat",
        "d_hat",
        "z3_offset",
        "p1_f",
        "p2_f",
        "theta1_rate",
        "theta2_rate",
    ),
    "ArcStateColumns",
)
"""Columns of the ARC/DRC's own memory: θ̂ (eq. 7), θ̂_Q (eq. 14), the off-side set-point, the
velocity observer's angle, speed and acceleration error."""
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
    belief: ValveBelief
    """The valves as the allocation believes them (:class:`~progvalve.modes.ValveBelief`)."""
    vid: ValveIdMemory
    """The per-valve identification (:mod:`progvalve.valveid`)."""
    phi: FloatArray
    """Scratch of the identification (10)."""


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
        *(f"gain_hat_{i}" for i in range(5)),
        *(f"shift_hat_{i}" for i in range(5)),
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
        """Bounds from the payload range, the arm inertia's error bound δ_J, the disturbance
        bound and the flow-error bound (docs/model/controller.md, §Parameters and adaptation):
        θ1 ∈ [J_c/((1 + δ_J) J_c + m_max l_e²), 1/(1 − δ_J)], |θ2| ≤ T_max/((1 − δ_J) J_c)."""
        u = cfg.uncertainty
        d_j = u.resolved_inertia_error_bound(cfg.profile)
        jc = boom.j_c_kg_m2
        th1_min = jc / ((1.0 + d_j) * jc + boom.payload_max_kg * boom.l_e_m**2)
        th1_max = 1.0 / (1.0 - d_j)
        th2 = u.disturbance_bound_nm / ((1.0 - d_j) * jc)
        qb = u.flow_error_bound_lpm * M3_S_PER_LPM
        return cls(lo=(th1_min, -th2, -qb, -qb), hi=(th1_max, th2, qb, qb), q_lo=-qb, q_hi=qb)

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
    ls_lo: tuple[float, float, float, float, float]
    """Lower bound of each least-squares parameter (:func:`motion_ls_bounds`)."""
    ls_hi: tuple[float, float, float, float, float]
    obs_w: float
    """Bandwidth of the velocity observer, rad/s (0: the measured velocity is used)."""
    p_alpha: float
    """Step of the controller's pressure filter, 1 − e^(−2π f Δt) (1 = none)."""
    bumpless_decay: float
    """Factor per sample by which the force error held at leaving HOLD fades out."""
    k_max: float
    """Largest total gain of a pressure loop, 1/s: its bandwidth with the valves' lag and the
    sensors' delay at the phase margin asked for (:func:`loop_bandwidth`)."""
    k_sampled: float
    """The sampling's bound alone, 1/(2 dt), 1/s (:func:`loop_bandwidth`)."""
    vid_alpha: float
    """Step of the per-valve identification's filters, 1 − e^(−2π f Δt)."""
    vid_settle_samples: float
    """Samples a chamber balance must stay usable before it enters the fit (the filters'
    memory)."""
    vid_crack_pct: tuple[float, float, float, float, float]
    """Each valve's cracking command in its catalogue map."""
    vid_margin_pct: float
    """Band about a cracking point in which a valve is neither surely closed nor in the map's
    linear range: the shift bound plus half the play."""
    vid_shift_bound_pct: float
    vid_half_play_pct: float
    vid_lag_s: float
    vid_delay_samples: int
    vid_p_min_pa: float
    """Chamber pressure below which the balances are not used (cavitation)."""
    vid_noise: float
    """Variance of a filtered, normalised chamber flow's error (the fit's weight)."""
    vid_prior: tuple[float, float]
    """Prior spread of a_i = 1 + g_i and of b_i = a_i s_i (%)."""
    park_pct: tuple[float, float, float, float, float]
    """Each valve's parking command (:class:`~progvalve.modes.ValveBelief`), 0 = none."""

    @classmethod
    def from_config(
        cls, boom: BoomParams, cfg: RunConfig, maps: tuple[FlowMap, ...] | None = None
    ) -> ARCSetup:
        """The setup of ``cfg`` on the controller's machine ``boom`` and maps ``maps`` (default
        the shipped catalogue map for every valve)."""
        a, u = cfg.adaptation, cfg.uncertainty
        adaptive = cfg.controller == "arc"
        per_valve = a.flow_errors == "per_valve"
        bounds = ThetaBounds.from_config(boom, cfg)
        width = bounds.width
        sheet = cfg.datasheet.resolved(cfg.profile)
        sensors = cfg.sensors.resolved(cfg.profile)
        p_filter_hz = cfg.gains.resolved_pressure_filter_hz(cfg.profile)
        k_max = loop_bandwidth(
            sheet["valve_lag_s"],
            (sensors["p_filter_hz"], p_filter_hz),
            (sensors["delay_samples"] + 0.5) * cfg.dt_control_s,
            math.radians(cfg.gains.phase_margin_deg),
            cfg.dt_control_s,
        )
        gamma = a.gamma if adaptive else (0.0,) * N_THETA
        gamma_q = a.gamma_q if adaptive else 0.0
        gamma3, gamma4, gamma_q = integrator_rates(
            boom, cfg.gains.z3_scale_n, k_max, gamma[2], gamma[3], gamma_q
        )
        gamma = (gamma[0], gamma[1], gamma3, gamma4)
        theta_m_sq = sum(w * w for w in width)
        if maps is None:
            maps = (load_default_flowmap(),) * 5
        ls_lo, ls_hi = motion_ls_bounds(boom, cfg)
        half_play = 0.5 * sheet["valve_hysteresis_pct"]
        t_filter = 1.0 / (2.0 * math.pi * a.valve_filter_hz)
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
            ls_lo=ls_lo,
            ls_hi=ls_hi,
            bumpless_decay=math.exp(-cfg.dt_control_s / cfg.task.bumpless_s)
            if cfg.task.bumpless_s > 0.0
            else 0.0,
            p_alpha=1.0 - math.exp(-2.0 * math.pi * p_filter_hz * cfg.dt_control_s)
            if p_filter_hz > 0.0
            else 1.0,
            obs_w=2.0 * math.pi * cfg.gains.resolved_observer_hz(cfg.profile),
            k_max=k_max,
            k_sampled=0.5 / cfg.dt_control_s,
            vid_alpha=1.0 - math.exp(-2.0 * math.pi * a.valve_filter_hz * cfg.dt_control_s),
            vid_settle_samples=4.0 * t_filter / cfg.dt_control_s,
            vid_crack_pct=_five(fm.cracking_command_pct for fm in maps),
            vid_margin_pct=u.valve_shift_bound_pct + half_play,
            vid_shift_bound_pct=u.valve_shift_bound_pct,
            vid_half_play_pct=half_play,
            vid_lag_s=sheet["valve_lag_s"],
            vid_delay_samples=int(sensors["delay_samples"]),
            vid_p_min_pa=2.0e5,
            vid_noise=VALVE_ID_NOISE,
            vid_prior=(u.valve_gain_error_bound, u.valve_shift_bound_pct),
            park_pct=_five(
                max(fm.cracking_command_pct - u.valve_shift_bound_pct - half_play, 0.0)
                if cfg.task.park_valves
                else 0.0
                for fm in maps
            ),
        )


VALVE_ID_NOISE = 0.05
"""Variance of the per-valve identification's filtered, normalised flow error (its weight
against the prior; docs/model/controller.md, §Per-valve estimates)."""


def _five(values: Any) -> tuple[float, float, float, float, float]:
    v = [float(x) for x in values]
    return (v[0], v[1], v[2], v[3], v[4])


def loop_bandwidth(
    lag_s: float,
    filters_hz: tuple[float, ...],
    delay_s: float,
    phase_margin_rad: float,
    dt_s: float = 0.0,
) -> float:
    """Gain K (1/s) of an integrating loop K/s behind a first-order lag ``lag_s`` (the
    valves), first-order filters ``filters_hz`` (the pressure sensors', the controller's) and
    a delay ``delay_s``: its crossover ω where the phase margin is ``phase_margin_rad``,

        atan(ω τ_v) + Σ atan(ω τ_f) + ω T = π/2 − PM,

    and at most 1/(2 ``dt_s``) for a loop sampled every ``dt_s``: the sampled loop's pole
    1 − K·dt stays at or above ½, so its error never alternates from one sample to the next,
    with a gain margin of 4 against a chamber stiffer than the controller believes
    (docs/model/controller.md, §Gains that respect the valves). ``inf`` when nothing lags
    and nothing samples.
    """
    taus = [1.0 / (2.0 * math.pi * f) for f in filters_hz if f > 0.0]
    budget = 0.5 * math.pi - phase_margin_rad
    sampled = 0.5 / dt_s if dt_s > 0.0 else math.inf

    def lag(w: float) -> float:
        return math.atan(w * lag_s) + sum(math.atan(w * t) for t in taus) + w * delay_s

    if lag_s <= 0.0 and not taus and delay_s <= 0.0:
        return sampled
    lo, hi = 0.0, 1.0
    while lag(hi) < budget:
        hi *= 2.0
        if hi > 1.0e9:
            return sampled
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if lag(mid) < budget:
            lo = mid
        else:
            hi = mid
    return min(lo, sampled)


def integrator_rates(
    boom: BoomParams, z3_scale_n: float, k_max: float, gamma3: float, gamma4: float,
    gamma_q: float,
) -> tuple[float, float, float]:  # fmt: skip
    """Γ3, Γ4 and γ_Q within the pressure loops' bandwidth
    (docs/model/controller.md, §Integrators within the bandwidth): each flow-error estimate
    integrates its loop's error, and with
    the loop's gain K the pair rings at ω_n² = γ φ² (φ its regressor at the smallest chamber
    volume); ω_n is kept at most K/2 (damping ≥ 1). Γ3 and Γ4 share the head loop, so they
    are scaled together."""
    if not math.isfinite(k_max):
        return gamma3, gamma4, gamma_q
    w2 = (0.5 * k_max) ** 2
    beta = boom.beta_e_pa
    phi3 = beta * boom.a1_m2 / boom.vh1_m3 / z3_scale_n
    phi4 = beta * boom.a2_m2 / boom.vh2_m3 / z3_scale_n
    head = gamma3 * phi3 * phi3 + gamma4 * phi4 * phi4
    f = min(1.0, w2 / head) if head > 0.0 else 1.0
    phi_q = beta / boom.vh2_m3
    gq = min(gamma_q, w2 / (phi_q * phi_q))
    return gamma3 * f, gamma4 * f, gq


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
    u = cfg.uncertainty
    prior = (
        u.valve_gain_error_bound * math.sqrt(cfg.adaptation.gamma_valve),
        u.valve_shift_bound_pct * math.sqrt(cfg.adaptation.gamma_valve),
    )
    delay = int(cfg.sensors.resolved(cfg.profile)["delay_samples"])
    return ArcMemory(
        arc=arc,
        ls=ls,
        ls_p=motion_ls_prior(boom, cfg),
        modes=new_mode_state(),
        belief=new_valve_belief(),
        vid=new_valve_id_memory(delay, prior),
        phi=np.zeros(N_PARAMS),
    )


def motion_ls_scales(boom: BoomParams, cfg: RunConfig) -> tuple[float, float, float, float, float]:
    """Typical size of each least-squares regressor (docs/model/controller.md,
    §Least-squares motion estimator): g/l_e for the two accelerations, 1 rad/s, ∂x/∂q at
    mid-range, 1 rad/s²."""
    q_mid = 0.5 * (boom.q_min_rad + boom.q_max_rad)
    acc = G_M_S2 / boom.l_e_m
    return (acc, acc, 1.0, abs(kinematics_(boom.record, q_mid)[1]), 1.0)


def motion_ls_bounds(
    boom: BoomParams, cfg: RunConfig
) -> tuple[tuple[float, float, float, float, float], tuple[float, float, float, float, float]]:
    """Bounds of the five least-squares parameters from the stated uncertainty
    (docs/model/controller.md, §Least-squares motion estimator): θ1's of eq. (9); the weight
    mismatch θ_w' within δ_J/(1 − δ_J) (the arm inertia's error) plus the disturbance's share;
    damping, seal friction and constant each within the disturbance bound as an acceleration,
    T_max/((1 − δ_J) J_c), at its regressor's typical size."""
    bounds = ThetaBounds.from_config(boom, cfg)
    d_j = cfg.uncertainty.resolved_inertia_error_bound(cfg.profile)
    s = motion_ls_scales(boom, cfg)
    a_d = bounds.hi[1]
    w_b = d_j / (1.0 - d_j) + a_d / s[1]
    lo = (bounds.lo[0], -w_b, -a_d / s[2], -a_d / s[3], -a_d / s[4])
    hi = (bounds.hi[0], w_b, a_d / s[2], a_d / s[3], a_d / s[4])
    return lo, hi


def motion_ls_prior(boom: BoomParams, cfg: RunConfig) -> FloatArray:
    """The least-squares covariance at t = 0 (normalised parameters): ``ls_p0`` for θ1, and
    for each other parameter ``ls_p0`` times the square of its bounds' width relative to
    θ1's (docs/model/controller.md, §Least-squares motion estimator): the stated uncertainty
    decides how a static balance, which cannot tell a payload from a torque, is shared."""
    lo, hi = motion_ls_bounds(boom, cfg)
    s = motion_ls_scales(boom, cfg)
    width = [(h - lo_i) * si for lo_i, h, si in zip(lo, hi, s, strict=True)]
    return np.diag([cfg.adaptation.ls_p0 * (wi / width[0]) ** 2 for wi in width])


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


@inlined_kernel
def motion_ls_update(
    c: Any, mem: ArcMemory, q: float, qdot: float, jp: float, psi_a: float, w: float, qr_dot: float
) -> tuple[float, float]:
    """One sample of the least-squares estimate of the motion equation; returns (θ̂1, θ̂2).

    docs/model/controller.md, §Least-squares motion estimator: the boom's equation (1), divided
    by the true inertia J, is linear in five parameters,
    q̈ + w = θ1 ψ + θ_w' w + θ_v q̇ + θ_c ∂x/∂q tanh(ẋ/v) + θ_0, with ψ = (∂x/∂q P_L − G_c −
    D_f q̇)/J_c + w the controller's own ψ of eq. (15), θ1 = J_c/J and θ_w' the weight the
    nominal arm misses. Both sides pass through the same two first-order filters H; the
    filtered angle's central second difference gives H q̈ one sample late, so it is paired
    with the filtered regressors of the previous sample. Recursive least squares with
    forgetting λ, the covariance bounded by ``ls_p_max`` (no forgetting beyond it), on the
    normalised parameters θ_i s_i, each projected onto its bounds (:func:`motion_ls_bounds`).
    θ̂2 is what the fitted equation adds to the controller's model θ1 ψ + θ2 − w,
    θ_w' w + θ_v q̇ + θ_c ∂x/∂q tanh(ẋ/v) + θ_0, at the backstepping's reference velocity
    ``qr_dot`` = q̇_d − k1 z1 (a compensation of the friction the fit found), projected onto
    the bounds of θ2. ``psi_a`` and ``w`` are ψ − w and w at the sample, as :func:`arc_step`
    has them.
    """
    S, A = LS_STATE, ARC_STATE
    cs, ps, arc = mem.ls, mem.ls_p, mem.arc
    a = c.ls_alpha
    sc = c.ls_scale
    xdot = jp * qdot
    r0 = psi_a + w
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
    # H(q̈ + w) one sample late: the fitted equation's left side (its w is the previous
    # sample's filtered regressor, not yet normalised)
    y = (cs[S.qf2] - 2.0 * cs[S.qf2_1] + cs[S.qf2_2]) / (c.dt_s * c.dt_s) + cs[S.phi_1]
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
    # P stays symmetric (it starts diagonal, and K φᵀP = P φ φᵀP/den is symmetric entry by
    # entry: the product of two entries of P φ does not depend on their order), so each
    # update is computed once per pair and written to both halves
    trace = 0.0
    for i in range(N_LS):
        cs[S.theta_0 + i] += cs[S.pphi_0 + i] / den * err / sc[i]
        for j in range(i, N_LS):
            pij = ps[i, j] - cs[S.pphi_0 + i] * cs[S.pphi_0 + j] / den
            ps[i, j] = pij
            ps[j, i] = pij
        trace += ps[i, i]
    if trace < c.ls_p_max:
        for i in range(N_LS):
            for j in range(i, N_LS):
                pij = ps[i, j] / c.ls_lambda
                ps[i, j] = pij
                ps[j, i] = pij
    # projection onto the stated bounds, every parameter
    for i in range(N_LS):
        cs[S.theta_0 + i] = min(max(cs[S.theta_0 + i], c.ls_lo[i]), c.ls_hi[i])
    th1: float = cs[S.theta_0]
    jp_d = jp
    th2 = (
        cs[S.theta_1] * r1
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
) -> tuple[float, float, float, float, float, float, float, float, float, float, float]:
    """P_Ld = P_Lda + P_Lds of eq. (18) and (21), with analytic partial derivatives.

    ``jp``, ``jpp`` are ∂x/∂q and ∂²x/∂q² at q. With w(q) = g l_g(q)/l_e² and a_d = q̈_r − z1,
    the adaptive part simplifies to ψ(q, q̇, P_Lda) = (w − θ̂2 + a_d)/θ̂1 and
    ∂x/∂q·P_Lda = G_c + D_f q̇ + J_c (ψ − w). k2s = (‖φ2‖²‖θ_M‖² + δ²)/(2ε2) with
    φ2 = [ψ, 1, 0, 0] (eq. 21). Returns (z1, z2, φ21, k2s, P_Lda, P_Ld, ∂P_Ld/∂q,
    ∂P_Ld/∂q̇, ∂P_Ld/∂t, ∂P_Ld/∂θ̂1, ∂P_Ld/∂θ̂2), ∂/∂t through the reference
    (q_d, q̇_d, q̈_d, q⃛_d) ``ref``.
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
    # θ̂1 and θ̂2 enter P_Ld only through φ21: ∂φ21/∂θ̂1 = −φ21/θ̂1, ∂φ21/∂θ̂2 = −1/θ̂1
    p_ld_phi = (jc - c * k2s_scale * z2) / jp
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
        -p_ld_phi * phi21 / th1,
        -p_ld_phi / th1,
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
    p2_target: float,
    excited: float,
) -> tuple[float, float]:
    """Desired rod flow Q2M of eq. (11) and the adaptation of θ̂_Q (eq. 14); returns (Q2M, e_p).

    ``excited`` (1 or 0) switches the adaptation on or off (:func:`arc_step`).

    The set-point moves to ``p2_target`` (P0, or in LSRR what the head can hold) at a bounded
    rate instead of as a step: leaving HSRE the rod is far above P0, and e_p stays a
    regulation error and θ̂_Q does not integrate a mode-switch transient
    (docs/model/controller.md, §Off-side pressure regulator). With a constant set-point this
    is eq. (11); the robust gain kps is that of eq. (13).
    """
    g = c.gains
    beta = b.beta_e_pa
    dt_s = c.dt_s
    step = c.p2_ref_rate_pa_s * dt_s
    p2_ref = cs[ARC_STATE.p2_ref_pa]
    p2_ref_dot = 0.0
    if p2_ref > p2_target + step:
        p2_ref_dot = -c.p2_ref_rate_pa_s
    elif p2_ref < p2_target - step:
        p2_ref_dot = c.p2_ref_rate_pa_s
    p2_ref = p2_ref + p2_ref_dot * dt_s if p2_ref_dot != 0.0 else p2_target
    cs[ARC_STATE.p2_ref_pa] = p2_ref
    e_p = p2 - p2_ref
    bv2 = beta / v2
    theta_qm = c.q_hi - c.q_lo
    kps = bv2 * bv2 * (theta_qm * theta_qm + c.delta_q * c.delta_q) / (2.0 * g.eps_p)
    thq = cs[ARC_STATE.thetaq]
    q2m = b.a2_m2 * jp * qdot - thq + v2 / beta * (min(g.kp + kps, c.k_max) * e_p - p2_ref_dot)
    tau_q = -bv2 * e_p
    cs[ARC_STATE.thetaq] = adapt(thq, excited * c.gamma_q * tau_q, c.q_lo, c.q_hi, dt_s)
    return q2m, e_p


@kernel
def velocity_observer(
    c: Any, b: Any, cs: FloatArray, meas: tuple[float, float, float, float], th1: float,
    th2: float,
) -> float:  # fmt: skip
    """The boom's speed from the measured angle and the motion the pressures drive
    (docs/model/controller.md, §Velocity observer): an extended-state observer of
    q̈ = θ̂1 ψ(q, q̇, P_L) + θ̂2 − w(q) + d (the controller's model, eq. 15, and d what it lacks),
    with its three poles at −``c.obs_w``; returns the speed estimate."""
    A = ARC_STATE
    q_m, qdot_m, p1, p2 = meas
    if cs[A.obs_started] == 0.0:
        cs[A.obs_started] = 1.0
        cs[A.q_hat] = q_m
        cs[A.v_hat] = qdot_m
        cs[A.d_hat] = 0.0
        return qdot_m
    w_o = c.obs_w
    qh, vh, dh = cs[A.q_hat], cs[A.v_hat], cs[A.d_hat]
    _, jp, _, _, _ = kinematics_(b, qh)
    w = G_M_S2 * payload_arm_m_(b, qh) / (b.l_e_m * b.l_e_m)
    psi = jp * (p1 * b.a1_m2 - p2 * b.a2_m2) - arm_gravity_nm_(b, qh) - b.d_f_nms_rad * vh
    acc = th1 * (psi / b.j_c_kg_m2 + w) + th2 - w
    e = q_m - qh
    dt = c.dt_s
    cs[A.d_hat] = dh + dt * w_o * w_o * w_o * e
    cs[A.v_hat] = vh + dt * (acc + dh + 3.0 * w_o * w_o * e)
    cs[A.q_hat] = qh + dt * (vh + 3.0 * w_o * e)
    v_hat: float = cs[A.v_hat]
    return v_hat


@inlined_kernel
def arc_step(
    c: Any,
    b: Any,
    m: MapBank,
    mem: ArcMemory,
    t_s: float,
    meas: tuple[float, float, float, float],
    ref: tuple[float, float, float, float],
    ref_ahead: tuple[float, float, float, float],
    standard: bool,
    out: FloatArray,
) -> None:
    """One ARC/DRC sample: mode, Q2M (eq. 11), P_Ld (eq. 18), Q1M (eq. 27), adaptation (31).

    ``c`` is the :class:`ARCSetup` record, ``b`` the machine the controller believes, ``m``
    its maps, ``mem`` its memory; ``meas`` what it measures (q, q̇, P1, P2), ``ref`` the
    reference (q_d, q̇_d, q̈_d, q⃛_d) at ``t_s`` and ``ref_ahead`` at ``t_s`` +
    ``task.preview_s`` (for the task level); ``standard`` true where the reference asks for
    the standard modes only (:func:`~progvalve.trajectory.standard_at`). The commands and
    logged values go to ``out`` (:data:`CTRL_OUT`).
    """
    g = c.gains
    beta = b.beta_e_pa
    jc = b.j_c_kg_m2
    cs, ms, belief = mem.arc, mem.modes, mem.belief
    gain, shift = belief.gain, belief.shift
    for i in range(5):
        belief.park[i] = c.park_pct[i]
    q, qdot, p1_m, p2_m = meas
    # the controller's own pressure filter
    # (docs/model/controller.md, §Gains that respect the valves);
    # the per-valve identification filters the raw ones itself
    if cs[ARC_STATE.p1_f] == 0.0 and cs[ARC_STATE.p2_f] == 0.0:
        cs[ARC_STATE.p1_f], cs[ARC_STATE.p2_f] = p1_m, p2_m
    cs[ARC_STATE.p1_f] += c.p_alpha * (p1_m - cs[ARC_STATE.p1_f])
    cs[ARC_STATE.p2_f] += c.p_alpha * (p2_m - cs[ARC_STATE.p2_f])
    p1, p2 = cs[ARC_STATE.p1_f], cs[ARC_STATE.p2_f]
    if c.obs_w > 0.0:
        qdot = velocity_observer(
            c, b, cs, (q, qdot, p1, p2), cs[ARC_STATE.theta1], cs[ARC_STATE.theta2]
        )
    # each valve's gain and shift from the chamber balances (docs/model/controller.md,
    # §Per-valve estimates); the catalogue's where they are not estimated
    n_sample = int(mem.vid.v[VID_STATE.samples])
    if c.per_valve and c.gamma_c > 0.0:
        identify_valves(c, b, m, mem.vid, n_sample, q, p1_m, p2_m, mem.phi)
        valve_estimates(mem.vid, gain, shift)
    qd, qd_dot, qd_ddot, _ = ref
    _, jp, jpp, v1, v2 = kinematics_(b, q)
    th1 = cs[ARC_STATE.theta1]
    th2 = cs[ARC_STATE.theta2]
    th3 = cs[ARC_STATE.theta3]
    th4 = cs[ARC_STATE.theta4]
    z1, z2, phi21, _, _, p_ld, ld_q, ld_qd, ld_t, ld_th1, ld_th2 = load_force_law_(
        b, c.law, th1, th2, q, qdot, ref, jp, jpp
    )
    p_l = p1 * b.a1_m2 - p2 * b.a2_m2
    z3 = p_l - p_ld

    # task level; the required load force matters only while the reference moves
    p_l_req = 0.0
    if abs(qd_dot) > c.task.v_moving_rad_s:
        p_l_req = required_load_force_n(b, th1, th2, qd, qd_dot, qd_ddot)
    elif abs(ref_ahead[1]) > c.task.v_moving_rad_s:
        p_l_req = required_load_force_n(b, th1, th2, ref_ahead[0], ref_ahead[1], ref_ahead[2])
    held = ms[MODE_STATE.mode] == HOLD
    mode = select_mode(
        c.task,
        c.standard_only or standard,
        b,
        m,
        ms,
        t_s,
        qd_dot,
        jp,
        p_l_req,
        z1,
        qdot,
        ref_ahead[1],
        p1 - p2,
    )
    # leaving HOLD, the force error of the held pressures fades out (bumpless transfer)
    if held and mode != HOLD:
        cs[ARC_STATE.z3_offset] = z3
    else:
        cs[ARC_STATE.z3_offset] *= c.bumpless_decay
    p_ld += cs[ARC_STATE.z3_offset]
    z3 = p_l - p_ld
    out[CTRL_OUT.mode] = mode
    out[CTRL_OUT.z1] = z1
    out[CTRL_OUT.z2] = z2
    out[CTRL_OUT.z3] = z3
    out[CTRL_OUT.p_ld_n] = p_ld
    out[CTRL_OUT.theta1_hat] = th1
    out[CTRL_OUT.theta2_hat] = th2
    out[CTRL_OUT.theta3_hat] = th3
    out[CTRL_OUT.theta4_hat] = th4
    for i in range(5):
        out[CTRL_OUT.gain_hat_0 + i] = gain[i] - 1.0
        out[CTRL_OUT.shift_hat_0 + i] = shift[i]
    w = G_M_S2 * payload_arm_m_(b, q) / (b.l_e_m * b.l_e_m)
    psi_a = (jp * p_l - arm_gravity_nm_(b, q) - b.d_f_nms_rad * qdot) / jc  # ψ − w, eq. (15)
    dt_s = c.dt_s
    if c.ls_on:
        # the motion fit learns in every mode, HOLD too: a static balance carries the payload's
        # weight; the friction and damping it found act at the reference velocity
        # q̇_r = q̇_d − k1 z1 (eq. 16)
        qr_dot = qd_dot - g.k1 * z1
        th1_ls, th2_ls = motion_ls_update(c, mem, q, qdot, jp, psi_a, w, qr_dot)
        cs[ARC_STATE.theta1_rate] = (th1_ls - th1) / dt_s
        cs[ARC_STATE.theta2_rate] = (th2_ls - th2) / dt_s
        cs[ARC_STATE.theta1] = th1_ls
        cs[ARC_STATE.theta2] = th2_ls
    if mode == HOLD:
        for i in range(5):
            out[CTRL_OUT.u1_pct + i] = 0.0
        out[CTRL_OUT.q1m_m3_s] = 0.0
        out[CTRL_OUT.q2m_m3_s] = 0.0
        out[CTRL_OUT.thetaq_hat] = cs[ARC_STATE.thetaq]
        if c.per_valve:
            model_valves(c, mem.vid, n_sample, out[CTRL_OUT.u1_pct : CTRL_OUT.u5_pct + 1])
        return

    # the flow-map errors are excited only while the reference moves: with the least-squares
    # estimator, θ̂3, θ̂4 and θ̂_Q learn nothing at rest, where their regressors hold only
    # noise (docs/model/controller.md, §Least-squares motion estimator)
    excited = 1.0 if (not c.ls_on or abs(qd_dot) > c.task.v_moving_rad_s) else 0.0
    # off-side: rod pressure regulator, eq. (10)-(14); in HSRE the rod follows the head
    if mode == HSRE:
        # the rod's outflow is the piston's displacement: it all goes through valve 3
        q2m = b.a2_m2 * jp * qdot
        cs[ARC_STATE.p2_ref_pa] = p2
    else:
        p2_target = b.p0_pa
        if ms[MODE_STATE.rod_rising] != 0.0:
            # HSRE waits for the rod to reach the head's pressure (select_mode): both are raised
            # to where joined they carry the desired load force, P_Ld = P (A1 − A2)
            p2_target = max(b.p0_pa, p_ld / (b.a1_m2 - b.a2_m2))
        elif mode == LSRR:
            # fed from the head: at most what the measured head pressure can hold
            dp3 = ms[MODE_STATE.dp3_full_pa]
            p2_max = (p_ld - dp3 * b.a1_m2) / (b.a1_m2 - b.a2_m2)
            p2_target = min(b.p0_pa, max(p2_max, c.task.rod_min_fraction * b.p0_pa))
        q2m, _ = off_side_regulator(c, b, cs, jp, v2, qdot, p2, p2_target, excited)
    out[CTRL_OUT.thetaq_hat] = cs[ARC_STATE.thetaq]

    # working side, step 2: Q1M of eq. (27) with Ṗ_Ldc of eq. (24)-(25)
    psi_pl = psi_a + w
    qddot_hat = th1 * psi_pl + th2 - w
    p_ldc_dot = ld_q * qdot + ld_qd * qddot_hat + ld_t
    if c.ls_on:
        # the least-squares θ̂1, θ̂2 are not the Lyapunov design's: their rates (over the last
        # sample) are known and enter Ṗ_Ldc
        # (docs/model/controller.md, §Least-squares motion estimator)
        p_ldc_dot += ld_th1 * cs[ARC_STATE.theta1_rate] + ld_th2 * cs[ARC_STATE.theta2_rate]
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
    k3_total = min(g.k3 + k3s, c.k_max)
    if mode == HSRE:
        # valve 3 fully open joins the chambers: P2 ≈ P1, and the head's inflow from the
        # supply, Q1M − Q2M, drives P_L ≈ P1 (A1 − A2) through the volume V1 + V2
        # (docs/model/controller.md, §Regeneration)
        # (docs/model/controller.md, §Regeneration); within one sample the head alone takes
        # the feedback flow, before valve 3 equalises the chambers, so that flow keeps the
        # head's own loop within the sampling's bound
        a_r = b.a1_m2 - b.a2_m2
        v_r = v1 + v2
        fb = min(v_r / a_r * k3_total, v1 / b.a1_m2 * c.k_sampled)
        q1m = (
            q2m
            + a_r * jp * qdot
            - (th3 - th4)
            + v_r / (a_r * beta) * (p_ldc_dot - sf2 * th1 / jc * jp * z2)
            - fb / beta * z3
        )
    else:
        q1m = (
            -th3
            + v1
            / b.a1_m2
            * (
                (b.a1_m2 * b.a1_m2 / v1 + b.a2_m2 * b.a2_m2 / v2) * jp * qdot
                - b.a2_m2 / v2 * (q2m + th4)
                + (p_ldc_dot - sf2 * th1 / jc * jp * z2) / beta
            )
            - v1 / (b.a1_m2 * beta) * k3_total * z3
        )
    out[CTRL_OUT.q1m_m3_s] = q1m
    out[CTRL_OUT.q2m_m3_s] = q2m

    # adaptation, eq. (7) and (31): τ = φ2 z2 + φ3 z3/s_F²
    z3w = z3 / sf2
    if not c.ls_on:
        cs[ARC_STATE.theta1] = adapt(
            th1, c.gamma[0] * (phi21 * z2 + phi3_1 * z3w), c.lo[0], c.hi[0], dt_s
        )
        cs[ARC_STATE.theta2] = adapt(th2, c.gamma[1] * (z2 + phi3_2 * z3w), c.lo[1], c.hi[1], dt_s)
    if mode == HSRE:
        # the joined chambers: the head's flow error enters ż3 through β (A1 − A2)/(V1 + V2);
        # the rod's has no equation of its own and holds
        phi3_3 = beta * (b.a1_m2 - b.a2_m2) / (v1 + v2)
        phi3_4 = 0.0
    cs[ARC_STATE.theta3] = adapt(th3, excited * c.gamma[2] * (phi3_3 * z3w), c.lo[2], c.hi[2], dt_s)
    cs[ARC_STATE.theta4] = adapt(th4, excited * c.gamma[3] * (phi3_4 * z3w), c.lo[3], c.hi[3], dt_s)
    u = out[CTRL_OUT.u1_pct : CTRL_OUT.u5_pct + 1]
    band = c.task.flow_band_lpm * M3_S_PER_LPM
    allocate_commands(mode, q1m, q2m, p1, p2, b, m, belief, ms, band, u)
    if c.per_valve:
        model_valves(c, mem.vid, n_sample, u)


# -- entry points for Python callers ------------------------------------------------------


@dataclass(frozen=True)
class Reference:
    """The desired trajectory at one instant: q_d and its first three derivatives."""

    q_rad: float
    qdot_rad_s: float
    qddot_rad_s2: float
    qdddot_rad_s3: float

    def as_tuple(self) -> tuple[float, float, float, float]:
        """(q_d, q̇_d, q̈_d, q⃛_d) as the kernels take it."""
        return (
            float(self.q_rad),
            float(self.qdot_rad_s),
            float(self.qddot_rad_s2),
            float(self.qdddot_rad_s3),
        )


@dataclass(frozen=True)
class LoadForceLaw:
    """The virtual control P_Ld of step 1 (eq. 16-21) and its partial derivatives.

    ``dq``, ``dqdot`` and ``dt`` are ∂P_Ld/∂q, ∂P_Ld/∂q̇ and ∂P_Ld/∂t (the last through the
    reference q_d, q̇_d, q̈_d, q⃛_d), used in Ṗ_Ldc of eq. (24); ``dth1``, ``dth2`` those by
    θ̂1 and θ̂2 (their rates enter Ṗ_Ldc with the least-squares estimator).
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
    dth1: float
    """∂P_Ld/∂θ̂1."""
    dth2: float
    """∂P_Ld/∂θ̂2."""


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
    def valve_gain_hat(self) -> list[float]:
        """Per-valve gain errors ĝ_i (zero unless per-valve adaptation is on)."""
        return [float(g) - 1.0 for g in self.memory.belief.gain]

    @property
    def valve_shift_hat_pct(self) -> list[float]:
        """Per-valve dead-band shifts ŝ_i, % (zero unless per-valve adaptation is on)."""
        return [float(s) for s in self.memory.belief.shift]

    @property
    def mode(self) -> int:
        return int(self.memory.modes[MODE_STATE.mode])

    def step(
        self,
        t_s: float,
        q: float,
        qdot: float,
        p1: float,
        p2: float,
        ref: Reference,
        ref_ahead: Reference | None = None,
        standard: bool = False,
    ) -> ControlOutput:
        """One controller sample (:func:`arc_step`); ``ref_ahead`` is the reference
        ``task.preview_s`` later (default ``ref``); ``standard`` asks for the standard modes
        only at this sample."""
        meas = (float(q), float(qdot), float(p1), float(p2))
        r = ref.as_tuple()
        ra = r if ref_ahead is None else ref_ahead.as_tuple()
        b, rec, out = self.boom.record, self._rec, self._out
        arc_step(rec, b, self._bank, self.memory, float(t_s), meas, r, ra, bool(standard), out)
        return ControlOutput.from_vector(self._out)


def _as_kind(cfg: RunConfig, adaptive: bool) -> RunConfig:
    return cfg.replace(controller="arc" if adaptive else "drc")
