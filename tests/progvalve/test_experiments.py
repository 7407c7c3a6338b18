"""The experiments' building blocks: rate scaling, the PID baseline's gain search and the cells
of the robustness map (docs/tuning.md, §The PID baseline's gains and
docs/model/simulation.md, §Robustness map)."""

from __future__ import annotations

import math
from typing import Any

import pytest

from progvalve import simulate
from progvalve.config import Adaptation, PIDGains
from progvalve.errors import ConfigError
from progvalve.experiments import (
    BOUND_TOLERANCE,
    FIG3_GAIN_ERRORS,
    PID_KD_GRID,
    PID_KI_GRID,
    PID_KP_GRID,
    PID_REFINE_FACTORS,
    PID_SEARCH_PAYLOADS_KG,
    THETA1_TOLERANCE,
    _neighbours,
    fig3_config,
    robustness_config,
    robustness_row,
    robustness_summary,
    tune_pid,
)

# -- Adaptation.scaled -------------------------------------------------------------------------


def test_scaled_multiplies_every_rate_and_keeps_the_rest() -> None:
    a = Adaptation(
        gamma=(1.0, 2.0, 3.0e-7, 4.0e-7),
        gamma_q=5.0e-20,
        theta0=(0.9, 0.1, 1e-5, -1e-5),
        flow_errors="per_valve",
        gamma_valve=6.0,
    )
    s = a.scaled(3.0)
    assert s.gamma == (3.0, 6.0, 3.0 * 3.0e-7, 3.0 * 4.0e-7)
    assert s.gamma_q == 3.0 * 5.0e-20
    assert s.gamma_valve == 18.0
    assert (s.theta0, s.flow_errors) == (a.theta0, a.flow_errors)
    assert a.gamma == (1.0, 2.0, 3.0e-7, 4.0e-7)  # the original is untouched
    assert a.scaled(1.0) == a
    zero = a.scaled(0.0)
    assert zero.gamma == (0.0,) * 4 and zero.gamma_q == 0.0 and zero.gamma_valve == 0.0


@pytest.mark.parametrize("bad", [-0.5, math.nan, math.inf, "2", True])
def test_scaled_refuses_a_bad_factor(bad: Any) -> None:
    with pytest.raises(ConfigError) as exc:
        Adaptation().scaled(bad)
    assert exc.value.field == "factor"


# -- the PID baseline's gains ------------------------------------------------------------------


def test_refinement_neighbours() -> None:
    assert _neighbours(16.0, 2.0**0.5) == (11.0, 16.0, 23.0)
    assert _neighbours(0.4, 2.0**0.25) == (0.34, 0.4, 0.48)
    assert _neighbours(0.0, 2.0) == (0.0,)


def test_pid_search_refuses_a_factor_that_does_not_refine() -> None:
    with pytest.raises(ConfigError) as exc:
        tune_pid(refine=(1.0,))
    assert exc.value.field == "refine[0]"


@pytest.mark.slow
def test_pid_defaults_are_the_search_result() -> None:
    """The search of docs/tuning.md, §The PID baseline's gains, re-run: it ends exactly on the
    default gains, inside the coarse grid, at a local optimum of its finest refinement."""
    search = tune_pid(workers=2)
    assert search.best == PIDGains()
    assert search.profile == "rig" and search.payloads_kg == PID_SEARCH_PAYLOADS_KG
    ranked = search.ranked()
    assert ranked[0].gains == search.best and math.isfinite(search.cost)
    assert search.cost == max(ranked[0].e_rms_rad)
    assert all(t.cost >= search.cost for t in search.trials)
    # the coarse grid brackets the optimum: it was not cut off at a grid edge
    b = search.best
    assert PID_KP_GRID[0] < b.kp_1_s < PID_KP_GRID[-1]
    assert PID_KI_GRID[0] < b.ki_1_s2 < PID_KI_GRID[-1]
    assert PID_KD_GRID[0] < b.kd < PID_KD_GRID[-1]
    # every neighbour of the best at the finest factor was tried and is no better
    tried = {(t.gains.kp_1_s, t.gains.ki_1_s2, t.gains.kd): t.cost for t in search.trials}
    f = PID_REFINE_FACTORS[-1]
    for kp in _neighbours(b.kp_1_s, f):
        for ki in _neighbours(b.ki_1_s2, f):
            for kd in _neighbours(b.kd, f):
                assert tried[(kp, ki, kd)] >= search.cost
    # a run config with the default gains is exactly the search's best trial
    for m, e in zip(PID_SEARCH_PAYLOADS_KG, ranked[0].e_rms_rad):
        res = simulate(fig3_config("pid", m, modes="standard", profile="rig"))
        assert res.status == "done" and res.metrics["e_rms_rad"] == e


