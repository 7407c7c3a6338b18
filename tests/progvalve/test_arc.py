"""Adaptation law and backstepping terms of the ARC (paper eq. 7-9, 16-24)."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from progvalve.arc import Reference, ThetaBounds, adapt_step, load_force_law, proj
from progvalve.boom import BoomParams
from progvalve.config import RunConfig, Uncertainty
from progvalve.trajectory import Trajectory

BOUNDS = ThetaBounds.from_config(BoomParams(), RunConfig())
floats = st.floats(-1e3, 1e3, allow_nan=False)


def test_bounds_from_payload_range() -> None:
    b = BoomParams()
    ideal = ThetaBounds.from_config(b, RunConfig(profile="ideal"))
    assert math.isclose(ideal.lo[0], b.j_c_kg_m2 / (b.j_c_kg_m2 + 45.0 * 1.6**2))
    assert ideal.hi[0] == 1.0
    assert ideal.hi[1] == 100.0 / b.j_c_kg_m2
    assert ideal.lo[2] == -ideal.hi[2] > -1e-3


def test_bounds_widen_with_the_inertia_error_and_hold_the_rigs_true_theta() -> None:
    """θ1's bounds with the stated error δ_J of J_c: J_c/((1 + δ_J) J_c + m_max l_e²) and
    1/(1 − δ_J); the rig's own θ1 (its arm is 1.1 J_c) is inside them at every payload, which
    the nominal J_c's bounds exclude at 45 kg."""
    b = BoomParams()
    rig = ThetaBounds.from_config(b, RunConfig())
    assert math.isclose(rig.lo[0], b.j_c_kg_m2 / (1.2 * b.j_c_kg_m2 + 45.0 * 1.6**2))
    assert math.isclose(rig.hi[0], 1.0 / 0.8)
    assert math.isclose(rig.hi[1], 100.0 / (0.8 * b.j_c_kg_m2))
    nominal = ThetaBounds.from_config(b, RunConfig(profile="ideal"))
    for m_kg in (0.0, 10.0, 25.0, 45.0):
        true = b.j_c_kg_m2 / (1.1 * b.j_c_kg_m2 + m_kg * b.l_e_m**2)
        assert rig.lo[0] <= true <= rig.hi[0]
    assert b.j_c_kg_m2 / (1.1 * b.j_c_kg_m2 + 45.0 * b.l_e_m**2) < nominal.lo[0]
    stated = RunConfig(uncertainty=Uncertainty(inertia_error_bound=0.0))
    assert ThetaBounds.from_config(b, stated).lo[0] == nominal.lo[0]


@settings(max_examples=200, deadline=None)
@given(
    theta0=st.tuples(*[st.floats(0.0, 1.0)] * 4),
    taus=st.lists(st.tuples(floats, floats, floats, floats), min_size=1, max_size=60),
    gamma=st.tuples(*[st.floats(0.0, 10.0)] * 4),
)
def test_projection_keeps_estimates_in_bounds(theta0, taus, gamma) -> None:
    lo, hi = BOUNDS.lo, BOUNDS.hi
    th = [l + f * (h - l) for f, l, h in zip(theta0, lo, hi)]
    for tau in taus:
        th = adapt_step(th, gamma, list(tau), lo, hi, 1e-3 * 1e4)  # large steps on purpose
        assert BOUNDS.contains(th)


@settings(max_examples=300, deadline=None)
@given(
    frac=st.tuples(*[st.sampled_from([0.0, 0.3, 1.0])] * 4),
    true_frac=st.tuples(*[st.floats(0.0, 1.0)] * 4),
    tau=st.tuples(floats, floats, floats, floats),
    gamma=st.tuples(*[st.floats(1e-3, 10.0)] * 4),
)
def test_projection_property_p2(frac, true_frac, tau, gamma) -> None:
    """P2 of eq. (9): θ̃ᵀ[Γ⁻¹Proj(Γτ) − τ] ≤ 0 for every τ, including at the bounds."""
    lo, hi = BOUNDS.lo, BOUNDS.hi
    th_hat = [l + f * (h - l) for f, l, h in zip(frac, lo, hi)]
    th = [l + f * (h - l) for f, l, h in zip(true_frac, lo, hi)]
    p = proj(th_hat, [g * t for g, t in zip(gamma, tau)], lo, hi)
    val = sum((a - b) * (pi / g - t) for a, b, pi, g, t in zip(th_hat, th, p, gamma, tau))
    assert val <= 1e-9


