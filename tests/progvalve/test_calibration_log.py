"""Calibration from a measured log: mode inference, the valves' play and lag on the logged
commands, and a rig run's log in psi, degrees and mA at 500 Hz calibrated back to its valves."""

from __future__ import annotations

import dataclasses
import io
import math
import types

import numpy as np
import pytest

from progvalve.calibration import calibrate_log, effective_commands, infer_modes
from progvalve.config import RunConfig
from progvalve.errors import ConfigError
from progvalve.excitation import excitation_plan
from progvalve.flowmap import load_default_flowmap
from progvalve.measured_log import read_measured_log, write_measured_log
from progvalve.modes import Mode
from progvalve.sim import simulate
from progvalve.valves import ValveDeviation


def test_modes_are_inferred_from_the_open_valves() -> None:
    cases = {
        (2, 5): Mode.SE,
        (2, 3): Mode.HSRE,
        (4, 1): Mode.SR,
        (3, 1): Mode.LSRR,
        (): Mode.HOLD,
        (2, 4): Mode.SR,  # the rod side decides
        (1, 5): Mode.SE,
    }
    u = np.zeros((5, len(cases)))
    for k, valves in enumerate(cases):
        for v in valves:
            u[v - 1, k] = 40.0
    assert infer_modes(u).tolist() == [int(m) for m in cases.values()]


def test_effective_commands_apply_play_then_lag() -> None:
    t = np.arange(0.0, 0.05, 1.0e-3)
    u = np.zeros((5, t.size))
    u[:, 1:] = 50.0  # a step at t = 1 ms
    eff = effective_commands(t, u, lag_s=0.006, hysteresis_pct=2.0)
    # rising through the play: the target is the command less half the play, reached by the lag
    expected = 49.0 * (1.0 - np.exp(-(t[2:] - t[1]) / 0.006))
    assert eff[0, 2:] == pytest.approx(expected, rel=1e-9)
    assert np.all(eff[:, :2] == 0.0)
    no_lag = effective_commands(t, u, lag_s=0.0, hysteresis_pct=0.0)
    assert np.all(no_lag[:, 2:] == 50.0)


def test_bad_lag_names_the_field() -> None:
    log = types.SimpleNamespace(series={})
    with pytest.raises(ConfigError) as err:
        calibrate_log(log, load_default_flowmap(), lag_s=-1.0)
    assert err.value.field == "lag_s"


