"""Every command of the workflow on files the tests make (a catalogue map of a vendor, a
rig log in psi, degrees and mA), against the library functions the commands are built on:
the files written are the library's results, and the calibration finds the true valves."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from progvalve.calibration import (
    amplifier_settings_csv,
    calibrate_logs,
    calibrated_set,
    estimate_dict,
)
from progvalve.cli import main
from progvalve.config import RunConfig
from progvalve.deploy import controller_header, document_maps, parameter_set
from progvalve.excitation import excitation_plan, practice_log
from progvalve.flowmap import FlowMap, load_default_flowmap, parse_flowmap_csv
from progvalve.jsonsafe import finite
from progvalve.measured_log import read_measured_log
from progvalve.tuning import CostWeights, tune
from progvalve.validation import ReplayPlant, validate_log

pytestmark = pytest.mark.slow  # 40 s rig logs and their calibration

UNITS = ["--angle-unit", "deg", "--pressure-unit", "psi", "--command-unit", "ma"]


def cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    d = tmp_path_factory.mktemp("cli-work")
    base = load_default_flowmap()
    vendor = FlowMap(
        name="vendor",
        command_pct=base.command_pct,
        dp_pa=base.dp_pa,
        q_m3_s=base.q_m3_s * 1.08,
        comments=("vendor X, 32 L/min cartridge, made by the tests",),
    )
    (d / "vendor.csv").write_text(vendor.to_csv())
    yield d


def _vendor(work: Path) -> FlowMap:
    return parse_flowmap_csv((work / "vendor.csv").read_bytes(), name="vendor")


@pytest.fixture(scope="module")
def logs(work: Path) -> dict[str, Any]:
    """The practice logs of machine 2 (noise 1, and noise 7 for validation), made by the
    command line, and the library's practice log of the same options."""
    for seed, name in ((1, "rig.csv"), (7, "fresh.csv")):
        code = main(
            [
                "practice",
                "--quiet",
                "--flowmap",
                str(work / "vendor.csv"),
                *UNITS,
                "--max-current-ma",
                "800",
                "--valve-seed",
                "2",
                "--seed",
                str(seed),
                "--out",
                str(work / name),
            ]
        )
        assert code == 0
    lib = practice_log(
        valve_seed=2,
        seed=1,
        flowmap=_vendor(work),
        units={"angle": "deg", "pressure": "psi", "command": "ma"},
        max_current_ma=800.0,
    )
    return {"library": lib}


def test_practice_writes_the_library_s_log_and_its_truth(work: Path, logs: dict[str, Any]) -> None:
    lib = logs["library"]
    text = (work / "rig.csv").read_text()
    assert text == lib.text
    header = next(ln for ln in text.splitlines() if not ln.startswith("#"))
    assert header == "t_s,q_deg,p1_psi,p2_psi,ps_psi,u1_ma,u2_ma,u3_ma,u4_ma,u5_ma"
    truth = json.loads((work / "rig.truth.json").read_text())
    assert truth == {"measurement_id": None, **lib.truth()}
    assert truth["valve_seed"] == 2 and truth["units"]["pressure"] == "psi"
    fresh = json.loads((work / "fresh.truth.json").read_text())
    assert fresh["valves"] == truth["valves"] and fresh["seed"] == 7  # the same machine
    assert (work / "fresh.csv").read_text() != text


@pytest.fixture(scope="module")
def calibrated(work: Path, logs: dict[str, Any]) -> Path:
    out = work / "cal"
    code = main(
        [
            "calibrate",
            "--quiet",
            str(work / "rig.csv"),
            "--max-current-ma",
            "800",
            "--flowmap",
            str(work / "vendor.csv"),
            "--out",
            str(out),
        ]
    )
    assert code == 0
    return out


