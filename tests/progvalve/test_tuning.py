"""Auto-tuning of the ARC gains: lower cost on its scenario, and on one it never saw."""

from __future__ import annotations

import itertools

from progvalve.config import RunConfig
from progvalve.experiments import fig3_config
from progvalve.tuning import CostWeights, chatter_ratio, evaluate, tune
from progvalve.valves import ValveDeviation


def test_chatter_is_valve_travel_and_pressure_ripple_against_the_defaults() -> None:
    ref = {"valve_travel_per_s": 2.0, "p_ripple_pa": 1.0e4}
    assert chatter_ratio({"valve_travel_per_s": 2.0, "p_ripple_pa": 1.0e4}, ref) == 1.0
    assert chatter_ratio({"valve_travel_per_s": 4.0, "p_ripple_pa": 3.0e4}, ref) == 2.5


def test_tuning_improves_and_generalises() -> None:
    tuned_on = fig3_config("arc", 25.0, duration_s=4.0, profile="ideal")
    seen: list[tuple[int, float]] = []
    res = tune(tuned_on, max_evals=14, progress=lambda i, n, c, best: seen.append((i, best)))
    assert len(res.history) == len(seen) <= 14
    assert res.cost < res.default_cost
    assert all(b2 <= b1 for (_, b1), (_, b2) in itertools.pairwise(seen))  # best only improves
    assert isinstance(res.gains.k1, float)
    other = RunConfig(
        profile="ideal",
        payload_kg=10.0,
        duration_s=4.0,
        valves=tuple(
            ValveDeviation(g, s) for g, s in zip((-0.1, 0.1, -0.05, 0.12, -0.12), (-2, 3, 2, -3, 4))
        ),
    )
    cost_tuned, cost_default = evaluate(other, res.gains, res.adaptation)
    assert cost_tuned < cost_default


def test_tracking_only_weights_change_the_cost() -> None:
    scen = fig3_config("arc", 0.0, duration_s=2.0)
    w = CostWeights(tracking=1.0, energy=0.0, chatter=0.0)
    cost, default = evaluate(scen, scen.gains, scen.adaptation, weights=w)
    assert cost == default == 1.0
