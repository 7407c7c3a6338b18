"""Tests of the jerk-limited reference trajectory
(docs/model/trajectory.md, §Reference trajectory)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

from progvalve.errors import ConfigError
from progvalve.trajectory import Trajectory, TrajectoryParams, plan_move

DEFAULT = TrajectoryParams()


def switch_times(tr: Trajectory, t_end_s: float) -> np.ndarray:
    """All instants where the jerk may switch, up to ``t_end_s``."""
    out = [tr.params.hold_s]
    for t0 in tr.move_start_times_s(t_end_s):
        t = t0
        for dur in tr.move.segment_durations_s:
            t += dur
            out.append(t)
        out.append(t0)
    return np.array(sorted(out))


def single_move(distance_rad: float, **limits: float) -> Trajectory:
    """Upward move from 0 to ``distance_rad`` starting at t = 0."""
    p = dataclasses.replace(
        DEFAULT, q_start_rad=0.0, q_end_rad=distance_rad, hold_s=0.0, dwell_s=1.0, **limits
    )
    return Trajectory(p)


def sample_move(tr: Trajectory, n: int = 4001) -> tuple[np.ndarray, ...]:
    """Samples over one move: a uniform grid plus both sides of every segment boundary."""
    T = tr.move_duration_s
    bounds = np.cumsum((0.0, *tr.move.segment_durations_s))
    eps = 1e-12 * max(T, 1.0)
    t = np.sort(np.concatenate([np.linspace(0.0, T, n), bounds, np.clip(bounds - eps, 0.0, T)]))
    return (t, *tr.evaluate(t))


# --- golden values with the defaults ------------------------------------------------------


def test_default_move_timing() -> None:
    tr = Trajectory()
    assert_allclose(tr.move_duration_s, 1.4, rtol=1e-12)
    assert_allclose(tr.move.t_j_s, 0.1, rtol=1e-12)
    assert_allclose(tr.move.t_c_s, 0.4, rtol=1e-12)
    assert_allclose(tr.move.t_v_s, 0.2, rtol=1e-12)
    assert_allclose(tr.cycle_s, 2 * (1.4 + 1.5), rtol=1e-12)
    assert_allclose(tr.move_start_times_s(12.0), [0.5, 3.4, 6.3, 9.2], rtol=1e-12)


def test_default_golden_values() -> None:
    tr = Trajectory()
    assert tr.eval_scalar(0.0) == (-0.3, 0.0, 0.0, 0.0)
    assert tr.eval_scalar(0.49) == (-0.3, 0.0, 0.0, 0.0)
    # First jerk phase: q = q0 + j t³/6.
    q, qd, qdd, qddd = tr.eval_scalar(0.55)
    assert_allclose((q, qd, qdd, qddd), (-0.3 + 20 * 0.05**3 / 6, 20 * 0.05**2 / 2, 1.0, 20.0))
    # Midpoint of the up move: cruise at v_max, halfway.
    assert_allclose(tr.eval_scalar(0.5 + 0.7), (0.1, 1.0, 0.0, 0.0), atol=1e-12)
    # End of the up move and the following dwell.
    assert_allclose(tr.eval_scalar(0.5 + 1.4)[:3], (0.5, 0.0, 0.0), atol=1e-12)
    assert_allclose(tr.eval_scalar(2.5), (0.5, 0.0, 0.0, 0.0), atol=1e-15)
    # Down move starting at 3.4 s is the mirror image of the up move.
    assert_allclose(tr.eval_scalar(3.4 + 0.7), (0.1, -1.0, 0.0, 0.0), atol=1e-12)
    # Last (down) move ends at 10.6 s; the run ends in a dwell at q_start.
    assert_allclose(tr.eval_scalar(10.6 + 1e-9), (-0.3, 0.0, 0.0, 0.0), atol=1e-12)
    assert tr.eval_scalar(12.0) == (-0.3, 0.0, 0.0, 0.0)


def test_default_peaks() -> None:
    tr = Trajectory()
    t = np.linspace(0.0, 12.0, 240_001)
    _, qd, qdd, qddd = tr.evaluate(t)
    assert_allclose(np.max(np.abs(qd)), 1.0, rtol=1e-12)
    assert_allclose(np.max(np.abs(qdd)), 2.0, rtol=1e-12)
    assert np.max(np.abs(qddd)) <= 20.0
    # The jerk is piecewise constant in {−j, 0, +j}.
    assert set(np.unique(qddd)) <= {-20.0, 0.0, 20.0}


# --- continuity and derivative cross-checks ------------------------------------------------


def test_continuity() -> None:
    """Consecutive samples differ by at most (derivative bound)·dt: no jumps in q, q̇, q̈."""
    tr = Trajectory()
    dt = 1e-5
    t = np.arange(0.0, 12.0, dt)
    q, qd, qdd, _ = tr.evaluate(t)
    slack = 1e-9
    assert np.max(np.abs(np.diff(q))) <= 1.0 * dt * (1 + 1e-6) + slack
    assert np.max(np.abs(np.diff(qd))) <= 2.0 * dt * (1 + 1e-6) + slack
    assert np.max(np.abs(np.diff(qdd))) <= 20.0 * dt * (1 + 1e-6) + slack


def test_derivatives_match_finite_differences() -> None:
    """Central differences with h = 1e-4 s.

    q is C² so its difference quotient is within j·h²/6 ≈ 3e-8 of q̇ everywhere; q̇ and q̈ are
    compared away from switching instants (farther than 2h), where their quotients are exact
    up to rounding (≈ 1e-10). Tolerance 1e-6 for all three.
    """
    tr = Trajectory()
    h = 1e-4
    t = np.linspace(0.0, 12.0, 60_001)
    qp, qdp, qddp, _ = tr.evaluate(t + h)
    qm, qdm, qddm, _ = tr.evaluate(t - h)
    _, qd, qdd, qddd = tr.evaluate(t)
    assert_allclose((qp - qm) / (2 * h), qd, atol=1e-6)
    sw = switch_times(tr, 12.0)
    dist = np.min(np.abs(t[:, None] - sw[None, :]), axis=1)
    away = (dist > 2 * h) & (t > 2 * h)
    assert away.sum() > 50_000
    assert_allclose(((qdp - qdm) / (2 * h))[away], qdd[away], atol=1e-6)
    assert_allclose(((qddp - qddm) / (2 * h))[away], qddd[away], atol=1e-6)


# --- the four planning cases ---------------------------------------------------------------


@pytest.mark.parametrize(
    ("distance_rad", "limits", "v_reached", "a_reached"),
    [
        (0.8, {}, True, True),
        (0.05, {}, False, True),  # D·j² = 20 ≥ 2a³ = 16: a reached, no cruise
        (0.01, {}, False, False),  # D·j² = 4 < 16: neither reached
        (0.8, {"a_max_rad_s2": 100.0}, True, False),  # v·j = 20 < a²: a never reached
        (0.05, {"a_max_rad_s2": 100.0}, False, False),
    ],
)
def test_move_cases(
    distance_rad: float, limits: dict[str, float], v_reached: bool, a_reached: bool
) -> None:
    tr = single_move(distance_rad, **limits)
    p = tr.params
    m = tr.move
    t, q, qd, qdd, qddd = sample_move(tr)
    # Limits respected and the sampled peaks are the planned ones.
    assert np.max(np.abs(qd)) <= p.v_max_rad_s * (1 + 1e-12)
    assert np.max(np.abs(qdd)) <= p.a_max_rad_s2 * (1 + 1e-12)
    assert np.max(np.abs(qddd)) <= p.jerk_max_rad_s3
    assert_allclose(np.max(qd), m.v_peak_rad_s, rtol=1e-12)
    assert_allclose(np.max(qdd), m.a_peak_rad_s2, rtol=1e-12)
    assert math.isclose(m.v_peak_rad_s, p.v_max_rad_s, rel_tol=1e-12) is v_reached
    assert math.isclose(m.a_peak_rad_s2, p.a_max_rad_s2, rel_tol=1e-12) is a_reached
    assert (m.t_v_s > 0) is v_reached
    # Target reached exactly at the end, at rest.
    assert_allclose(tr.eval_scalar(tr.move_duration_s), (distance_rad, 0, 0, 0), atol=1e-14)
    assert_allclose(q[-1], distance_rad, rtol=1e-13)
    assert_allclose(qd[-1], 0.0, atol=1e-13)
    # Integral of the sampled velocity is the distance (independent of the position formula).
    assert_allclose(np.trapezoid(qd, t), distance_rad, rtol=1e-6)


def test_neither_limit_reached_closed_form() -> None:
    """Very short move: four jerk phases of t_j = (D/(2j))^(1/3), no other segments."""
    m = plan_move(0.01, 1.0, 2.0, 20.0)
    t_j = (0.01 / 40.0) ** (1 / 3)
    assert_allclose((m.t_j_s, m.t_c_s, m.t_v_s), (t_j, 0.0, 0.0), atol=1e-15)
    assert_allclose(m.duration_s, 4 * t_j, rtol=1e-14)
    assert_allclose(m.v_peak_rad_s, 20.0 * t_j**2, rtol=1e-14)


def test_a_reached_v_not_closed_form() -> None:
    """D = 0.05 with the defaults: v_p solves v_p²/a + v_p·a/j = D."""
    m = plan_move(0.05, 1.0, 2.0, 20.0)
    v_p = m.v_peak_rad_s
    assert_allclose(v_p**2 / 2.0 + v_p * 2.0 / 20.0, 0.05, rtol=1e-14)
    assert_allclose(m.duration_s, 2 * (v_p / 2.0 + 2.0 / 20.0), rtol=1e-14)


# --- hypothesis property over random moves -------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(
    distance_rad=st.floats(1e-3, 5.0),
    v_max=st.floats(0.05, 5.0),
    a_max=st.floats(0.05, 50.0),
    jerk_max=st.floats(0.5, 500.0),
)
def test_random_moves_respect_limits(
    distance_rad: float, v_max: float, a_max: float, jerk_max: float
) -> None:
    tr = single_move(distance_rad, v_max_rad_s=v_max, a_max_rad_s2=a_max, jerk_max_rad_s3=jerk_max)
    m = tr.move
    _, q, qd, qdd, qddd = sample_move(tr)
    scale = max(1.0, distance_rad)
    # Endpoint reached.
    q_T = tr.eval_scalar(tr.move_duration_s)[0]
    assert abs(q_T - distance_rad) < 1e-9 * scale
    assert abs(q[-1] - distance_rad) < 1e-9 * scale
    # Limits.
    assert np.max(np.abs(qd)) <= v_max * (1 + 1e-9)
    assert np.max(np.abs(qdd)) <= a_max * (1 + 1e-9)
    assert np.max(np.abs(qddd)) <= jerk_max * (1 + 1e-12)
    # Monotone upward move (up to rounding of the polynomial evaluation).
    assert np.min(qd) >= -1e-12 * v_max
    assert np.min(np.diff(q)) >= -1e-12 * scale
    # Tight plan: cruising means v_max is reached, a constant-accel phase means a_max is.
    if m.t_v_s > 0:
        assert math.isclose(m.v_peak_rad_s, v_max, rel_tol=1e-9)
    if m.t_c_s > 0:
        assert math.isclose(m.a_peak_rad_s2, a_max, rel_tol=1e-9)
    assert math.isclose(
        m.v_peak_rad_s * (2 * m.t_j_s + m.t_c_s + m.t_v_s), distance_rad, rel_tol=1e-9
    )


# --- API behaviour -------------------------------------------------------------------------


def test_scalar_and_vectorised_agree() -> None:
    tr = Trajectory()
    rng = np.random.default_rng(0)
    t = np.concatenate(
        [rng.uniform(-1.0, 40.0, 2000), switch_times(tr, 40.0), [-5.0, 0.0, 1e4 + 0.123]]
    )
    vec = np.stack(tr.evaluate(t), axis=1)
    sca = np.array([tr.eval_scalar(float(ti)) for ti in t])
    assert_allclose(vec, sca, rtol=0, atol=1e-12)
    # Shape preserved.
    grid = t[:12].reshape(3, 4)
    assert all(a.shape == (3, 4) for a in tr.evaluate(grid))


def test_negative_time_is_zero() -> None:
    for params in (DEFAULT, dataclasses.replace(DEFAULT, hold_s=0.0)):
        tr = Trajectory(params)
        assert tr.eval_scalar(-3.0) == tr.eval_scalar(0.0)
        assert_allclose(np.stack(tr.evaluate(np.array([-3.0]))).ravel(), tr.eval_scalar(0.0))


def test_periodic() -> None:
    tr = Trajectory()
    # Cell midpoints over one cycle, so no sample sits on a jerk switch (ambiguous there).
    dt = tr.cycle_s / 5000
    t = 0.5 + (np.arange(5000) + 0.5) * dt
    for a, b in zip(tr.evaluate(t), tr.evaluate(t + 3 * tr.cycle_s), strict=True):
        assert_allclose(a, b, atol=1e-9)


def test_reversed_direction() -> None:
    fwd = Trajectory()
    rev = Trajectory(dataclasses.replace(DEFAULT, q_start_rad=0.5, q_end_rad=-0.3))
    assert_allclose(rev.move_duration_s, 1.4, rtol=1e-12)
    t = np.linspace(0.0, 12.0, 12_001)
    qf, qdf, qddf, qdddf = fwd.evaluate(t)
    qr, qdr, qddr, qdddr = rev.evaluate(t)
    # Mirror image about (q_a + q_b)/2.
    assert_allclose(qr, 0.2 - qf, atol=1e-12)
    assert_allclose(qdr, -qdf, atol=1e-12)
    assert_allclose(qddr, -qddf, atol=1e-12)
    assert_allclose(qdddr, -qdddf, atol=1e-12)
    first = (t >= 0.5) & (t <= 1.9)
    assert np.max(qdr[first]) <= 1e-12
    assert_allclose(rev.eval_scalar(1.9)[0], -0.3, atol=1e-12)


def test_pure_hold() -> None:
    tr = Trajectory(dataclasses.replace(DEFAULT, q_end_rad=DEFAULT.q_start_rad))
    assert tr.move_duration_s == 0.0
    for t in (-1.0, 0.0, 0.7, 3.3, 100.0):
        assert tr.eval_scalar(t) == (-0.3, 0.0, 0.0, 0.0)
    q, qd, qdd, qddd = tr.evaluate(np.linspace(0.0, 12.0, 101))
    assert np.all(q == -0.3)
    assert not np.any(qd) and not np.any(qdd) and not np.any(qddd)
    assert tr.move_start_times_s(12.0) == []


def test_zero_dwell_and_hold() -> None:
    tr = Trajectory(dataclasses.replace(DEFAULT, dwell_s=0.0, hold_s=0.0))
    assert_allclose(tr.cycle_s, 2.8, rtol=1e-12)
    assert_allclose(tr.eval_scalar(1.4)[:3], (0.5, 0.0, 0.0), atol=1e-12)
    assert_allclose(tr.eval_scalar(2.8)[:3], (-0.3, 0.0, 0.0), atol=1e-12)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("v_max_rad_s", 0.0),
        ("v_max_rad_s", -1.0),
        ("v_max_rad_s", math.nan),
        ("a_max_rad_s2", 0.0),
        ("a_max_rad_s2", math.inf),
        ("jerk_max_rad_s3", -20.0),
        ("dwell_s", -0.1),
        ("hold_s", -1.0),
        ("hold_s", math.nan),
        ("q_start_rad", math.nan),
        ("q_end_rad", -math.inf),
        ("v_max_rad_s", "1.0"),
        ("dwell_s", True),
    ],
)
def test_invalid_params(field: str, value: object) -> None:
    with pytest.raises(ConfigError, match=rf"^trajectory\.{field}: ") as info:
        TrajectoryParams(**{field: value})  # type: ignore[arg-type]
    assert info.value.field == f"trajectory.{field}"
    assert isinstance(info.value, ValueError)
