"""Model validation: a measured log replayed through the valve and chamber model."""

from __future__ import annotations

import io
from typing import Any

import numpy as np
import pytest

from progvalve import simulate
from progvalve.errors import ConfigError
from progvalve.experiments import FIG3_GAIN_ERRORS, FIG3_SHIFTS_PCT
from progvalve.measured_log import read_measured_log, write_measured_log
from progvalve.validation import ReplayPlant, nrmse_fit_pct, validate_log
from progvalve.valves import ValveDeviation

VALVES = [
    {"gain_error": g, "deadband_shift_pct": s}
    for g, s in zip(FIG3_GAIN_ERRORS, FIG3_SHIFTS_PCT, strict=True)
]
TRUE = [ValveDeviation(**v) for v in VALVES]


@pytest.fixture(scope="module")
def ideal_series() -> dict[str, Any]:
    """A run of the ideal plant: its own states are a noise-free 'log'."""
    return dict(
        simulate(
            {"profile": "ideal", "duration_s": 4.0, "payload_kg": 10.0, "valves": VALVES}
        ).series
    )


@pytest.fixture(scope="module")
def rig_log() -> dict[str, Any]:
    """A 500 Hz measured log of a rig-profile run, written and read back as a rig's CSV."""
    res = simulate({"profile": "rig", "duration_s": 4.0, "payload_kg": 10.0, "valves": VALVES})
    buf = io.StringIO()
    write_measured_log(res, buf, rate_hz=500.0)
    return read_measured_log(buf.getvalue().encode()).series


def test_fit_formula() -> None:
    y = np.array([0.0, 1.0, 2.0, 3.0])
    assert nrmse_fit_pct(y, y) == 100.0
    assert nrmse_fit_pct(y, np.full(4, y.mean())) == pytest.approx(0.0)
    # ‖y − ŷ‖ = 1 against ‖y − ȳ‖ = √5
    assert nrmse_fit_pct(y, y + np.array([1.0, 0, 0, 0])) == pytest.approx(
        100 * (1 - 1 / np.sqrt(5))
    )
    assert np.isnan(nrmse_fit_pct(np.ones(3), np.zeros(3)))


def test_ideal_run_replayed_with_its_true_valves_reproduces_its_pressures(
    ideal_series: dict[str, Any],
) -> None:
    ideal = ReplayPlant(profile="ideal")
    true = validate_log(ideal_series, valves=TRUE, plant=ideal)
    assert true.fit_p1_pct > 99.0 and true.fit_p2_pct > 99.0
    np.testing.assert_allclose(true.p1_predicted_pa, ideal_series["p1_pa"], atol=2e4)
    # the rig's chamber side (air, leakage, the valves' default lag) is not this plant
    rig = validate_log(ideal_series, valves=TRUE)
    assert rig.fit_p1_pct < true.fit_p1_pct - 5.0
    cat = validate_log(ideal_series, plant=ideal)  # the catalogue map: the valves' errors show
    assert cat.fit_p1_pct < true.fit_p1_pct - 20.0
    assert cat.fit_p2_pct < true.fit_p2_pct - 20.0
    assert true.valve_flows_m3_s.shape == (5, ideal_series["t_s"].size)


def test_rig_log_fits_better_with_the_true_valves_than_the_catalogue(
    rig_log: dict[str, Any],
) -> None:
    cat = validate_log(rig_log)
    true = validate_log(rig_log, valves=TRUE)
    assert true.fit_p1_pct > cat.fit_p1_pct
    assert true.fit_p2_pct > cat.fit_p2_pct
    assert true.rmse_p1_pa < cat.rmse_p1_pa and true.rmse_p2_pa < cat.rmse_p2_pa
    np.testing.assert_array_equal(true.p1_measured_pa, rig_log["p1_pa"])
    assert true.p1_predicted_pa[0] == rig_log["p1_pa"][0]