def test_calibrate_writes_the_library_s_calibration(
    work: Path, logs: dict[str, Any], calibrated: Path
) -> None:
    vendor = _vendor(work)
    log = read_measured_log(work / "rig.csv", max_current_ma=800.0)
    fit = calibrate_logs([log], vendor, lag_s=0.006, hysteresis_pct=2.0)
    rec = json.loads((calibrated / "calibration.json").read_text())
    assert rec["valves"] == finite([estimate_dict(e) for e in fit.result.valves])
    assert json.loads((calibrated / "plant.json").read_text()) == fit.plant_parameters()
    cs = calibrated_set(fit.result, vendor, max_current_ma=800.0)
    assert (calibrated / "amplifier.csv").read_text() == amplifier_settings_csv(cs.amplifier)
    for i, fm in enumerate(cs.maps, start=1):
        written = (calibrated / f"valve{i}_calibrated.csv").read_text().splitlines()
        assert written[0].startswith("#  Provenance: calibration from log rig.csv; catalogue")
        assert written[1:] == fm.to_csv().splitlines()  # type: ignore[union-attr]
    # the parameter set is the library's, of the maps as written
    stored = [
        parse_flowmap_csv(
            (calibrated / f"valve{i}_calibrated.csv").read_bytes(),
            name=f"vendor calibrated valve {i}",
        )
        for i in range(1, 6)
    ]
    doc = json.loads((calibrated / "controller.json").read_text())
    expect = parameter_set(
        catalogue=vendor,
        catalogue_id=None,
        catalogue_sha256=rec["catalogue"]["sha256"],
        valve_maps=stored,
        valve_sources=["calibrated"] * 5,
        amplifier=cs.amplifier,
        provenance=doc["provenance"],
        plant=fit.plant_parameters(),
    )
    assert doc == json.loads(json.dumps(expect))
    assert (calibrated / "controller.h").read_text() == controller_header(expect)
    # the valves found are the machine's
    truth = logs["library"].valves
    for v in rec["valves"]:
        assert v["identified"], v["reason"]
        t = truth[v["valve"] - 1]
        if v["valve"] != 4:  # the least excited valve on this boom (docs/calibration.md)
            assert abs(v["gain_error"] - t.gain_error) <= 0.03, v
            assert abs(v["deadband_shift_pct"] - t.deadband_shift_pct) <= 1.0, v
    # the report: estimates with their uncertainties, which log identified which valve
    report = (calibrated / "report.txt").read_text()
    for v in rec["valves"]:
        assert f"{100 * v['gain_error']:+.2f} ± {100 * v['gain_error_std']:.2f}" in report
    assert "Every valve was identified." in report and "rig.csv" in report
    assert "sensor delay" in report and "optimistic" in report
    for i in range(1, 6):
        assert (calibrated / f"valve{i}.png").read_bytes()[:4] == b"\x89PNG"
    assert (calibrated / "catalogue.csv").read_bytes() == (work / "vendor.csv").read_bytes()


