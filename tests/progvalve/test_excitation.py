"""The excitation plan: a reference within the joint range that steps through the speeds, its
mode schedule, and a rig run following it that opens all five valves over their range."""

from __future__ import annotations

import csv
import io

import numpy as np
import pytest

from progvalve.boom import BoomParams
from progvalve.config import RunConfig
from progvalve.errors import ConfigError
from progvalve.excitation import (
    RANGE_MARGIN_RAD,
    excitation_plan,
    planned_mode,
)
from progvalve.sim import simulate
from progvalve.trajectory import (
    Trajectory,
    TrajectoryParams,
    reference_at,
    standard_at,
    table_from_moves,
)


def test_plan_stays_in_range_and_spans_speeds_and_heights() -> None:
    b = BoomParams()
    plan = excitation_plan(40.0)
    assert plan.t_s[0] == 0.0 and plan.t_s[-1] == pytest.approx(40.0)
    assert plan.q_d_rad.min() >= b.q_min_rad + RANGE_MARGIN_RAD - 1e-9
    assert plan.q_d_rad.max() <= b.q_max_rad - RANGE_MARGIN_RAD + 1e-9
    # the angle covers most of the range (the gravity load changes with it)
    assert np.ptp(plan.q_d_rad) > 0.6 * (b.q_max_rad - b.q_min_rad - 2 * RANGE_MARGIN_RAD)
    speed = np.abs(plan.qd_dot_rad_s)
    assert speed.max() >= 0.6
    # slow moves too: a move whose peak speed stays below 0.15 rad/s
    moving = speed > 1e-3
    edges = np.flatnonzero(np.diff(moving.astype(int)))
    peaks = [speed[a + 1 : b_ + 1].max() for a, b_ in zip(edges[::2], edges[1::2], strict=False)]
    assert min(peaks) < 0.15 and len(peaks) >= 8
    # both directions
    assert plan.qd_dot_rad_s.max() > 0.3 and plan.qd_dot_rad_s.min() < -0.3


def test_mode_schedule_follows_the_direction() -> None:
    plan = excitation_plan(20.0)
    for v, m in zip(plan.qd_dot_rad_s, plan.mode, strict=True):
        assert m == ("SE" if v > 1e-3 else "SR" if v < -1e-3 else "HOLD")
    assert {"SE", "SR", "HOLD"} == set(plan.mode)
    assert planned_mode(0.5) == "SE" and planned_mode(-0.5) == "SR" and planned_mode(0.0) == "HOLD"


def test_longer_plans_reach_more_speeds() -> None:
    short, long_ = excitation_plan(10.0), excitation_plan(60.0)
    assert np.abs(long_.qd_dot_rad_s).max() > np.abs(short.qd_dot_rad_s).max()
    assert long_.t_s[-1] == pytest.approx(60.0)


@pytest.mark.parametrize("duration", [4.9, 60.5, float("nan")])
def test_plan_duration_out_of_range_names_the_field(duration: float) -> None:
    with pytest.raises(ConfigError) as err:
        excitation_plan(duration)
    assert err.value.field == "duration_s"


def test_csv_has_the_columns_and_the_samples() -> None:
    plan = excitation_plan(10.0, dt_s=0.05)
    rows = list(csv.DictReader(io.StringIO(plan.to_csv())))
    assert list(rows[0]) == ["t_s", "q_d_rad", "qd_dot_rad_s", "mode"]
    assert len(rows) == plan.t_s.size == 201
    k = 120
    assert float(rows[k]["t_s"]) == pytest.approx(plan.t_s[k])
    assert float(rows[k]["q_d_rad"]) == pytest.approx(plan.q_d_rad[k], abs=1e-6)
    assert rows[k]["mode"] == plan.mode[k]


def test_table_from_moves_matches_the_periodic_reference() -> None:
    """One up-and-down cycle built from moves equals the periodic reference's first cycle."""
    p = TrajectoryParams()
    periodic = Trajectory(p)
    moves = [
        (p.q_end_rad, p.v_max_rad_s, p.a_max_rad_s2, p.jerk_max_rad_s3, p.dwell_s),
        (p.q_start_rad, p.v_max_rad_s, p.a_max_rad_s2, p.jerk_max_rad_s3, p.dwell_s),
    ]
    table = table_from_moves(p.q_start_rad, moves, hold_s=p.hold_s)
    for t in np.linspace(0.0, p.hold_s + periodic.cycle_s - 1e-6, 97):
        assert reference_at(table, float(t)) == pytest.approx(periodic.eval_scalar(float(t)))
    # after the last dwell it stays at the last target instead of repeating
    late = reference_at(table, p.hold_s + periodic.cycle_s + 1.0)
    assert late == pytest.approx((p.q_start_rad, 0.0, 0.0, 0.0))


def test_rig_run_following_the_plan_opens_every_valve_over_its_range() -> None:
    plan = excitation_plan(30.0)
    res = simulate(RunConfig(profile="rig", duration_s=30.0), reference=plan.table)
    s = res.series
    assert np.allclose(s["qd_rad"], np.interp(s["t_s"], plan.t_s, plan.q_d_rad), atol=2e-3)
    for i in range(1, 6):
        u = s[f"u{i}_pct"]
        open_ = u > 0.0
        assert open_.sum() > 500, f"valve {i}"
        assert np.ptp(u[open_]) > 15.0, f"valve {i}"
    # the moves the plan marks for the standard modes never regenerate; the others may
    flagged = np.array([standard_at(plan.table, float(t)) for t in s["t_s"]])
    assert 0.1 < flagged.mean() < 0.5
    modes = s["mode"]
    assert set(np.unique(modes[flagged]).tolist()) == {0.0, 1.0, 3.0}
    assert {2.0, 4.0} <= set(np.unique(modes[~flagged]).tolist())


def test_standard_flags_cover_each_move_and_the_rest_before_it() -> None:
    moves = [(0.2, 0.5, 2.0, 20.0, 0.5), (0.0, 0.5, 2.0, 20.0, 0.5), (0.3, 0.5, 2.0, 20.0, 0.5)]
    table = table_from_moves(0.0, moves, hold_s=0.5, standard=[False, True, False])
    ts = np.linspace(0.0, 8.0, 801)
    ref = np.array([reference_at(table, float(t))[1] for t in ts])
    flag = np.array([standard_at(table, float(t)) for t in ts])
    moving = np.abs(ref) > 1e-6
    # three moves: only the second (the one going down) is flagged, with the rest before it
    assert np.all(ref[moving & flag] < 0.0) and np.all(ref[moving & ~flag] > 0.0)
    first_down = ts[np.argmax(moving & (ref < 0.0))]
    assert standard_at(table, first_down - 0.3)  # its rest, prepared ahead
    assert not standard_at(table, ts[-1])
    with pytest.raises(ValueError, match="2 flags for 3 moves"):
        table_from_moves(0.0, moves, standard=[True, False])
