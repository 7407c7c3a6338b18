"""Layout of the flat arrays the compiled kernel works on.

The kernel takes no Python objects: :mod:`progvalve.fast.pack` turns a run config, the boom and
the five flow maps into float64 vectors, and these names give the index of every entry. The
kernel modules import them as module constants, which the compiler freezes into the machine
code.

Vectors
-------
``par`` (float64, ``N_PAR``)
    Run constants: machine, gains, bounds, task-level settings, valve errors and the
    precomputed products the reference evaluates in Python (same operations, same order).
``state`` (float64, ``N_STATE``)
    Everything a run carries from one controller sample to the next (a chunked run hands it
    from one kernel call to the next), then the latest controller output (``O_*``).
``maps`` (float64, 1-D)
    The five valves' flow maps, one block each starting at ``par[P_MAP_ROW + v]``: a header
    (``M_*`` below, relative to the block), then the grid tables at the absolute offsets the
    header gives (:func:`progvalve.fast.pack.pack_flowmaps`), then room for the
    conductances of the held command (``M_OFF_KC``) that the plant reuses within a sample.
``log`` (float64, ``(N_SERIES, n_log)``)
    Row ``c`` is series ``SERIES_NAMES[c]`` of :mod:`progvalve.sim`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from progvalve.sim import SERIES_NAMES

FloatArray = NDArray[np.float64]

N_SERIES = len(SERIES_NAMES)

# -- controller kinds, modes, status codes ---------------------------------------------------

CTRL_ARC = 0
CTRL_DRC = 1
CTRL_PID = 2

MODE_HOLD = 0
MODE_SE = 1
MODE_HSRE = 2
MODE_SR = 3
MODE_LSRR = 4

RUN_PAUSED = 0
"""The kernel stopped at the end of its chunk; call it again from ``state``."""
RUN_DONE = 1
RUN_NONFINITE = 2
RUN_DIVERGED = 3


def _names(*names: str) -> dict[str, int]:
    return {n: i for i, n in enumerate(names)}


# -- maps: header of each valve's row ------------------------------------------------------

M_N_U = 0
"""Number of grid commands n_u."""
M_N_DP = 1
"""Number of ΔP curves n_dp."""
M_REG_D = 2
"""Half-width d of the laminar branch, Pa."""
M_REG_C1 = 3
"""1/(4√d)."""
M_GAIN = 4
"""1 + gain_error of the true valve."""
M_OPEN = 5
"""Scratch: 1.0 while the held command opens the valve (u_eff > 0), else 0.0."""
M_OFF_C = 6
"""Index (in ``maps``) of the grid commands c (%), n_u entries; the offsets are absolute."""
M_OFF_DC = 7
"""Offset of c[j+1] − c[j], n_u − 1 entries."""
M_OFF_DP = 8
"""Offset of the curve pressure drops (Pa), n_dp entries."""
M_OFF_DDP = 9
"""Offset of dp[i+1] − dp[i], n_dp − 1 entries."""
M_OFF_KFULL = 10
"""Offset of each curve's conductance at 100 % command (as flow_scalar gets it), n_dp."""
M_OFF_K = 11
"""Offset of the conductance K = Q/√ΔP, row-major (n_dp, n_u): K[i, j] at + i·n_u + j."""
M_OFF_DK = 12
"""Offset of K[i, j+1] − K[i, j], row-major with the same stride n_u (last column unused)."""
M_OFF_KC = 13
"""Offset of the scratch conductances of each curve at the held command, n_dp entries."""
M_MONOTONE = 14
"""1.0 if f_m(ΔP, 100 %) is non-decreasing in ΔP ≥ 0 (lets full_open_dp skip evaluations)."""
M_HINT = 15
"""Scratch: the ΔP segment the plant's last flow evaluation of this valve fell in."""
M_HEADER = 16

# -- par: run constants ----------------------------------------------------------------------