@pytest.fixture(scope="module")
def rig_log_run() -> tuple[object, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(11)
    g, sh = rng.uniform(-0.15, 0.15, 5), rng.uniform(-3.0, 3.0, 5)
    valves = tuple(
        ValveDeviation(gain_error=float(a), deadband_shift_pct=float(b))
        for a, b in zip(g, sh, strict=True)
    )
    plan = excitation_plan(60.0)
    res = simulate(
        RunConfig(profile="rig", duration_s=60.0, seed=11, valves=valves), reference=plan.table
    )
    return res, g, sh


@pytest.mark.slow
@pytest.mark.parametrize("with_mode", [True, False])
def test_rig_log_in_psi_deg_ma_calibrates_to_the_true_valves(
    rig_log_run: tuple[object, np.ndarray, np.ndarray], with_mode: bool
) -> None:
    res, g, sh = rig_log_run
    buf = io.StringIO()
    units = {"angle": "deg", "pressure": "psi", "command": "ma"}
    write_measured_log(res, buf, units=units, rate_hz=500.0, mode=with_mode, max_current_ma=800.0)
    log = read_measured_log(buf.getvalue(), max_current_ma=800.0)
    assert log.sample_rate_hz == pytest.approx(500.0)
    assert (log.mode is not None) == with_mode
    cal = calibrate_log(log, load_default_flowmap(), lag_s=0.006, hysteresis_pct=2.0)
    assert cal.mode_source == ("logged" if with_mode else "inferred")
    for v in cal.result.valves:
        assert v.identified, v.reason
        err_g = abs(v.gain_error - g[v.valve - 1])
        err_s = abs(v.deadband_shift_pct - sh[v.valve - 1])
        assert math.isfinite(v.gain_error_std) and v.gain_error_std > 0.0
        assert v.command_range_pct[1] - v.command_range_pct[0] > 15.0
        assert v.n_open_samples > 200
        assert err_g <= 0.03, v
        assert err_s <= 1.0, v
    # the plant's β_e is 0.8 of the nominal one (docs/model/rig.md)
    assert 0.6 * 7.0e8 < cal.beta_e_pa < 0.95 * 7.0e8


@pytest.mark.slow
def test_calibrated_model_predicts_a_fresh_log_of_the_machine(
    rig_log_run: tuple[object, np.ndarray, np.ndarray],
) -> None:
    """The calibration of one log (maps and fitted plant) replays another log of the same
    machine, recorded on another day (another plan length, other noise), with a pressure fit
    of at least 70 % per chamber (the quiet controller shuts the chambers in the dwells, where
    the open-loop replay keeps what offset it has), and better than the catalogue maps do."""
    from progvalve.calibration import calibrated_map
    from progvalve.validation import ReplayPlant, validate_log

    res, g, sh = rig_log_run
    units = {"angle": "deg", "pressure": "psi", "command": "ma"}
    buf = io.StringIO()
    write_measured_log(res, buf, units=units, rate_hz=500.0, max_current_ma=800.0)
    cat = load_default_flowmap()
    cal = calibrate_log(
        read_measured_log(buf.getvalue(), max_current_ma=800.0), cat, lag_s=0.006,
        hysteresis_pct=2.0,
    )  # fmt: skip
    maps = [calibrated_map(cat, e) for e in cal.result.valves]
    valves = tuple(
        ValveDeviation(gain_error=float(a), deadband_shift_pct=float(b))
        for a, b in zip(g, sh, strict=True)
    )
    fresh = simulate(
        RunConfig(profile="rig", duration_s=45.0, seed=99, valves=valves),
        reference=excitation_plan(45.0).table,
    )
    buf = io.StringIO()
    write_measured_log(fresh, buf, units=units, rate_hz=500.0, max_current_ma=800.0)
    log = read_measured_log(buf.getvalue(), max_current_ma=800.0).series
    calibrated = validate_log(log, maps, plant=ReplayPlant.from_calibration(cal))
    catalogue = validate_log(log, cat)
    assert calibrated.fit_p1_pct >= 70.0 and calibrated.fit_p2_pct >= 70.0, (
        calibrated.summary()
    )  # the chambers rest shut in the dwells, where an open-loop replay keeps its offset
    assert calibrated.fit_p1_pct > catalogue.fit_p1_pct + 20.0
    assert calibrated.fit_p2_pct > catalogue.fit_p2_pct + 20.0
    # the fitted plant matters: the same maps on the nominal plant predict worse
    nominal = validate_log(log, maps)
    assert calibrated.fit_p1_pct > nominal.fit_p1_pct and calibrated.fit_p2_pct > nominal.fit_p2_pct
    params = cal.plant_parameters()
    assert params["lag_s"] == 0.006 and params["hysteresis_pct"] == 2.0
    assert params["beta_e_pa"] == cal.beta_e_pa and params["sensor_delay_s"] >= 0.0


# -- the steps of calibrate_log, each on its own ------------------------------------------------


def _flat_log(n: int = 1000, dt_s: float = 1.0e-3) -> dict[str, np.ndarray]:
    """A log of a boom held at mid-stroke: 30 bar and 20 bar in the chambers, valves shut."""
    from progvalve.boom import BoomParams

    b = BoomParams()
    q_mid = 0.5 * (b.q_min_rad + b.q_max_rad)
    series = {
        "t_s": np.arange(n) * dt_s,
        "q_rad": np.full(n, q_mid),
        "p1_pa": np.full(n, 3.0e6),
        "p2_pa": np.full(n, 2.0e6),
    }
    for i in range(1, 6):
        series[f"u{i}_pct"] = np.zeros(n)
    return series


def test_log_series_fills_supply_and_tank_and_counts_mode_mismatches() -> None:
    from progvalve.boom import BoomParams
    from progvalve.calibration import log_series

    b = BoomParams()
    s = _flat_log(20)
    s["u2_pct"][:10] = 40.0  # valve 2 alone: SE by the open valves
    s["u5_pct"][:10] = 40.0
    inferred = log_series(s, b)
    assert inferred.mode_source == "inferred" and inferred.mode_mismatch_samples == 0
    assert np.all(inferred.ps_pa == b.p_supply_pa) and np.all(inferred.pr_pa == b.p_tank_pa)
    assert inferred.u_pct.shape == (5, 20)
    assert inferred.mode_samples()["SE"] == 10 and inferred.mode_samples()["HOLD"] == 10
    s["mode"] = np.full(20, float(Mode.SE))  # logged SE also while every valve is shut
    logged = log_series(s, b)
    assert logged.mode_source == "logged" and logged.mode_mismatch_samples == 10
    assert logged.mode_samples()["SE"] == 20


def test_balance_windows_leave_out_low_pressure_and_integrate_by_trapezoid() -> None:
    from progvalve.boom import BoomParams
    from progvalve.calibration import balance_windows, log_series

    s = _flat_log(1000)
    s["p1_pa"][105:108] = 1.0e5  # below 2 bar: the windows holding these samples go
    w = balance_windows(log_series(s, BoomParams()), BoomParams(), 0.02)
    assert w.n_windows == 49 - 1  # 20-sample windows [0, 20], [20, 40], ...; [100, 120] out
    assert 100 not in w.starts.tolist() and w.starts.tolist()[:5] == [0, 20, 40, 60, 80]
    assert np.all(w.ends - w.starts == 20)
    assert w.trapezoid(np.full(1000, 2.0)) == pytest.approx(np.full(48, 2.0 * 0.02))
    assert int(w.used_samples().sum()) == 48 * 20
    s["q_rad"][:] = BoomParams().q_min_rad  # the piston at its end stop: no window is kept
    assert balance_windows(log_series(s, BoomParams()), BoomParams(), 0.02).n_windows == 0


def test_measured_side_reads_the_sensors_later() -> None:
    from progvalve.boom import BoomParams
    from progvalve.calibration import balance_windows, log_series, measured_side

    b = BoomParams()
    s = _flat_log(200)
    s["p1_pa"] = 3.0e6 + 1.0e7 * s["t_s"]  # a ramp: 10 kPa per 1 ms sample
    s["pr_pa"] = np.full(200, 1.0e5)
    series = log_series(s, b)
    w = balance_windows(series, b, 0.02)
    now, later = measured_side(series, w, b, 0.0), measured_side(series, w, b, 1.0e-3)
    np.testing.assert_allclose(later.p1_pa[:-1], s["p1_pa"][1:])
    assert later.p1_pa[-1] == s["p1_pa"][-1]  # held at the last sample
    np.testing.assert_allclose(now.dp_pa[0], s["p1_pa"] - 1.0e5)  # the logged tank pressure
    np.testing.assert_allclose(now.dp_pa[1], b.p_supply_pa - s["p1_pa"])
    np.testing.assert_allclose(now.dp_pa[2], s["p1_pa"] - s["p2_pa"])
    np.testing.assert_allclose(now.leak_pa_s, w.trapezoid(s["p1_pa"] - s["p2_pa"]))
    assert np.all(now.dx_m == 0.0)


def test_oil_compliance_without_air_is_the_liquid_volume_over_beta() -> None:
    from progvalve.boom import BoomParams
    from progvalve.calibration import OilCompliance, balance_windows, log_series, measured_side

    b = BoomParams()
    s = _flat_log(200)
    s["p1_pa"] = 3.0e6 + 1.0e7 * s["t_s"]
    series = log_series(s, b)
    w = balance_windows(series, b, 0.02)
    side = measured_side(series, w, b, 0.0)
    oil = OilCompliance.for_log(series)
    c1, c2 = oil.window_volumes(side, w, 7.0e8, 0.0)
    np.testing.assert_allclose(c1, side.v1_m3[0] / 7.0e8 * 2.0e5, rtol=1e-9)  # 20 samples
    assert np.all(c2 == 0.0)
    c1_air, _ = oil.window_volumes(side, w, 7.0e8, 0.01)
    assert np.all(c1_air > c1)  # air makes the oil softer


def test_valve_coverage_names_why_a_valve_cannot_be_identified() -> None:
    from progvalve.calibration import valve_coverage

    n = 1000
    u = np.zeros((5, n))
    u[0] = np.linspace(0.0, 80.0, n)  # valve 1: a wide sweep
    u[1, :500] = 40.0  # valve 2: one command only
    u[2, :100] = np.linspace(30.0, 90.0, 100)  # valve 3: too few samples
    dp = np.full((5, n), 1.0e6)
    cov = valve_coverage(u, dp)
    assert cov[0].identifiable and cov[0].n_open_samples == n - 1
    assert cov[0].command_range_pct[1] == pytest.approx(80.0)
    assert cov[0].dp_range_bar == pytest.approx((10.0, 10.0))
    assert "cannot be told apart" in (cov[1].reason or "")
    assert "only 100 samples" in (cov[2].reason or "")
    assert cov[3].n_open_samples == 0 and math.isnan(cov[3].dp_range_bar[0])
    used = np.zeros(n, dtype=bool)
    used[:150] = True  # only the first samples count: valve 1 has too few there
    assert not valve_coverage(u, dp, used)[0].identifiable


def test_fit_soft_l1_recovers_a_line_with_its_spread() -> None:
    from progvalve.calibration import fit_soft_l1

    rng = np.random.default_rng(3)
    x = np.linspace(0.0, 1.0, 400)
    y = 0.3 * x - 0.1 + rng.normal(0.0, 0.01, x.size)

    def residuals(p: np.ndarray) -> np.ndarray:
        r: np.ndarray = p[0] * x + p[1] - y
        return r

    bounds = (np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    fit = fit_soft_l1(residuals, np.zeros(2), bounds, np.ones(2), have_data=True)
    slope, icpt = np.polyfit(x, y, 1)
    assert fit.x == pytest.approx([slope, icpt], abs=2e-3)
    assert 0.0 < fit.std[0] < 0.01 and fit.rms == pytest.approx(0.01, rel=0.2)
    nothing = fit_soft_l1(lambda p: y, np.zeros(0), bounds, np.ones(0), have_data=True)
    assert nothing.x.size == 0 and nothing.rms == pytest.approx(np.sqrt(np.mean(y * y)))
    none = fit_soft_l1(residuals, np.zeros(2), bounds, np.ones(2), have_data=False)
    assert math.isnan(none.rms) and np.all(np.isnan(none.std))


@pytest.fixture(scope="module")
def ideal_run() -> dict[str, np.ndarray]:
    """An ideal-profile DRC run over most of the stroke with the paper's valve errors."""
    from progvalve import TrajectoryParams
    from progvalve.experiments import fig3_config

    traj = TrajectoryParams(v_max_rad_s=1.0, q_start_rad=-0.4, q_end_rad=0.65)
    cfg = fig3_config("drc", 0.0, modes="auto", trajectory=traj, profile="ideal")
    return simulate(dataclasses.replace(cfg, duration_s=6.0)).series


def test_residual_model_is_small_at_the_true_valves(ideal_run: dict[str, np.ndarray]) -> None:
    """On the ideal plant (no lag, play, air, leakage or delay; nominal β_e) the balances close
    at the true valves and not at the catalogue's."""
    from progvalve.boom import BoomParams
    from progvalve.calibration import (
        LogResidualModel,
        PlantTerms,
        balance_windows,
        log_series,
        measured_side,
        valve_coverage,
    )
    from progvalve.experiments import FIG3_GAIN_ERRORS, FIG3_SHIFTS_PCT

    b = BoomParams()
    series = log_series(ideal_run, b)
    w = balance_windows(series, b, 0.02)
    cov = valve_coverage(series.u_pct, measured_side(series, w, b, 0.0).dp_pa, w.used_samples())
    free = [i for i, c in enumerate(cov) if c.identifiable]
    # auto modes: regeneration; valve 4 only raises the rod before it, too little to identify
    assert {0, 1, 2} <= set(free) and 3 not in free
    plant = PlantTerms(fit_air=False, fit_leakage=False, fit_delay=False)
    model = LogResidualModel(series, w, series.u_pct, (load_default_flowmap(),) * 5, b, free, plant)
    x0, (lo, hi), _ = model.start()
    assert x0.size == 2 * len(free) + 1 and np.all(lo < x0) and np.all(x0 < hi)
    true = np.concatenate([[FIG3_GAIN_ERRORS[i], FIG3_SHIFTS_PCT[i]] for i in free] + [[1.0]])
    m = model.unpack(true)
    assert m.gain_error[3] == 0.0 and m.gain_error[0] == FIG3_GAIN_ERRORS[0]
    assert m.beta_factor == 1.0 and m.air_fraction == 0.0 and m.sensor_delay_s == 0.0
    r_true, r_cat = model(true), model(x0)
    assert r_true.size == 2 * w.n_windows
    # the model holds the valves it does not fit at the catalogue's: judge it where those are
    # shut whatever their true shift (below the catalogue's cracking by the shift bound)
    shut_pct = (
        load_default_flowmap().cracking_command_pct - RunConfig().uncertainty.valve_shift_bound_pct
    )
    fixed = [i for i in range(5) if i not in free]
    shut = np.array(
        [np.all(series.u_pct[fixed, a:e] < shut_pct) for a, e in zip(w.starts, w.ends, strict=True)]
    )
    assert 0.8 * w.n_windows < shut.sum() < w.n_windows  # valve 4 does open, briefly
    both = np.concatenate([shut, shut])
    rms_true = np.sqrt(np.mean(r_true[both] ** 2))
    rms_cat = np.sqrt(np.mean(r_cat[both] ** 2))
    assert rms_true < 0.1 * rms_cat, (rms_true, rms_cat)
