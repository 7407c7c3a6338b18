"""What a machine would feel, as floors over noise seeds (docs/model/simulation.md, §Metrics).

The closed loop is chaotic: each figure is the mean over the sensor-noise seeds 0 … 4 of the
Fig. 3 scenario on the rig, never one run. ``benchmarks/controller_floors.py`` prints the
same figures with their spread.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from progvalve import RunConfig, TrajectoryParams, simulate
from progvalve.batch import run_batch
from progvalve.config import Adaptation
from progvalve.excitation import random_valves
from progvalve.experiments import fig3_config, fig3_valves, run_robustness

pytestmark = pytest.mark.slow

SEEDS = range(5)
MPA = 1.0e6


def seed_means(cfg: RunConfig) -> dict[str, float]:
    """The mean over :data:`SEEDS` of each scalar metric of ``cfg``."""
    out = run_batch([cfg.replace(seed=s).to_dict() for s in SEEDS], workers=2)
    runs = [r.metrics for r in out]
    assert all(r.status == "done" for r in out)
    keys = [k for k, v in runs[0].items() if isinstance(v, float)]
    return {k: float(np.mean([m[k] for m in runs])) for k in keys}


@pytest.fixture(scope="module")
def fig3() -> dict[tuple[str, float], dict[str, float]]:
    return {
        (c, m): seed_means(fig3_config(c, m)) for c in ("arc", "drc", "pid") for m in (0.0, 25.0)
    }


@pytest.mark.parametrize("ctrl", ["arc", "drc"])
@pytest.mark.parametrize("payload_kg", [0.0, 25.0])
def test_no_pressure_limit_cycle_and_quiet_valves(
    fig3: dict[tuple[str, float], dict[str, float]], ctrl: str, payload_kg: float
) -> None:
    m = fig3[(ctrl, payload_kg)]
    assert m["p_ripple_pa"] <= 0.05 * MPA, m["p_ripple_pa"]
    assert m["valve_travel_per_s"] <= 5.0, m["valve_travel_per_s"]


@pytest.mark.parametrize("payload_kg", [0.0, 25.0])
def test_arc_spends_about_what_drc_does(
    fig3: dict[tuple[str, float], dict[str, float]], payload_kg: float
) -> None:
    arc, drc = fig3[("arc", payload_kg)], fig3[("drc", payload_kg)]
    assert arc["energy_j"] <= 1.15 * drc["energy_j"]
    assert arc["energy_rest_j"] < 0.1 * arc["energy_j"]  # the energy goes into the moves


def test_arc_tracks_better_than_drc_and_the_pid(
    fig3: dict[tuple[str, float], dict[str, float]],
) -> None:
    for m, pid_factor in ((0.0, 1.5), (25.0, 3.0)):
        arc, drc, pid = fig3[("arc", m)], fig3[("drc", m)], fig3[("pid", m)]
        assert arc["e_rms_rad"] <= pid["e_rms_rad"] / pid_factor, m
        assert arc["e_rms_rad"] <= drc["e_rms_rad"], m
        assert arc["e_final_rad"] <= 1.0e-3, m


def test_slow_valves_do_not_limit_cycle() -> None:
    """Every valve's lag at 12 ms, twice the datasheet's: no limit cycle, better than PID."""
    lag12 = tuple(dataclasses.replace(v, lag_s=0.012) for v in fig3_valves())
    arc = seed_means(fig3_config("arc", 0.0).replace(valves=lag12))
    pid = seed_means(fig3_config("pid", 0.0).replace(valves=lag12))
    assert arc["p_ripple_pa"] <= 0.05 * MPA
    assert arc["e_rms_rad"] <= pid["e_rms_rad"]


UNSEEN: dict[str, dict[str, Any]] = {
    "10 kg, random valves, lag 9 ms": {
        "payload_kg": 10.0,
        "valves": tuple(dataclasses.replace(v, lag_s=0.009) for v in random_valves(7)),
    },
    "35 kg, random valves, a short move": {
        "payload_kg": 35.0,
        "valves": random_valves(11),
        "trajectory": TrajectoryParams(q_start_rad=-0.1, q_end_rad=0.4, v_max_rad_s=0.6),
    },
    "45 kg, the paper's valves, lag 4 ms": {
        "payload_kg": 45.0,
        "valves": tuple(dataclasses.replace(v, lag_s=0.004) for v in fig3_valves()),
    },
}


@pytest.mark.parametrize("case", list(UNSEEN))
def test_machines_the_gains_were_not_designed_on(case: str) -> None:
    """No limit cycle and better tracking than DRC on other loads, lags, valves and moves.
    (Not asserted here: the short move's valves travel 6 strokes/s, DRC's as many; at 45 kg
    ARC spends 1.8× DRC's energy, lifting the load in SE where DRC, believing no payload,
    stays in HSRE and lags 16 mrad rms.)"""
    changes = UNSEEN[case]
    arc = seed_means(fig3_config("arc", 0.0).replace(**changes))
    drc = seed_means(fig3_config("drc", 0.0).replace(**changes))
    assert arc["p_ripple_pa"] <= 0.05 * MPA, arc["p_ripple_pa"]
    assert arc["e_rms_rad"] <= drc["e_rms_rad"]
    assert arc["e_final_rad"] <= 1.0e-3


def test_robustness_map() -> None:
    """Valve lags 0 … 20 ms × adaptation rates × payloads: ARC's rms error at most DRC's in
    all cells but the 0 kg ones at 20 ms of lag (three times the datasheet's, where the
    pressure loops' phase margin is gone), no limit cycle up to 15 ms."""
    res = run_robustness(workers=2)
    rows = res.rows
    assert res.summary["failed_cells"] == 0
    worse = [r for r in rows if r["arc_e_rms_mrad"] > r["drc_e_rms_mrad"]]
    assert all(r["lag_ms"] == 20.0 and r["payload_kg"] == 0.0 for r in worse), worse
    assert res.summary["arc_rms_not_worse_fraction"] >= 0.93
    # one seed per cell: the 15 ms, 0 kg cells spread by about ±0.01 MPa over the noise seeds
    assert max(r["arc_p_ripple_mpa"] for r in rows if r["lag_ms"] <= 15.0) <= 0.11


def test_per_valve_estimates_of_the_valves_a_run_opens() -> None:
    """60 s of the paper's moves at 10 kg on random valves: each valve the run opened beyond
    45 % for a second ends within ±1.5 % of its shift and ±0.07 of its gain error (the
    controller's nominal β_e and supply pressure, which the rig's are not, bias the gains by
    up to 0.07); a valve it never opened so far keeps the catalogue and says it learnt
    nothing."""
    for seed in (0, 1):
        valves = random_valves(seed, gain_bound=0.12, shift_bound_pct=4.0)
        cfg = fig3_config("arc", 10.0, duration_s=60.0).replace(
            valves=valves, adaptation=Adaptation(flow_errors="per_valve"), seed=seed
        )
        res = simulate(cfg)
        s, m = res.series, res.metrics
        dt = float(s["t_s"][1] - s["t_s"][0])
        learnt = 0
        for i, v in enumerate(valves):
            open_s = float(np.sum(s[f"u{i + 1}_pct"] > 45.0)) * dt
            if open_s >= 1.0:
                learnt += 1
                assert abs(m["valve_gain_hat"][i] - v.gain_error) <= 0.07, (seed, i)
                assert abs(m["valve_shift_hat_pct"][i] - v.deadband_shift_pct) <= 1.5, (seed, i)
                assert m["valve_learnt_s"][i] > 1.0
            elif m["valve_learnt_s"][i] == 0.0:
                assert m["valve_gain_hat"][i] == 0.0 and m["valve_shift_hat_pct"][i] == 0.0
        assert learnt >= 2