PAR_NAMES = (
    # boom (SPEC §2)
    "a1",
    "a2",
    "a1_minus_a2",
    "a1_sq",
    "a2_sq",
    "a2_over_a1",
    "stroke",
    "vh1",
    "vh2",
    "beta",
    "ps",
    "pr",
    "p0",
    "jc",
    "le",
    "le2",
    "lg_phase",
    "mgr",
    "neg_mgr",
    "gc_phase",
    "df",
    "ab",
    "two_ab",
    "a2_plus_b2",
    "alpha0",
    "x_min",
    "q_min",
    "q_max",
    "ten_ps",
    "g",
    # run
    "payload_g",
    "inertia",
    "dist_nm",
    "dist_amp_nm",
    "dist_omega",
    "offset1",
    "offset2",
    "noise_q",
    "noise_p",
    "dt",
    "h",
    "half_h",
    "h_over_6",
    "substeps",
    "log_every",
    "n_samples",
    "q0",
    "controller",
    "standard_only",
    # ARC gains and bounds (SPEC §5.2-5.4)
    "k1",
    "k2",
    "k3",
    "kp",
    "eps2",
    "eps3",
    "eps_p",
    "sf2",
    "gamma1",
    "gamma2",
    "gamma3",
    "gamma4",
    "gamma_q",
    "lo1",
    "lo2",
    "lo3",
    "lo4",
    "hi1",
    "hi2",
    "hi3",
    "hi4",
    "q_lo",
    "q_hi",
    "thm1",
    "thm2",
    "thm3",
    "thm4",
    "theta_m_sq",
    "delta",
    "delta_q",
    "theta_qm",
    "kps_num",
    "p2_ref_rate",
    "p2_ref_step",
    # task level (modes.ModeParams)
    "v_moving",
    "min_dwell",
    "enter_margin",
    "leave_margin",
    "hold_tol",
    "two_hold_tol",
    "hold_vel",
    "hold_settle",
    "p0_need",
    # PID baseline
    "pid_kp",
    "pid_ki",
    "pid_kd",
    "pid_kff",
    "theta0_1",
    "theta0_2",
    "theta0_3",
    "theta0_4",
    # true valves (valves.TrueValveBank), five entries each
    "gain_1",
    "gain_2",
    "gain_3",
    "gain_4",
    "gain_5",
    "shift_1",
    "shift_2",
    "shift_3",
    "shift_4",
    "shift_5",
    "half_play_1",
    "half_play_2",
    "half_play_3",
    "half_play_4",
    "half_play_5",
    "lag_1",
    "lag_2",
    "lag_3",
    "lag_4",
    "lag_5",
    "lag_decay_1",
    "lag_decay_2",
    "lag_decay_3",
    "lag_decay_4",
    "lag_decay_5",
    # trajectory (SPEC §4)
    "tr_hold",
    "tr_q_start",
    "tr_constant",
    "tr_cycle",
    "tr_n_seg",
    # flow maps: start of each valve's block in `maps`
    "map_row_1",
    "map_row_2",
    "map_row_3",
    "map_row_4",
    "map_row_5",
)
PAR = _names(*PAR_NAMES)
N_PAR = len(PAR_NAMES)

