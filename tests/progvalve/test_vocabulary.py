"""The shared vocabulary: labels, presets, θ references, and the boom's joint range."""

from __future__ import annotations

import math

import pytest

from progvalve import ConfigError, RunConfig
from progvalve.boom import BoomParams
from progvalve.modes import Mode
from progvalve.sim import SERIES_NAMES
from progvalve.vocabulary import (
    MODE_TITLES,
    SERIES_QUANTITIES,
    describe_valves,
    fig3_valve_errors,
    presets,
    run_label,
    theta_reference,
)


def test_every_mode_and_series_has_its_word() -> None:
    assert set(MODE_TITLES) == set(Mode)
    assert set(SERIES_QUANTITIES) == set(SERIES_NAMES)


def test_presets_are_valid_configs() -> None:
    for p in presets():
        RunConfig.from_dict(p.config)


@pytest.mark.parametrize(
    ("valves", "text"),
    [
        ([{}] * 5, "exact valves"),
        (fig3_valve_errors(), "Fig. 3 valve errors"),
        (
            [{"gain_error": -0.2, "deadband_shift_pct": 3}] * 5,
            "valve gain errors up to 20 %, shifts up to 3 %",
        ),
        ([{"lag_s": 0.01}] * 5, "valve hysteresis/lag"),
    ],
)
def test_valves_are_described(valves: list[dict[str, float]], text: str) -> None:
    assert describe_valves(RunConfig.from_dict({"valves": valves}).valves) == text


def test_the_default_label_names_what_differs() -> None:
    cfg = RunConfig(controller="drc", payload_kg=25.0, modes="standard")
    assert run_label(cfg) == "DRC · 25 kg · default map · exact valves · standard modes"
    assert "calibrated" not in run_label(cfg, "vendor X")
    assert run_label(cfg, "vendor X", calibrated_maps=True).endswith("· calibrated maps")
    assert "vendor X" in run_label(cfg, "vendor X")
    assert "profile ideal" in run_label(RunConfig(profile="ideal"))


def test_theta_references_where_the_true_valves_define_them() -> None:
    ref = theta_reference(RunConfig(profile="ideal", flow_offset_lpm=(3.0, 0.0)))
    assert ref["true"]["theta3"] == pytest.approx(3.0e-3 / 60.0, rel=1e-15)
    assert ref["true"]["theta4"] == 0.0
    exact = RunConfig(profile="ideal", valves=tuple(RunConfig().valves))
    assert theta_reference(exact)["true"]["theta3"] == 0.0
    errs = RunConfig.from_dict({"profile": "ideal", "valves": fig3_valve_errors()})
    assert theta_reference(errs)["true"]["theta3"] is None


@pytest.mark.parametrize("field", ["q_start_rad", "q_end_rad"])
def test_trajectory_angles_stay_within_the_end_stops(field: str) -> None:
    b = BoomParams()
    with pytest.raises(ConfigError, match="joint range") as info:
        RunConfig.from_dict({"trajectory": {field: b.q_max_rad + 1e-9}})
    assert info.value.field == f"trajectory.{field}"
    with pytest.raises(ConfigError, match=r"-25\.9° … 41\.4°"):
        RunConfig.from_dict({"trajectory": {field: math.radians(-30.0)}})
