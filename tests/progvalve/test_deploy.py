"""The deployable parameter set: the JSON document and its C header carry the same numbers."""

from __future__ import annotations

import dataclasses
import json
import math
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from progvalve.arc import ThetaBounds
from progvalve.boom import BoomParams
from progvalve.calibration import ValveEstimate, amplifier_settings, calibrated_map
from progvalve.config import (
    RIG_OBSERVER_HZ,
    RIG_PRESSURE_FILTER_HZ,
    Adaptation,
    Datasheet,
    Gains,
    RunConfig,
)
from progvalve.deploy import c_number, controller_document, controller_header
from progvalve.flowmap import load_default_flowmap
from progvalve.valves import RIG_HYSTERESIS_PCT, RIG_LAG_S


def _estimate(valve: int, g: float, s: float) -> ValveEstimate:
    return ValveEstimate(valve, True, g, s, 0.0, 0.0, 100, (0.0, 1.0), (0.0, 100.0))


@pytest.fixture(scope="module")
def doc() -> dict[str, object]:
    cat = load_default_flowmap()
    maps = [
        calibrated_map(cat, _estimate(1, 0.12, 3.1)),
        cat,
        cat,
        cat,
        calibrated_map(cat, _estimate(5, -0.07, -1.7)),
    ]
    amp = [amplifier_settings(m, i + 1, max_current_ma=750.0) for i, m in enumerate(maps)]
    return controller_document(
        catalogue=cat,
        catalogue_id="fm-1",
        catalogue_sha256="ab" * 32,
        valve_maps=maps,
        valve_sources=["calibrated", "catalogue", "catalogue", "catalogue", "calibrated"],
        amplifier=amp,
        gains=Gains(k1=13.7, k3=1.0 / 3.0).resolved("rig"),
        adaptation=Adaptation(),
        bounds=ThetaBounds.from_config(BoomParams(), RunConfig()),
        datasheet=Datasheet().resolved("rig"),
        provenance={"calibration_id": "cal-x */ int evil;", "created_at": "2026-01-01T00:00:00Z"},
        plant=PLANT,
    )


PLANT = {
    "beta_e_pa": 5.1e8,
    "beta_e_std_pa": 2.0e6,
    "air_fraction": 0.0054,
    "air_fraction_std": 1.0e-4,
    "leakage_m3_s_pa": 1.0e-13,
    "leakage_std_m3_s_pa": 0.0,
    "sensor_delay_s": 8.4e-4,
    "sensor_delay_std_s": 1.0e-5,
    "lag_s": 0.006,
    "hysteresis_pct": 2.0,
}


def test_document_holds_the_maps_and_a_unit_for_every_number(doc: dict[str, object]) -> None:
    d = json.loads(json.dumps(doc))  # JSON-ready
    cat = load_default_flowmap()
    assert d["valves"][1]["q_m3_s"] == cat.q_m3_s.tolist()
    v1 = d["valves"][0]
    # the calibrated valve 1 passes 12 % more than the catalogue at a shifted command
    fm = calibrated_map(cat, _estimate(1, 0.12, 3.1))
    assert v1["command_pct"] == fm.command_pct.tolist() != cat.command_pct.tolist()
    assert d["gains"]["k1"] == 13.7
    assert d["provenance"]["progvalve_version"]
    units = d["units"]
    # what the machine's controller runs with: the rig's defaults resolved, never null
    assert d["gains"]["observer_hz"] == RIG_OBSERVER_HZ > 0.0
    assert d["gains"]["pressure_filter_hz"] == RIG_PRESSURE_FILTER_HZ > 0.0
    assert d["datasheet"] == {"valve_lag_s": RIG_LAG_S, "valve_hysteresis_pct": RIG_HYSTERESIS_PCT}
    for key in ("gains", "adaptation", "datasheet"):
        for name, value in d[key].items():
            if isinstance(value, list):
                for i in range(len(value)):
                    assert f"{key}.{name}[{i}]" in units, (key, name, i)
            elif isinstance(value, float):
                assert f"{key}.{name}" in units, (key, name)
    for name in d["amplifier"][0]:
        assert name == "valve" or f"amplifier[].{name}" in units
    assert d["plant"] == PLANT
    for name in d["plant"]:
        assert f"plant.{name}" in units, name


def _arrays(header: str) -> dict[str, list[float]]:
    out = {}
    for m in re.finditer(r"static const double (\w+)(?:\[[^\]]*\])+ = \{(.*?)\};", header):
        out[m.group(1)] = [float(x) for x in re.findall(r"[-+0-9.eE]+", m.group(2))]
    return out


