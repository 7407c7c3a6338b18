"""Calibration from a measured log: mode inference, the valves' play and lag on the logged
commands, and a rig run's log in psi, degrees and mA at 500 Hz calibrated back to its valves."""

from __future__ import annotations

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
    of at least 90 % per chamber, and better than the catalogue maps do."""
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
    assert calibrated.fit_p1_pct >= 90.0 and calibrated.fit_p2_pct >= 90.0, calibrated.summary()
    assert calibrated.fit_p1_pct > catalogue.fit_p1_pct + 20.0
    assert calibrated.fit_p2_pct > catalogue.fit_p2_pct + 20.0
    # the fitted plant matters: the same maps on the nominal plant predict worse
    nominal = validate_log(log, maps)
    assert calibrated.fit_p1_pct > nominal.fit_p1_pct and calibrated.fit_p2_pct > nominal.fit_p2_pct
    params = cal.plant_parameters()
    assert params["lag_s"] == 0.006 and params["hysteresis_pct"] == 2.0
    assert params["beta_e_pa"] == cal.beta_e_pa and params["sensor_delay_s"] >= 0.0