def test_a_valve_no_log_opened_is_reported_with_its_reason(
    work: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A log in which valve 3 never opens (commands cut to 0): reported as not identified,
    why, and it keeps its catalogue map."""
    lines = (work / "rig.csv").read_text().splitlines()
    head = next(i for i, ln in enumerate(lines) if not ln.startswith("#"))
    out = []
    for k, ln in enumerate(lines):
        if k > head:
            cells = ln.split(",")
            cells[7] = "0.0000"  # u3_ma
            ln = ",".join(cells)
        out.append(ln)
    path = work / "no-valve-3.csv"
    path.write_text("\n".join(out) + "\n")
    code, stdout, _ = cli(
        capsys,
        "calibrate",
        "-q",
        str(path),
        "--max-current-ma",
        "800",
        "--flowmap",
        str(work / "vendor.csv"),
        "--out",
        str(work / "cal3"),
    )
    assert code == 0
    assert json.loads(stdout)["identified"] == [1, 2, 4, 5]
    report = (work / "cal3" / "report.txt").read_text()
    assert (
        "valve 3: valve 3 was open in only 0 samples (need 200); it keeps its catalogue" in report
    )
    assert not (work / "cal3" / "valve3_calibrated.csv").exists()
    doc = json.loads((work / "cal3" / "controller.json").read_text())
    assert [v["source"] for v in doc["valves"]] == ["calibrated"] * 2 + ["catalogue"] + [
        "calibrated"
    ] * 2


def test_validate_prints_the_library_s_fits_and_plots_them(
    work: Path, calibrated: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = work / "val"
    code, stdout, err = cli(
        capsys,
        "validate",
        str(work / "fresh.csv"),
        "--max-current-ma",
        "800",
        "--calibration",
        str(calibrated),
        "--out",
        str(out),
    )
    assert code == 0, err
    got = json.loads(stdout)
    doc = json.loads((calibrated / "controller.json").read_text())
    series = read_measured_log(work / "fresh.csv", max_current_ma=800.0).series
    lib = validate_log(series, document_maps(doc), plant=ReplayPlant.from_parameters(doc["plant"]))
    assert got["fit_p1_pct"] == lib.fit_p1_pct and got["fit_p2_pct"] == lib.fit_p2_pct
    assert got["rmse_p1_pa"] == lib.rmse_p1_pa and got["plant"]["source"] == "calibration"
    assert got["fit_p1_pct"] >= 70.0 and got["fit_p2_pct"] >= 70.0, (
        got
    )  # the chambers rest shut in the dwells, where an open-loop replay keeps its offset
    assert "100·(1 − ‖y − ŷ‖/‖y − ȳ‖)" in err and "worse than the mean" in err
    assert json.loads((out / "validation.json").read_text()) == got
    assert (out / "validation.png").read_bytes()[:4] == b"\x89PNG"
    rows = (out / "validation.csv").read_text().splitlines()
    assert rows[0].startswith("t_s,p1_meas_pa,p1_pred_pa,p2_meas_pa,p2_pred_pa")
    assert len(rows) == 1 + lib.t_s.size
    assert np.allclose([float(r.split(",")[2]) for r in rows[1:]], lib.p1_predicted_pa, rtol=0)
    # the catalogue map and the nominal plant predict the same log worse
    code, stdout, _ = cli(
        capsys,
        "validate",
        "-q",
        str(work / "fresh.csv"),
        "--max-current-ma",
        "800",
        "--flowmap",
        str(work / "vendor.csv"),
        "--out",
        str(work / "v0"),
    )
    cat = json.loads(stdout)
    assert code == 0 and cat["plant"]["source"] == "nominal"
    assert cat["fit_p1_pct"] < got["fit_p1_pct"] - 10.0


@pytest.fixture(scope="module")
def tuned(work: Path) -> Path:
    (work / "scenario.json").write_text(json.dumps({"payload_kg": 10, "duration_s": 2.5}))
    out = work / "tuned"
    code = main(
        [
            "tune",
            "-q",
            str(work / "scenario.json"),
            "--max-evals",
            "4",
            "--energy",
            "0.1",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    return out


def test_tune_writes_the_library_s_best_gains(work: Path, tuned: Path) -> None:
    cfg = RunConfig.from_dict({"payload_kg": 10, "duration_s": 2.5})
    res = tune(cfg, weights=CostWeights(energy=0.1), max_evals=4)
    assert json.loads((tuned / "gains.json").read_text()) == json.loads(
        json.dumps({"gains": res.to_dict()["gains"], "adaptation": res.to_dict()["adaptation"]})
    )
    result = json.loads((tuned / "tuning.json").read_text())
    assert result["cost"] == res.cost and result["history"] == [h["cost"] for h in res.history]
    doc = json.loads((tuned / "controller.json").read_text())
    assert doc["gains"] == result["gains"]
    assert (tuned / "cost.png").read_bytes()[:4] == b"\x89PNG"


def test_export_combines_the_calibration_and_the_tuning(
    work: Path, calibrated: Path, tuned: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, _, _ = cli(
        capsys,
        "export",
        "--calibration",
        str(calibrated),
        "--tuning",
        str(tuned),
        "--out",
        str(work / "deploy"),
    )
    assert code == 0
    doc = json.loads((work / "deploy" / "controller.json").read_text())
    cal = json.loads((calibrated / "controller.json").read_text())
    tun = json.loads((tuned / "controller.json").read_text())
    assert doc["valves"] == cal["valves"] and doc["amplifier"] == cal["amplifier"]
    assert doc["plant"] == cal["plant"]
    assert doc["gains"] == tun["gains"] and doc["adaptation"] == tun["adaptation"]
    assert doc["provenance"]["source"] == "calibration and tuning"
    h = (work / "deploy" / "controller.h").read_text()
    assert h == controller_header(doc)
    assert f"#define PV_GAIN_K1 {tun['gains']['k1']!r}" in h
    # the catalogue alone with the default gains, JSON only
    code, _, _ = cli(
        capsys,
        "export",
        "-q",
        "--flowmap",
        str(work / "vendor.csv"),
        "--format",
        "json",
        "--out",
        str(work / "plain"),
    )
    plain = json.loads((work / "plain" / "controller.json").read_text())
    assert code == 0 and not (work / "plain" / "controller.h").exists()
    assert plain["gains"] == json.loads(json.dumps(cal["gains"]))  # the defaults
    assert [v["source"] for v in plain["valves"]] == ["catalogue"] * 5
    assert plain["plant"] is None


def test_excitation_writes_the_library_s_plan(
    work: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = work / "plan.csv"
    code, _, _ = cli(
        capsys,
        "excitation",
        "--duration-s",
        "30",
        "--rate-hz",
        "50",
        "--angle-unit",
        "mm",
        "--time-unit",
        "ms",
        "--out",
        str(out),
    )
    assert code == 0
    plan = excitation_plan(30.0, dt_s=0.02)
    assert out.read_text() == plan.to_csv(time="ms", angle="mm")
    assert out.read_text().splitlines()[0] == "t_ms,x_d_mm,xd_dot_mm_s,mode"
    assert len(out.read_text().splitlines()) == 1 + 1501


def test_run_and_flowmap(work: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from progvalve.sim import simulate

    cfg = {"controller": "drc", "payload_kg": 10, "duration_s": 1.5}
    (work / "run.json").write_text(json.dumps(cfg))
    code, stdout, _ = cli(
        capsys,
        "run",
        str(work / "run.json"),
        "--flowmap",
        str(work / "vendor.csv"),
        "--series",
        str(work / "run.csv"),
    )
    assert code == 0
    lib = simulate(cfg, flowmap=_vendor(work))
    assert json.loads(stdout) == json.loads(
        json.dumps({"status": "done", "error": None, **lib.metrics})
    )
    code, stdout, _ = cli(capsys, "flowmap", str(work / "vendor.csv"))
    info = json.loads(stdout)
    assert code == 0 and abs(info["q_max_lpm"][2] - 1.08 * 30.0) < 1e-9