def test_header_numbers_equal_the_document(doc: dict[str, object]) -> None:
    h = controller_header(doc)
    arrays = _arrays(h)
    d = json.loads(json.dumps(doc))
    for v in d["valves"]:
        n = v["valve"]
        assert arrays[f"pv_v{n}_command_pct"] == v["command_pct"]
        assert arrays[f"pv_v{n}_dp_pa"] == v["dp_pa"]
        assert arrays[f"pv_v{n}_q_m3_s"] == [x for row in v["q_m3_s"] for x in row]
        assert f"#define PV_V{n}_N_CMD {len(v['command_pct'])}" in h
    assert arrays["pv_amp_threshold_ma"] == [a["threshold_ma"] for a in d["amplifier"]]
    assert arrays["pv_theta_lo"] == d["theta_bounds"]["lo"]
    assert arrays["pv_gamma"] == d["adaptation"]["gamma"]
    defines = dict(re.findall(r"#define (PV_GAIN_\w+) (\S+)", h))
    assert float(defines["PV_GAIN_K3"]) == 1.0 / 3.0
    assert float(defines["PV_GAIN_K1"]) == 13.7
    plant = dict(re.findall(r"#define PV_PLANT_(\w+) (\S+)", h))
    assert {k.lower(): float(v) for k, v in plant.items()} == d["plant"]
    assert "int evil" not in h.split("*/", 1)[1]  # the provenance comment cannot be closed early


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")
def test_header_compiles(doc: dict[str, object], tmp_path: Path) -> None:
    (tmp_path / "controller.h").write_text(controller_header(doc))
    src = tmp_path / "use.c"
    src.write_text(
        '#include "controller.h"\n'
        "double use(void) { return pv_v1_q_m3_s[PV_V1_N_DP - 1][PV_V1_N_CMD - 1]"
        " + PV_GAIN_K1 + pv_theta_hi[0] + pv_amp_max_pct[PV_N_VALVES - 1]"
        " + PV_PLANT_BETA_E_PA; }\n"
    )
    proc = subprocess.run(
        [
            "gcc",
            "-std=c99",
            "-Wall",
            "-Werror",
            "-Wno-unused-const-variable",
            "-fsyntax-only",
            str(src),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr


@pytest.mark.parametrize("v", [1.0, 0.1, 1.0 / 3.0, -2.5e-17, 6.895e6, 1e300, 5e-324])
def test_c_numbers_read_back_exactly(v: float) -> None:
    assert float(c_number(v)) == v


def test_a_standard_error_the_fit_could_not_bound_is_left_out_of_the_header(
    doc: dict[str, object],
) -> None:
    plant = {**PLANT, "air_fraction_std": math.inf, "leakage_std_m3_s_pa": None}
    h = controller_header({**doc, "plant": plant})
    defines = dict(re.findall(r"#define PV_PLANT_(\w+) (\S+)", h))
    assert "AIR_FRACTION_STD" not in defines and "LEAKAGE_STD_M3_S_PA" not in defines
    assert float(defines["AIR_FRACTION"]) == PLANT["air_fraction"]
    assert "/* PV_PLANT_AIR_FRACTION_STD: not determined by the logs */" in h
    assert "/* PV_PLANT_LEAKAGE_STD_M3_S_PA: not determined by the logs */" in h


def test_a_valve_plot_shows_a_standard_error_that_could_not_be_bounded(tmp_path: Path) -> None:
    from progvalve.plots import plot_valve_calibration

    cat = load_default_flowmap()
    est = {
        **dataclasses.asdict(_estimate(2, 0.05, 1.0)),
        "gain_error_std": None,  # as the service stores an infinite one
        "deadband_shift_std_pct": math.inf,
    }
    out = tmp_path / "valve2.png"
    plot_valve_calibration(cat, calibrated_map(cat, _estimate(2, 0.05, 1.0)), est, out)
    assert out.stat().st_size > 1000


def test_the_cli_writes_an_unbounded_standard_error_as_null_in_strict_json(
    doc: dict[str, object], tmp_path: Path
) -> None:
    from progvalve.cli._common import write_json

    plant = {**PLANT, "air_fraction_std": math.inf, "leakage_std_m3_s_pa": math.nan}
    path = write_json(tmp_path / "controller.json", {**doc, "plant": plant})

    def refuse(name: str) -> None:
        raise AssertionError(f"{name} is not JSON")

    back = json.loads(path.read_text(encoding="utf-8"), parse_constant=refuse)
    assert back["plant"]["air_fraction_std"] is None
    assert back["plant"]["leakage_std_m3_s_pa"] is None
    assert back["plant"]["air_fraction"] == PLANT["air_fraction"]
    assert controller_header(back) == controller_header({**doc, "plant": plant})