P_A1 = PAR["a1"]
P_A2 = PAR["a2"]
P_A1_MINUS_A2 = PAR["a1_minus_a2"]
P_A1_SQ = PAR["a1_sq"]
P_A2_SQ = PAR["a2_sq"]
P_A2_OVER_A1 = PAR["a2_over_a1"]
P_STROKE = PAR["stroke"]
P_VH1 = PAR["vh1"]
P_VH2 = PAR["vh2"]
P_BETA = PAR["beta"]
P_PS = PAR["ps"]
P_PR = PAR["pr"]
P_P0 = PAR["p0"]
P_JC = PAR["jc"]
P_LE = PAR["le"]
P_LE2 = PAR["le2"]
P_LG_PHASE = PAR["lg_phase"]
P_MGR = PAR["mgr"]
P_NEG_MGR = PAR["neg_mgr"]
P_GC_PHASE = PAR["gc_phase"]
P_DF = PAR["df"]
P_AB = PAR["ab"]
P_TWO_AB = PAR["two_ab"]
P_A2_PLUS_B2 = PAR["a2_plus_b2"]
P_ALPHA0 = PAR["alpha0"]
P_X_MIN = PAR["x_min"]
P_Q_MIN = PAR["q_min"]
P_Q_MAX = PAR["q_max"]
P_TEN_PS = PAR["ten_ps"]
P_G = PAR["g"]
P_PAYLOAD_G = PAR["payload_g"]
P_INERTIA = PAR["inertia"]
P_DIST = PAR["dist_nm"]
P_DIST_AMP = PAR["dist_amp_nm"]
P_DIST_OMEGA = PAR["dist_omega"]
P_OFFSET1 = PAR["offset1"]
P_OFFSET2 = PAR["offset2"]
P_NOISE_Q = PAR["noise_q"]
P_NOISE_P = PAR["noise_p"]
P_DT = PAR["dt"]
P_H = PAR["h"]
P_HALF_H = PAR["half_h"]
P_H_OVER_6 = PAR["h_over_6"]
P_SUBSTEPS = PAR["substeps"]
P_LOG_EVERY = PAR["log_every"]
P_N = PAR["n_samples"]
P_Q0 = PAR["q0"]
P_CONTROLLER = PAR["controller"]
P_STANDARD_ONLY = PAR["standard_only"]
P_K1 = PAR["k1"]
P_K2 = PAR["k2"]
P_K3 = PAR["k3"]
P_KP = PAR["kp"]
P_EPS2 = PAR["eps2"]
P_EPS3 = PAR["eps3"]
P_EPS_P = PAR["eps_p"]
P_SF2 = PAR["sf2"]
P_GAMMA = PAR["gamma1"]
"""First of the four adaptation rates Γ (DRC: zeros)."""
P_GAMMA_Q = PAR["gamma_q"]
P_LO = PAR["lo1"]
"""First of the four lower bounds θ_min."""
P_HI = PAR["hi1"]
"""First of the four upper bounds θ_max."""
P_Q_LO = PAR["q_lo"]
P_Q_HI = PAR["q_hi"]
P_THM = PAR["thm1"]
"""First of the four bound widths θ_M."""
P_THETA_M_SQ = PAR["theta_m_sq"]
P_DELTA = PAR["delta"]
P_DELTA_Q = PAR["delta_q"]
P_THETA_QM = PAR["theta_qm"]
P_KPS_NUM = PAR["kps_num"]
P_P2_REF_RATE = PAR["p2_ref_rate"]
P_P2_REF_STEP = PAR["p2_ref_step"]
P_V_MOVING = PAR["v_moving"]
P_MIN_DWELL = PAR["min_dwell"]
P_ENTER_MARGIN = PAR["enter_margin"]
P_LEAVE_MARGIN = PAR["leave_margin"]
P_HOLD_TOL = PAR["hold_tol"]
P_TWO_HOLD_TOL = PAR["two_hold_tol"]
P_HOLD_VEL = PAR["hold_vel"]
P_HOLD_SETTLE = PAR["hold_settle"]
P_P0_NEED = PAR["p0_need"]
P_PID_KP = PAR["pid_kp"]
P_PID_KI = PAR["pid_ki"]
P_PID_KD = PAR["pid_kd"]
P_PID_KFF = PAR["pid_kff"]
P_THETA0 = PAR["theta0_1"]
P_GAIN = PAR["gain_1"]
"""First of five true-valve gains 1 + gain_error."""
P_SHIFT = PAR["shift_1"]
P_HALF_PLAY = PAR["half_play_1"]
P_LAG = PAR["lag_1"]
P_LAG_DECAY = PAR["lag_decay_1"]
P_TR_HOLD = PAR["tr_hold"]
P_TR_Q_START = PAR["tr_q_start"]
P_TR_CONSTANT = PAR["tr_constant"]
P_TR_CYCLE = PAR["tr_cycle"]
P_TR_N_SEG = PAR["tr_n_seg"]
P_MAP_ROW = PAR["map_row_1"]
"""First of five: index in ``maps`` where valve v's block starts."""