def test_projection_stops_outward_motion_only() -> None:
    lo, hi = (0.0, 0.0), (1.0, 1.0)
    assert proj([1.0, 0.0], [1.0, -1.0], lo, hi) == [0.0, 0.0]
    assert proj([1.0, 0.0], [-1.0, 1.0], lo, hi) == [-1.0, 1.0]
    assert proj([0.5, 0.5], [3.0, -3.0], lo, hi) == [3.0, -3.0]


def _pld(q: float, qdot: float, t: float, traj: Trajectory, th1: float, th2: float) -> float:
    ref = Reference(*traj.eval_scalar(t))
    return load_force_law(
        BoomParams(), 10.0, 10.0, 200.0, 1.0, 20.0, th1, th2, 0.28, q, qdot, ref
    ).p_ld_n


def test_pld_partials_match_finite_differences() -> None:
    """∂P_Ld/∂q, ∂P_Ld/∂q̇, ∂P_Ld/∂t of eq. (24) and ∂P_Ld/∂θ̂1, ∂P_Ld/∂θ̂2 (the rates of the
    least-squares estimates): analytic against central differences."""
    traj = Trajectory()
    rng = np.random.default_rng(1)
    checked = 0
    for _ in range(40):
        t = float(rng.uniform(0.5, 12.0))
        qd = traj.eval_scalar(t)
        q = qd[0] + float(rng.normal(0, 0.02))
        qdot = qd[1] + float(rng.normal(0, 0.1))
        th1, th2 = float(rng.uniform(0.3, 1.0)), float(rng.uniform(-2, 2))
        law = load_force_law(
            BoomParams(), 10.0, 10.0, 200.0, 1.0, 20.0, th1, th2, 0.28, q, qdot, Reference(*qd)
        )
        hq, hv, ht = 1e-6, 1e-5, 1e-6
        fd_q = (_pld(q + hq, qdot, t, traj, th1, th2) - _pld(q - hq, qdot, t, traj, th1, th2)) / (
            2 * hq
        )
        fd_v = (_pld(q, qdot + hv, t, traj, th1, th2) - _pld(q, qdot - hv, t, traj, th1, th2)) / (
            2 * hv
        )
        # the reference's jerk is piecewise constant: skip samples next to a switch
        j0 = traj.eval_scalar(t - 2 * ht)[3]
        j1 = traj.eval_scalar(t + 2 * ht)[3]
        np.testing.assert_allclose(law.dq, fd_q, rtol=1e-5, atol=1e-3)
        np.testing.assert_allclose(law.dqdot, fd_v, rtol=1e-5, atol=1e-3)
        h1, h2 = 1e-6, 1e-5
        fd_1 = (_pld(q, qdot, t, traj, th1 + h1, th2) - _pld(q, qdot, t, traj, th1 - h1, th2)) / (
            2 * h1
        )
        fd_2 = (_pld(q, qdot, t, traj, th1, th2 + h2) - _pld(q, qdot, t, traj, th1, th2 - h2)) / (
            2 * h2
        )
        np.testing.assert_allclose(law.dth1, fd_1, rtol=1e-5, atol=1e-2)
        np.testing.assert_allclose(law.dth2, fd_2, rtol=1e-5, atol=1e-2)
        if j0 == j1:
            fd_t = (
                _pld(q, qdot, t + ht, traj, th1, th2) - _pld(q, qdot, t - ht, traj, th1, th2)
            ) / (2 * ht)
            np.testing.assert_allclose(law.dt, fd_t, rtol=1e-4, atol=1e-2)
            checked += 1
    assert checked > 20


def test_pld_balances_gravity_at_rest() -> None:
    """On the trajectory at rest with nominal θ̂, P_Ld is the force that holds the arm."""
    from progvalve.boom import arm_gravity_nm, kinematics

    b = BoomParams()
    q = 0.1
    law = load_force_law(
        b, 10.0, 10.0, 200.0, 1.0, 20.0, 1.0, 0.0, 0.28, q, 0.0, Reference(q, 0.0, 0.0, 0.0)
    )
    assert math.isclose(law.p_ld_n, arm_gravity_nm(b, q) / kinematics(b, q).dxdq_m, rel_tol=1e-12)