@pytest.mark.parametrize("profile", ["rig", "ideal"])
def test_python_engine_gives_the_same_prediction(rig_log: dict[str, Any], profile: str) -> None:
    short = {k: np.asarray(v)[:300] for k, v in rig_log.items()}
    plant = ReplayPlant(profile=profile, sensor_delay_s=0.001)  # type: ignore[arg-type]
    a = validate_log(short, valves=TRUE, plant=plant)
    b = validate_log(short, valves=TRUE, plant=plant, engine="python")
    np.testing.assert_array_equal(a.p1_predicted_pa, b.p1_predicted_pa)
    np.testing.assert_array_equal(a.p2_predicted_pa, b.p2_predicted_pa)
    np.testing.assert_array_equal(a.valve_flows_m3_s, b.valve_flows_m3_s)


def test_the_rig_plant_of_the_log_predicts_it_best(rig_log: dict[str, Any]) -> None:
    """The log's own plant (true valves with their lag and play, the true boom's β_e and dead
    volumes, its air and leakage) predicts it better than the nominal rig, which predicts it
    better than the ideal model."""
    from progvalve.boom import BoomParams
    from progvalve.config import TrueBoom

    own = validate_log(rig_log, valves=TRUE, boom=TrueBoom().apply(BoomParams()))
    nominal = validate_log(rig_log, valves=TRUE)
    ideal = validate_log(rig_log, valves=TRUE, plant=ReplayPlant(profile="ideal"))
    assert own.fit_p1_pct > nominal.fit_p1_pct > ideal.fit_p1_pct
    assert own.fit_p2_pct > nominal.fit_p2_pct > ideal.fit_p2_pct
    assert own.fit_p1_pct > 80.0 and own.fit_p2_pct > 80.0


def test_a_sensor_delay_compares_the_model_with_later_samples(rig_log: dict[str, Any]) -> None:
    """With a delay d the prediction at t is the model's state at t − d: the first samples
    repeat the initial state, and the rest is the undelayed prediction of the log read d
    later, shifted back."""
    short = {k: np.asarray(v)[:400] for k, v in rig_log.items()}
    d = 0.004  # two samples at 500 Hz
    late = validate_log(short, valves=TRUE, plant=ReplayPlant(sensor_delay_s=d))
    t = np.asarray(short["t_s"])
    sensors = ("q_rad", "p1_pa", "p2_pa", "ps_pa")
    shifted = dict(short)
    for k in sensors:
        shifted[k] = np.interp(np.minimum(t + d, t[-1]), t, np.asarray(short[k]))
    base = validate_log(shifted, valves=TRUE)
    np.testing.assert_allclose(late.p1_predicted_pa[2:], base.p1_predicted_pa[:-2], rtol=1e-9)
    assert late.p1_predicted_pa[0] == late.p1_predicted_pa[1] == base.p1_predicted_pa[0]
    np.testing.assert_array_equal(late.p1_measured_pa, short["p1_pa"])


@pytest.mark.parametrize(
    ("plant", "field"),
    [
        (ReplayPlant(profile="mixed"), "plant.profile"),  # type: ignore[arg-type]
        (ReplayPlant(beta_e_pa=-1.0), "plant.beta_e_pa"),
        (ReplayPlant(air_fraction=float("nan")), "plant.air_fraction"),
        (ReplayPlant(sensor_delay_s=2.0), "plant.sensor_delay_s"),
        (ReplayPlant(profile="ideal", leakage_m3_s_pa=1e-13), "plant.leakage_m3_s_pa"),
    ],
)
def test_bad_plant_names_the_field(rig_log: dict[str, Any], plant: ReplayPlant, field: str) -> None:
    with pytest.raises(ConfigError) as e:
        validate_log(rig_log, plant=plant)
    assert e.value.field == field


def test_bad_input_names_the_field(rig_log: dict[str, Any]) -> None:
    missing = {k: v for k, v in rig_log.items() if k != "u3_pct"}
    with pytest.raises(ConfigError) as e:
        validate_log(missing)
    assert e.value.field == "series.u3_pct"
    from progvalve.flowmap import load_default_flowmap

    with pytest.raises(ConfigError) as e:
        validate_log(rig_log, [load_default_flowmap()] * 2)
    assert e.value.field == "maps"
    bad = {**rig_log, "p2_pa": np.where(np.arange(rig_log["t_s"].size) == 5, np.nan, 1.0)}
    with pytest.raises(ConfigError) as e:
        validate_log(bad)
    assert e.value.field == "series.p2_pa"
    with pytest.raises(ConfigError) as e:
        validate_log(rig_log, engine="turbo")
    assert e.value.field == "engine"
