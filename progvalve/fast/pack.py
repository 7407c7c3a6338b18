"""Pack a run (config, boom, five flow maps) into the flat arrays of the compiled kernel.

Everything the reference evaluates from constants alone (A1², l_e², the θ bounds, the
lag factors e^(−dt/τ), the off-side robust gain's numerator, ...) is computed here in Python
with the same expressions as :mod:`progvalve.sim`, :mod:`progvalve.arc`, :mod:`progvalve.modes`
and :mod:`progvalve.valves`, so the kernel starts from bit-identical constants.

This module needs numpy only; the kernel that consumes its output needs numba.

The flow maps are one array with a row per valve (:func:`pack_flowmaps`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from progvalve.arc import ThetaBounds
from progvalve.boom import G_M_S2, BoomParams
from progvalve.config import RunConfig
from progvalve.errors import ConfigError
from progvalve.fast import layout as lay
from progvalve.fast.layout import FloatArray
from progvalve.flowmap import FlowMap
from progvalve.sim import initial_state
from progvalve.trajectory import Trajectory
from progvalve.units import M3_S_PER_LPM
from progvalve.valves import N_VALVES


@dataclass(frozen=True, eq=False)
class PackedRun:
    """One run as flat arrays for :func:`progvalve.fast.kernel` (layout: :mod:`.layout`).

    Attributes
    ----------
    par:
        Run constants, shape (N_PAR,).
    state0:
        State at t = 0, shape (N_STATE,); copy it before running.
    maps:
        The five valves' flow maps and true-valve gains, 1-D (blocks at ``P_MAP_ROW``). The kernel
        writes its per-sample scratch into it, always before reading it, so a packed run
        can be run again.
    traj_coef:
        The trajectory's cubic segments within one cycle, (t0, c0, c1, c2, c3, 2c2, 3c3, 6c3)
        each with t0 its start time (s), shape (n_seg, 8).
    noise:
        Standard-normal sensor noise, shape (n + 1, 3) (q, P1, P2 per sample) or (0, 3).
    n_samples:
        Controller samples n = duration/dt; the run has n + 1 (t = 0 … duration).
    n_log:
        Columns of the log, n // log_every + 1.
    """

    par: FloatArray
    state0: FloatArray
    maps: FloatArray
    traj_coef: FloatArray
    noise: FloatArray
    n_samples: int
    n_log: int


def pack_flowmaps(
    maps: tuple[FlowMap, ...], gains: tuple[float, ...]
) -> tuple[FloatArray, tuple[int, ...]]:
    """The five catalogue maps as one flat array, a block per valve (layout: :mod:`.layout`).

    ``gains`` are the true valves' 1 + gain_error. Each block holds the header ``M_*``, then
    c, Δc, ΔP, Δ(ΔP), K at 100 %, K and ΔK (row-major, stride n_u), then n_dp entries of
    scratch for the conductances at the held command. Returns the array and where each
    valve's block starts.
    """
    if len(maps) != N_VALVES:
        raise ConfigError("valve_maps", f"need exactly {N_VALVES} maps, got {len(maps)}")
    flat: list[float] = []
    starts: list[int] = []
    for fm, gain in zip(maps, gains, strict=True):
        # the precomputed tables of FlowMap itself, so both engines read the same numbers
        c_l, dc_l, dp_l, ddp_l = fm._c_l, fm._dc_l, fm._dp_l, fm._ddp_l
        k_l, dk_l = fm._k_l, fm._dk_l
        n_u, n_dp = len(c_l), len(dp_l)
        j = n_u - 2
        kfull = []
        for i in range(n_dp):
            # flow_scalar at u ≥ c[-1]: segment j = n_u − 2 with weight w = 1.0
            kf = k_l[i][j] + 1.0 * dk_l[i][j]
            if kf > k_l[i][j + 1]:
                kf = k_l[i][j + 1]
            kfull.append(kf)
        start = len(flat)
        header = [0.0] * lay.M_HEADER
        body: list[float] = []
        for slot, block in (
            (lay.M_OFF_C, c_l),
            (lay.M_OFF_DC, [*dc_l, 0.0]),
            (lay.M_OFF_DP, dp_l),
            (lay.M_OFF_DDP, [*ddp_l, 0.0]),
            (lay.M_OFF_KFULL, kfull),
            (lay.M_OFF_K, [x for row in k_l for x in row]),
            (lay.M_OFF_DK, [x for row in dk_l for x in [*row, 0.0]]),
            (lay.M_OFF_KC, [0.0] * n_dp),
        ):
            header[slot] = float(start + lay.M_HEADER + len(body))
            body.extend(block)
        header[lay.M_N_U] = n_u
        header[lay.M_N_DP] = n_dp
        header[lay.M_REG_D] = fm.dp_reg_pa
        header[lay.M_REG_C1] = fm._reg_c1
        header[lay.M_GAIN] = gain
        header[lay.M_MONOTONE] = 1.0 if _full_open_monotone(fm, kfull) else 0.0
        flat.extend(header)
        flat.extend(body)
        starts.append(start)
    return np.array(flat, dtype=np.float64), tuple(starts)


def _full_open_monotone(fm: FlowMap, kfull: list[float]) -> bool:
    """Whether f_m(a, 100 %) = K(a)·g(a) is non-decreasing for a ≥ 0 (SPEC §3 interpolation).

    Below the first curve K is constant and g increasing (√a, or the laminar cubic, whose
    slope c1·(5 − 3(a/d)²) > 0 for a < d); beyond the last curve K is constant; between
    curves K is linear and (K√a)' ∝ K + 2aK', linear in a, so its sign is checked at both
    ends of each segment (with a small margin against rounding).
    """
    dps = fm._dp_l
    if fm.dp_reg_pa > dps[0] or min(kfull) < 0.0:
        return False
    for i in range(len(dps) - 1):
        slope = (kfull[i + 1] - kfull[i]) / (dps[i + 1] - dps[i])
        for a, k in ((dps[i], kfull[i]), (dps[i + 1], kfull[i + 1])):
            if k + 2.0 * a * slope < 1.0e-9 * k:
                return False
    return True


def pack_run(cfg: RunConfig, boom: BoomParams, maps: tuple[FlowMap, ...]) -> PackedRun:
    """Flat arrays of one run; ``cfg`` must already be validated against ``boom``."""
    b = boom
    p = np.zeros(lay.N_PAR)

    def put(name: str, value: float) -> None:
        p[lay.PAR[name]] = value

    # boom (SPEC §2), with the products boom.py and arc.py form in Python
    put("a1", b.a1_m2)
    put("a2", b.a2_m2)
    put("a1_minus_a2", b.a1_m2 - b.a2_m2)
    put("a1_sq", b.a1_m2**2)
    put("a2_sq", b.a2_m2**2)
    put("a2_over_a1", b.a2_m2 / b.a1_m2)
    put("stroke", b.stroke_m)
    put("vh1", b.vh1_m3)
    put("vh2", b.vh2_m3)
    put("beta", b.beta_e_pa)
    put("ps", b.p_supply_pa)
    put("pr", b.p_tank_pa)
    put("p0", b.p0_pa)
    put("jc", b.j_c_kg_m2)
    put("le", b.l_e_m)
    put("le2", b.l_e_m**2)
    put("lg_phase", b.l_g_phase_rad)
    put("mgr", b.g_c_mass_kg * G_M_S2 * b.g_c_arm_m)
    put("neg_mgr", -b.g_c_mass_kg * G_M_S2 * b.g_c_arm_m)
    put("gc_phase", b.g_c_phase_rad)
    put("df", b.d_f_nms_rad)
    ab = b.a_m * b.b_m
    put("ab", ab)
    put("two_ab", 2.0 * ab)
    put("a2_plus_b2", b.a_m**2 + b.b_m**2)
    put("alpha0", b.alpha0_rad)
    put("x_min", b.x_min_m)
    q_min, q_max = b.q_min_rad, b.q_max_rad
    put("q_min", q_min)
    put("q_max", q_max)
    put("ten_ps", 10.0 * b.p_supply_pa)
    put("g", G_M_S2)

    # run
    put("payload_g", cfg.payload_kg * G_M_S2)
    put("inertia", b.j_c_kg_m2 + cfg.payload_kg * b.l_e_m**2)
    put("dist_nm", cfg.disturbance_nm)
    put("dist_amp_nm", cfg.disturbance_amp_nm)
    put("dist_omega", 2.0 * math.pi * cfg.disturbance_freq_hz)
    put("offset1", cfg.flow_offset_lpm[0] * M3_S_PER_LPM)
    put("offset2", cfg.flow_offset_lpm[1] * M3_S_PER_LPM)
    put("noise_q", cfg.sensor_noise_q_rad)
    put("noise_p", cfg.sensor_noise_p_pa)
    dt = cfg.dt_control_s
    h = dt / cfg.plant_substeps
    n = round(cfg.duration_s / dt)
    put("dt", dt)
    put("h", h)
    put("half_h", 0.5 * h)
    put("h_over_6", h / 6.0)
    put("substeps", cfg.plant_substeps)
    put("log_every", cfg.log_every)
    put("n_samples", n)
    controller = {"arc": lay.CTRL_ARC, "drc": lay.CTRL_DRC, "pid": lay.CTRL_PID}[cfg.controller]
    put("controller", controller)
    put("standard_only", 1.0 if cfg.modes == "standard" else 0.0)

    # ARC (SPEC §5.2-5.4), as ARCController.__init__ sets it up
    g = cfg.gains
    for name in ("k1", "k2", "k3", "kp", "eps2", "eps3", "eps_p"):
        put(name, getattr(g, name))
    put("sf2", g.z3_scale_n * g.z3_scale_n)
    adaptive = cfg.controller == "arc"
    gamma = cfg.adaptation.gamma if adaptive else (0.0,) * 4
    for i in range(4):
        p[lay.P_GAMMA + i] = gamma[i]
    put("gamma_q", cfg.adaptation.gamma_q if adaptive else 0.0)
    bounds = ThetaBounds.from_config(b, cfg)
    width = bounds.width
    for i in range(4):
        p[lay.P_LO + i] = bounds.lo[i]
        p[lay.P_HI + i] = bounds.hi[i]
        p[lay.P_THM + i] = width[i]
    put("q_lo", bounds.q_lo)
    put("q_hi", bounds.q_hi)
    put("theta_m_sq", sum(w * w for w in width))
    u = cfg.uncertainty
    delta_q = u.fast_flow_bound_lpm * M3_S_PER_LPM
    put("delta", u.fast_accel_bound_rad_s2)
    put("delta_q", delta_q)
    theta_qm = bounds.q_hi - bounds.q_lo
    put("theta_qm", theta_qm)
    put("kps_num", theta_qm**2 + delta_q**2)
    rate = cfg.task.p2_ref_rate_bar_s * 1.0e5
    put("p2_ref_rate", rate)
    put("p2_ref_step", rate * dt)

    # task level (modes.ModeSelector)
    t = cfg.task
    put("v_moving", t.v_moving_rad_s)
    put("min_dwell", t.min_dwell_s)
    put("enter_margin", t.enter_margin)
    put("leave_margin", t.leave_margin)
    put("hold_tol", t.hold_tol_rad)
    put("two_hold_tol", 2.0 * t.hold_tol_rad)
    put("hold_vel", t.hold_vel_rad_s)
    put("hold_settle", t.hold_settle_s)
    put("p0_need", 0.2 * b.p0_pa)

    # PID baseline
    put("pid_kp", cfg.pid.kp_1_s)
    put("pid_ki", cfg.pid.ki_1_s2)
    put("pid_kd", cfg.pid.kd)
    put("pid_kff", cfg.pid.kff)
    for i in range(4):
        p[lay.P_THETA0 + i] = cfg.adaptation.theta0[i]

    # true valves (valves.TrueValveBank)
    for i, e in enumerate(cfg.valves):
        p[lay.P_GAIN + i] = 1.0 + e.gain_error
        p[lay.P_SHIFT + i] = e.deadband_shift_pct
        p[lay.P_HALF_PLAY + i] = 0.5 * e.hysteresis_pct
        p[lay.P_LAG + i] = e.lag_s
        p[lay.P_LAG_DECAY + i] = math.exp(-dt / e.lag_s) if e.lag_s > 0.0 else 0.0

    # trajectory (SPEC §4): the segment table of Trajectory itself
    traj = Trajectory(cfg.trajectory)
    put("tr_hold", traj._hold_s)
    put("tr_q_start", traj._q_start)
    put("tr_constant", 1.0 if traj._constant else 0.0)
    put("tr_cycle", traj._cycle_s)
    put("tr_n_seg", len(traj._starts))
    traj_coef = np.array(traj._table, dtype=np.float64).reshape(len(traj._starts), 8)

    # flow maps, with the true valves' gains
    flat_maps, rows = pack_flowmaps(maps, tuple(1.0 + e.gain_error for e in cfg.valves))
    for v, row in enumerate(rows):
        p[lay.P_MAP_ROW + v] = row

    # initial state, as simulate() builds it
    qd0 = traj.eval_scalar(0.0)[0]
    q0 = min(max(qd0 + cfg.q0_offset_rad, q_min), q_max)
    put("q0", q0)
    s = np.zeros(lay.N_STATE)
    s[lay.S_X : lay.S_X + 4] = initial_state(b, cfg, q0)
    lo, hi = bounds.lo, bounds.hi
    for i, th in enumerate(cfg.adaptation.theta0):
        s[lay.S_THETA + i] = min(max(th, lo[i]), hi[i])
    s[lay.S_THETAQ] = min(max(cfg.adaptation.theta0[3], bounds.q_lo), bounds.q_hi)
    s[lay.S_P2_REF] = b.p0_pa
    s[lay.S_MODE] = lay.MODE_HOLD
    s[lay.S_LAST_SWITCH] = -math.inf
    s[lay.S_LAST_MOTION] = lay.MODE_HOLD

    # sensor noise: the reference draws q, P1, P2 per sample from default_rng(seed)
    if cfg.sensor_noise_q_rad > 0.0 or cfg.sensor_noise_p_pa > 0.0:
        rng = np.random.default_rng(cfg.seed)
        noise = rng.standard_normal(3 * (n + 1)).reshape(n + 1, 3)
    else:
        noise = np.zeros((0, 3))

    return PackedRun(
        par=p,
        state0=s,
        maps=flat_maps,
        traj_coef=traj_coef,
        noise=noise,
        n_samples=n,
        n_log=n // cfg.log_every + 1,
    )
