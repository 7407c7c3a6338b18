"""Direct checks of the model's equations, each against the paper or the project's docs.

Each test here names the equation it checks and fails on its own when that equation is
changed, without relying on golden hashes or on a tuned margin of a closed-loop figure:
eq. (1)-(2) of the boom (docs/model/boom.md), the robust gain k2s of eq. (21)
(docs/model/controller.md), the valves each working mode opens (docs/model/modes.md, §Modes and
§Allocation), and the rig's defaults (docs/model/rig.md) by value and by behaviour.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from progvalve import BoomParams, RunConfig, simulate
from progvalve.arc import ARCSetup
from progvalve.boom import (
    G_M_S2,
    arm_gravity_dq,
    arm_gravity_nm,
    boom_derivative,
    kinematics,
    payload_arm_dq,
    payload_arm_m,
)
from progvalve.config import RIG_PLANT, RIG_RELIEF_MARGIN_PA, RIG_SENSORS, TrueBoom
from progvalve.flowmap import load_default_flowmap, map_bank
from progvalve.jit import python_version
from progvalve.modes import (
    HOLD,
    HSRE,
    LSRR,
    SE,
    SR,
    allocate_commands,
    new_mode_state,
    new_valve_belief,
)
from progvalve.records import to_record
from progvalve.valves import N_VALVES, RIG_HYSTERESIS_PCT, RIG_LAG_S

BOOM = BoomParams()
BANK = map_bank((load_default_flowmap(),) * N_VALVES)
PROPS = settings(max_examples=200, deadline=None, derandomize=True)


def eq2_reference(
    p: BoomParams, m_kg: float, q: float, qdot: float, p1: float, p2: float, q1: float, q2: float
) -> tuple[float, float, float, float]:
    """eq. (1)-(2) written out from docs/model/boom.md, §The reference boom and §Kinematics."""
    th = q + p.alpha0_rad
    x = math.sqrt(p.a_m**2 + p.b_m**2 - 2.0 * p.a_m * p.b_m * math.cos(th))
    dxdq = p.a_m * p.b_m * math.sin(th) / x
    s = x - p.x_min_m
    v1 = p.vh1_m3 + p.a1_m2 * s
    v2 = p.vh2_m3 + p.a2_m2 * (p.stroke_m - s)
    p_l = p1 * p.a1_m2 - p2 * p.a2_m2
    g_c = p.g_c_mass_kg * G_M_S2 * p.g_c_arm_m * math.cos(q - p.g_c_phase_rad)
    l_g = p.l_e_m * math.cos(q - p.l_g_phase_rad)
    inertia = p.j_c_kg_m2 + m_kg * p.l_e_m**2
    qddot = (dxdq * p_l - g_c - m_kg * G_M_S2 * l_g - p.d_f_nms_rad * qdot) / inertia
    p1dot = p.beta_e_pa / v1 * (-p.a1_m2 * dxdq * qdot + q1)
    p2dot = p.beta_e_pa / v2 * (p.a2_m2 * dxdq * qdot - q2)
    return qdot, qddot, p1dot, p2dot


@PROPS
@given(
    q=st.floats(-0.44, 0.71),
    qdot=st.floats(-1.5, 1.5),
    p1=st.floats(1.0e4, 2.0e7),
    p2=st.floats(1.0e4, 2.0e7),
    q1=st.floats(-6e-4, 6e-4),
    q2=st.floats(-6e-4, 6e-4),
    m_kg=st.floats(0.0, 45.0),
)
def test_the_boom_derivative_is_eq_1_and_2(q, qdot, p1, p2, q1, q2, m_kg) -> None:
    got = python_version(boom_derivative)(BOOM.record, m_kg, q, qdot, p1, p2, q1, q2, 0.0)
    want = eq2_reference(BOOM, m_kg, q, qdot, p1, p2, q1, q2)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize(
    "boom",
    [BOOM, BoomParams(alpha0_rad=1.2, g_c_phase_rad=-0.7, l_g_phase_rad=2.5)],
    ids=["reference", "other-angles"],
)
def test_the_angle_terms_by_the_angle_sum_agree_with_the_direct_forms_to_rounding(
    boom: BoomParams,
) -> None:
    # docs/model/boom.md, §Angle terms: the kernels take cos(q ± φ), sin(q ± φ) from one
    # sine and cosine of q; over and beyond the stroke they match the direct forms to a few
    # units in the last place of each term's scale
    ulp = np.finfo(np.float64).eps
    ab = boom.a_m * boom.b_m
    g_scale = boom.g_c_mass_kg * G_M_S2 * boom.g_c_arm_m
    for q in np.linspace(-math.pi, math.pi, 2001):
        th = q + boom.alpha0_rad
        x = math.sqrt(boom.a_m**2 + boom.b_m**2 - 2.0 * ab * math.cos(th))
        k = kinematics(boom, q)
        assert abs(k.x_m - x) <= 8 * ulp * x
        assert abs(k.dxdq_m - ab * math.sin(th) / x) <= 8 * ulp * ab / x
        d2 = ab * math.cos(th) / x - (ab * math.sin(th) / x) ** 2 / x
        assert abs(k.d2xdq2_m - d2) <= 16 * ulp * ab / x
        assert abs(arm_gravity_nm(boom, q) - g_scale * math.cos(q - boom.g_c_phase_rad)) <= (
            4 * ulp * g_scale
        )
        assert abs(arm_gravity_dq(boom, q) + g_scale * math.sin(q - boom.g_c_phase_rad)) <= (
            4 * ulp * g_scale
        )
        assert abs(payload_arm_m(boom, q) - boom.l_e_m * math.cos(q - boom.l_g_phase_rad)) <= (
            4 * ulp * boom.l_e_m
        )
        assert abs(payload_arm_dq(boom, q) + boom.l_e_m * math.sin(q - boom.l_g_phase_rad)) <= (
            4 * ulp * boom.l_e_m
        )


def test_the_reference_of_eq_2_sees_a_rod_area_error() -> None:
    # the check above is not blind: 5 % on A2 moves Ṗ2 and q̈ far beyond its tolerance
    args = (0, 0.1, 0.4, 4.0e6, 1.0e6, 2.0e-4, 1.0e-4)
    wrong = BoomParams(a2_m2=BOOM.a2_m2 * 1.05)
    got = python_version(boom_derivative)(wrong.record, *args, 0.0)
    want = eq2_reference(BOOM, *args)
    assert abs(got[3] / want[3] - 1.0) > 0.01 and abs(got[1] / want[1] - 1.0) > 0.01


@PROPS
@given(
    q=st.floats(-0.44, 0.71),
    qdot=st.floats(-1.5, 1.5),
    z1=st.floats(-0.05, 0.05),
    th1=st.floats(0.3, 1.0),
    th2=st.floats(-2.0, 2.0),
)
def test_the_robust_gain_k2s_is_eq_21(q, qdot, z1, th1, th2) -> None:
    from progvalve.arc import load_force_law_

    cfg = RunConfig()
    c = to_record(ARCSetup.from_config(BOOM, cfg))
    jp = 0.22
    ref = (q - z1, 0.3, 0.5, 2.0)
    z1_, z2, phi21, k2s, p_lda, p_ld, *_ = python_version(load_force_law_)(
        BOOM.record, c.law, th1, th2, q, qdot, ref, jp, -0.05
    )
    bounds = ARCSetup.from_config(BOOM, cfg)
    theta_m_sq = sum(w * w for w in bounds.theta_m)
    u = cfg.uncertainty
    # eq. (21): k2s = (‖φ2‖² ‖θ_M‖² + δ²) / (2 ε2) with φ2 = [ψ(q, q̇, P_Lda), 1, 0, 0]
    want_k2s = ((phi21**2 + 1.0) * theta_m_sq + u.fast_accel_bound_rad_s2**2) / (
        2.0 * cfg.gains.eps2
    )
    assert k2s == pytest.approx(want_k2s, rel=1e-12)
    # eq. (18): P_Lds = −(J_c/θ1min)(∂x/∂q)⁻¹ (k2 + k2s) z2
    p_lds = -(BOOM.j_c_kg_m2 / bounds.lo[0]) / jp * (cfg.gains.k2 + want_k2s) * z2
    assert p_ld - p_lda == pytest.approx(p_lds, rel=1e-9, abs=1e-6)
    assert z1_ == pytest.approx(z1, abs=1e-15)


MODE_VALVES = {
    # docs/model/modes.md, §Modes and §Allocation: (mode, sign of Q1M, sign of Q2M) → the valves
    # open (1-based). Within a mode a chamber flow of the opposite sign uses the chamber's
    # other valve; in HSRE valve 3 is fully open and Q2M is not used; in LSRR the rod inflow
    # (Q2M < 0) comes from the head through valve 3.
    (SE, +1, +1): {2, 5},
    (SE, -1, +1): {1, 5},
    (SE, +1, -1): {2, 4},
    (SR, -1, -1): {1, 4},
    (SR, -1, +1): {1, 5},
    (SR, +1, -1): {2, 4},
    (HSRE, +1, +1): {2, 3},
    (HSRE, +1, -1): {2, 3},
    (LSRR, -1, -1): {1, 3},
    (LSRR, -1, +1): {1, 5},
    (HOLD, +1, +1): set(),
    (HOLD, -1, -1): set(),
}


@pytest.mark.parametrize(("key", "valves"), MODE_VALVES.items(), ids=str)
def test_each_mode_opens_the_valves_of_the_modes_page(
    key: tuple[int, int, int], valves: set[int]
) -> None:
    mode, s1, s2 = key
    u = np.zeros(N_VALVES)
    # a loaded head (P1 > P0 > 0) well inside the supply, as in every mode of this boom
    p1, p2 = 4.0e6, 1.0e6
    args = (BOOM.record, BANK, new_valve_belief(), new_mode_state(), 0.0)
    allocate_commands(mode, s1 * 2.0e-4, s2 * 1.0e-4, p1, p2, *args, u)
    assert {i + 1 for i in range(N_VALVES) if u[i] > 0.0} == valves
    if mode == HSRE:
        assert u[2] == 100.0


SUPPLY_TO_TANK = ({1, 2}, {4, 5}, {2, 3, 5}, {4, 3, 1})
"""Sets of open valves that connect the supply to the tank (docs/model/modes.md)."""


@PROPS
@given(
    mode=st.sampled_from([HOLD, SE, HSRE, SR, LSRR]),
    q1=st.floats(-6e-4, 6e-4),
    q2=st.floats(-6e-4, 6e-4),
    p1=st.floats(0.0, 7e6),
    p2=st.floats(0.0, 7e6),
)
def test_no_mode_connects_the_supply_to_the_tank(mode, q1, q2, p1, p2) -> None:
    u = np.zeros(N_VALVES)
    args = (BOOM.record, BANK, new_valve_belief(), new_mode_state(), 5.0e-6)
    allocate_commands(mode, q1, q2, p1, p2, *args, u)
    open_ = {i + 1 for i in range(N_VALVES) if u[i] > 0.0}
    assert not any(path <= open_ for path in SUPPLY_TO_TANK), (mode, open_)


def test_the_rig_defaults_are_the_documented_values() -> None:
    # docs/model/rig.md: every default by value
    assert RIG_SENSORS == {
        "q_resolution_rad": 5.0e-5,
        "p_noise_pa": 2.0e4,
        "p_filter_hz": 200.0,
        "velocity_filter_hz": 50.0,
        "delay_samples": 1,
    }
    assert {k: v for k, v in RIG_PLANT.items() if k != "relief_pa"} == {
        "coulomb_friction_n": 300.0,
        "friction_velocity_m_s": 1.0e-3,
        "leakage_m3_s_pa": 1.0e-13,
        "air_fraction": 0.005,
        "pump_max_flow_lpm": 40.0,
        "compensator_band_pa": 2.0e5,
        "supply_volume_m3": 1.0e-3,
        "line_relief_pa": 21.0e6,
    }
    assert RIG_RELIEF_MARGIN_PA == 1.5e6
    assert (RIG_LAG_S, RIG_HYSTERESIS_PCT) == (0.006, 2.0)
    assert TrueBoom() == TrueBoom(j_c=1.10, d_f=1.3, beta_e=0.8, v_h=1.15)
    assert RunConfig().profile == "rig"
    v = RunConfig().effective_valves()
    assert all(d.lag_s == 0.006 and d.hysteresis_pct == 2.0 for d in v)


def test_a_default_rig_run_sees_the_angle_one_sample_late() -> None:
    s = simulate({"duration_s": 3.0}).series  # the defaults: rig profile
    q, q_meas = s["q_rad"], s["q_meas_rad"]
    moving = np.abs(s["qdot_rad_s"][1:]) > 0.1
    step = RIG_SENSORS["q_resolution_rad"]
    # the controller's angle at sample k is the quantised true angle of sample k − 1
    late = np.abs(q_meas[1:] - q[:-1])[moving]
    now = np.abs(q_meas[1:] - q[1:])[moving]
    assert late.max() <= 0.5 * step + 1e-12
    assert np.median(now) > 2.0 * step  # at speed, a sample apart is many encoder steps
    # and its pressures are filtered: never the true ones
    assert np.abs(s["p1_meas_pa"] - s["p1_pa"]).max() > 1.0e4
