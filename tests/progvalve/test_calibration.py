"""Valve calibration from run data (per-valve gain error and deadband shift)."""

from __future__ import annotations

import numpy as np
import pytest

from progvalve import TrajectoryParams, simulate
from progvalve.calibration import calibrate, calibrated_map
from progvalve.experiments import FIG3_GAIN_ERRORS, FIG3_SHIFTS_PCT, fig3_config
from progvalve.flowmap import load_default_flowmap


@pytest.fixture(scope="module")
def calibration_runs() -> list[dict[str, np.ndarray]]:
    """DRC runs over most of the stroke at two speeds, with and without regeneration."""
    runs = []
    for modes in ("auto", "standard"):
        for v in (0.4, 1.0):
            traj = TrajectoryParams(v_max_rad_s=v, q_start_rad=-0.4, q_end_rad=0.65)
            cfg = fig3_config("drc", 25.0, modes=modes, trajectory=traj, profile="ideal")
            runs.append(simulate(cfg).series)
    return runs


@pytest.mark.slow
def test_estimates_match_true_valves(calibration_runs: list[dict[str, np.ndarray]]) -> None:
    res = calibrate(calibration_runs, load_default_flowmap())
    assert res.n_samples > 10_000
    for est, g, s in zip(res.valves, FIG3_GAIN_ERRORS, FIG3_SHIFTS_PCT):
        assert est.identified, est
        assert abs(est.gain_error - g) <= 0.03, est
        assert abs(est.deadband_shift_pct - s) <= 1.0, est
        assert est.gain_error_std < 0.01 and est.deadband_shift_std_pct < 0.5
        assert est.dp_range_bar[1] > est.dp_range_bar[0]


@pytest.mark.slow
def test_unused_valve_is_not_identified(calibration_runs: list[dict[str, np.ndarray]]) -> None:
    series = {k: v.copy() for k, v in calibration_runs[0].items()}
    series["u4_pct"][:] = 0.0  # as if valve 4 had never been commanded
    series["u1_pct"][series["u1_pct"] > 0] = 40.0  # valve 1 only ever at one command
    res = calibrate([series], load_default_flowmap())
    v1, v4 = res.valves[0], res.valves[3]
    assert not v4.identified and v4.n_open_samples == 0 and "valve 4" in (v4.reason or "")
    assert not v1.identified and "cannot be told apart" in (v1.reason or "")


def test_calibrated_map_reproduces_true_valve() -> None:
    from progvalve.calibration import ValveEstimate

    cat = load_default_flowmap()
    est = ValveEstimate(2, True, -0.15, 4.0, 0.0, 0.0, 1000, (1.0, 60.0), (30.0, 90.0))
    cal = calibrated_map(cat, est)
    rng = np.random.default_rng(0)
    dp = rng.uniform(2e5, 6e6, 200)
    u = rng.uniform(0.0, 100.0, 200)
    expected = 0.85 * cat.flow(dp, np.clip(u - 4.0, 0.0, 100.0))
    np.testing.assert_allclose(cal.flow(dp, u), expected, rtol=1e-9, atol=1e-12)
    assert cal.cracking_pct[0] == pytest.approx(34.0)
    assert "calibrated" in cal.comments[0].lower()
    # the CSV round-trips through the parser
    from progvalve import parse_flowmap_csv

    again = parse_flowmap_csv(cal.to_csv(), name="x")
    np.testing.assert_allclose(again.q_m3_s, cal.q_m3_s, rtol=1e-6, atol=1e-9)


def test_amplifier_settings_from_catalogue_and_calibrated_maps() -> None:
    from progvalve.calibration import (
        ValveEstimate,
        amplifier_settings,
        amplifier_settings_csv,
    )

    cat = load_default_flowmap()
    s = amplifier_settings(cat, 2, max_current_ma=800.0)
    assert s.threshold_pct == 30.0 and s.max_pct == 100.0
    assert s.rated_flow_lpm == pytest.approx(30.0) and s.rated_command_pct == pytest.approx(100.0)
    assert s.threshold_ma == pytest.approx(240.0) and s.max_ma == pytest.approx(800.0)
    # a valve 15 % stronger than the catalogue reaches the catalogue's rated flow earlier
    strong = calibrated_map(cat, ValveEstimate(1, True, 0.15, 3.0, 0, 0, 1000, (1, 60), (30, 90)))
    s1 = amplifier_settings(strong, 1, rated_flow_lpm=30.0)
    assert s1.threshold_pct == pytest.approx(33.0)
    assert 80.0 < s1.rated_command_pct < 100.0
    assert strong.flow_scalar(14e5, s1.rated_command_pct) == pytest.approx(30.0 / 60000.0)
    text = amplifier_settings_csv([s, s1])
    lines = text.strip().splitlines()
    assert lines[0].startswith("valve,threshold_pct") and len(lines) == 3
    assert lines[2].split(",")[0] == "1" and lines[2].endswith(",,,")


@pytest.mark.slow
def test_calibrated_maps_remove_drc_steady_error(
    calibration_runs: list[dict[str, np.ndarray]],
) -> None:
    """With the calibrated maps the controller's flow model is right.

    At 0 kg DRC's steady error is caused by the flow-map errors and falls far below half.
    At 25 kg it is caused mostly by the payload DRC does not know (θ̂1 stays 1), which no valve
    calibration can remove: the error still falls, but not to half (README, "Calibration").
    """
    cat = load_default_flowmap()
    res = calibrate(calibration_runs, cat)
    cal = tuple(calibrated_map(cat, est) for est in res.valves)
    for m, factor in ((0.0, 0.5), (25.0, 1.0)):
        cfg = fig3_config("drc", m, profile="ideal")
        base = simulate(cfg)
        tuned = simulate(cfg, controller_maps=cal)
        assert tuned.status == base.status == "done"
        assert tuned.metrics["e_final_rad"] < factor * base.metrics["e_final_rad"], m


def test_calibration_evaluates_the_plants_valve_law() -> None:
    """The calibration's vectorised true-valve flows (the law's kernels run on arrays) equal
    the plant's compiled valve bank at the same openings and pressure drops."""
    from progvalve.valves import TrueValveBank, ValveDeviation, deviation_record, true_flows

    cat = load_default_flowmap()
    maps = (cat,) * 5
    g = np.array(FIG3_GAIN_ERRORS)
    s = np.array(FIG3_SHIFTS_PCT)
    rng = np.random.default_rng(5)
    u = rng.uniform(-5.0, 100.0, (5, 300))
    dp = rng.uniform(-2.0e6, 8.0e6, (5, 300))
    qv = true_flows(maps, deviation_record(g, s), dp, u)
    bank = TrueValveBank(
        maps,
        tuple(ValveDeviation(gain_error=a, deadband_shift_pct=b) for a, b in zip(g, s)),
    )
    for k in range(u.shape[1]):
        bank.reset(np.maximum(u[:, k], 0.0).tolist())
        np.testing.assert_allclose(qv[:, k], bank.flows(tuple(dp[:, k])), rtol=1e-12, atol=0.0)
    assert np.all(qv[u <= 0.0] == 0.0) and np.any(qv != 0.0)