# -- the robustness map's cells ----------------------------------------------------------------


def test_robustness_config_sets_lag_on_every_valve_and_scales_the_rates() -> None:
    cfg = robustness_config("arc", 15.0, 3.0, 45.0)
    assert cfg.profile == "rig" and cfg.payload_kg == 45.0 and cfg.duration_s == 12.0
    assert [v.lag_s for v in cfg.valves] == [0.015] * 5
    assert [v.gain_error for v in cfg.valves] == list(FIG3_GAIN_ERRORS)
    assert all(v.hysteresis_pct is None for v in cfg.valves)  # the rig's default play
    assert cfg.adaptation == Adaptation().scaled(3.0)
    assert robustness_config("drc", 0.0, 1.0, 0.0).valves[0].lag_s == 0.0


def _run(status: str = "done", e_final: float = 1e-3, theta1: float = 0.5) -> dict[str, Any]:
    return {
        "status": status,
        "error": None,
        "e_final_rad": e_final,
        "e_max_rad": 4 * e_final,
        "e_rms_rad": 2 * e_final,
        "p_ripple_pa": 2.0e4 * e_final / 1e-3,
        "valve_travel_per_s": 3.0,
        "energy_j": 2500.0,
        "theta1_hat_final": theta1,
        "theta1_true": 0.4,
        "theta1_bounds": (0.25, 1.0),
    }


def test_robustness_row_of_two_runs() -> None:
    r = robustness_row(5.0, 0.3, 25.0, _run(e_final=1e-3), _run(e_final=4e-3))
    assert r["arc_e_final_mrad"] == 1.0 and r["drc_e_final_mrad"] == 4.0
    assert r["arc_e_max_mrad"] == 4.0 and r["drc_e_rms_mrad"] == 8.0
    assert r["e_final_ratio"] == 0.25
    assert r["arc_p_ripple_mpa"] == pytest.approx(0.02) and r["drc_p_ripple_mpa"] == pytest.approx(
        0.08
    )
    assert r["arc_valve_travel_per_s"] == 3.0 and r["drc_energy_kj"] == 2.5
    assert r["theta1_error"] == pytest.approx(0.1) and not r["theta1_at_bound"]
    assert r["status"] == "done"
    top = robustness_row(5.0, 0.3, 25.0, _run(theta1=1.0), _run())
    low = robustness_row(5.0, 0.3, 25.0, _run(theta1=0.25 + 0.5 * BOUND_TOLERANCE), _run())
    assert top["theta1_at_bound"] and low["theta1_at_bound"]
    failed = robustness_row(5.0, 0.3, 25.0, _run("failed"), _run())
    assert failed["status"] == "arc failed" and failed["arc_e_final_mrad"] == math.inf
    both = robustness_row(5.0, 0.3, 25.0, _run("failed"), _run("failed"))
    assert both["status"] == "arc and drc failed"


def test_robustness_summary_counts_cells() -> None:
    good = robustness_row(0.0, 1.0, 0.0, _run(e_final=1e-3, theta1=0.45), _run(e_final=2e-3))
    worse = robustness_row(0.0, 1.0, 0.0, _run(e_final=3e-3, theta1=0.9), _run(e_final=2e-3))
    arc_failed = robustness_row(0.0, 1.0, 0.0, _run("failed", theta1=0.4), _run(e_final=2e-3))
    drc_failed = robustness_row(0.0, 1.0, 0.0, _run(theta1=1.0), _run("failed"))
    s = robustness_summary([good, worse, arc_failed, drc_failed])
    assert s["cells"] == 4 and s["failed_cells"] == 2
    assert s["arc_not_worse_fraction"] == 2 / 4  # good, and ARC finishing where DRC did not
    assert s["arc_rms_not_worse_fraction"] == 2 / 4
    assert s["arc_ripple_max_mpa"] == pytest.approx(0.06)  # the worse cell; failed ones have none
    assert abs(good["theta1_error"]) <= THETA1_TOLERANCE
    assert s["theta1_converged_fraction"] == 1 / 4  # a failed ARC run does not count
    assert s["theta1_at_bound_fraction"] == 1 / 4