# -- state: what a run carries between samples -----------------------------------------------

STATE_NAMES = (
    "q",
    "qdot",
    "p1",
    "p2",
    "u_play_1",
    "u_play_2",
    "u_play_3",
    "u_play_4",
    "u_play_5",
    "u_eff_1",
    "u_eff_2",
    "u_eff_3",
    "u_eff_4",
    "u_eff_5",
    "theta_hat_1",
    "theta_hat_2",
    "theta_hat_3",
    "theta_hat_4",
    "thetaq_hat",
    "p2_ref",
    "mode",
    "last_switch_s",
    "still_since_s",
    "has_still",
    "last_motion_mode",
    "pid_integral",
    "pump_volume",
    "energy",
    "i_log",
    # the latest controller output (ControlOutput of the reference)
    "out_u_1",
    "out_u_2",
    "out_u_3",
    "out_u_4",
    "out_u_5",
    "out_mode",
    "out_z1",
    "out_z2",
    "out_z3",
    "out_theta_1",
    "out_theta_2",
    "out_theta_3",
    "out_theta_4",
    "out_thetaq",
)
STATE = _names(*STATE_NAMES)
N_STATE = len(STATE_NAMES)

S_X = STATE["q"]
"""First of the four plant states (q, q̇, P1, P2)."""
S_U_PLAY = STATE["u_play_1"]
S_U_EFF = STATE["u_eff_1"]
S_THETA = STATE["theta_hat_1"]
S_THETAQ = STATE["thetaq_hat"]
S_P2_REF = STATE["p2_ref"]
S_MODE = STATE["mode"]
S_LAST_SWITCH = STATE["last_switch_s"]
S_STILL_SINCE = STATE["still_since_s"]
S_HAS_STILL = STATE["has_still"]
S_LAST_MOTION = STATE["last_motion_mode"]
S_PID_INTEGRAL = STATE["pid_integral"]
S_PUMP_VOLUME = STATE["pump_volume"]
S_ENERGY = STATE["energy"]
S_I_LOG = STATE["i_log"]

O_U = STATE["out_u_1"]
"""Five commands, %."""
O_MODE = STATE["out_mode"]
O_Z1 = STATE["out_z1"]
O_Z2 = STATE["out_z2"]
O_Z3 = STATE["out_z3"]
O_THETA = STATE["out_theta_1"]
"""θ̂ used in this sample (before its adaptation step), four entries."""
O_THETAQ = STATE["out_thetaq"]
"""θ̂_Q after this sample's step."""

# -- log rows (SERIES_NAMES order) -----------------------------------------------------------

L = {name: i for i, name in enumerate(SERIES_NAMES)}
L_T = L["t_s"]
L_Q = L["q_rad"]
L_QD = L["qd_rad"]
L_E = L["e_rad"]
L_QDOT = L["qdot_rad_s"]
L_P1 = L["p1_pa"]
L_P2 = L["p2_pa"]
L_PL = L["pl_n"]
L_U = L["u1_pct"]
"""First of the five command rows; the five are consecutive."""
L_Q1 = L["q1_m3_s"]
L_Q2 = L["q2_m3_s"]
L_MODE = L["mode"]
L_THETA = L["theta1_hat"]
"""First of the four θ̂ rows; the four are consecutive."""
L_THETAQ = L["thetaq_hat"]
L_PUMP = L["pump_flow_m3_s"]
L_Z1 = L["z1"]
L_Z2 = L["z2"]
L_Z3 = L["z3"]

assert [L[f"u{i}_pct"] for i in range(1, 6)] == list(range(L_U, L_U + 5))
assert [L[f"theta{i}_hat"] for i in range(1, 5)] == list(range(L_THETA, L_THETA + 4))
