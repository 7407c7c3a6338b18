"""The command line as a user runs it (a real subprocess)."""

from __future__ import annotations

import csv
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from progvalve import simulate
from progvalve.cli import build_parser
from progvalve.experiments import (
    FIG3_DURATION_S,
    ROBUSTNESS_COLUMNS,
    ROBUSTNESS_LAGS_MS,
    ROBUSTNESS_PAYLOADS_KG,
    ROBUSTNESS_RATE_FACTORS,
    THETA1_TOLERANCE,
    fig3_config,
    robustness_config,
)
from tests.conftest import REPO


def _cli(*args: str, stdin: str | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "progvalve.cli", *args],
        capture_output=True,
        text=True,
        cwd=REPO,
        input=stdin,
        timeout=300,
    )


def test_run_prints_metrics_json_and_writes_series(tmp_path: Path) -> None:
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"controller": "drc", "payload_kg": 10, "duration_s": 1.5}))
    out = tmp_path / "series.csv"
    proc = _cli("run", str(cfg), "--series", str(out))
    assert proc.returncode == 0, proc.stderr
    metrics = json.loads(proc.stdout)
    assert metrics["status"] == "done"
    assert set(metrics) >= {"e_max_rad", "e_final_rad", "e_rms_rad", "energy_j", "pump_volume_m3"}
    assert "DRC 10 kg: done" in proc.stderr
    with out.open() as fh:
        rows = list(csv.reader(fh))
    assert rows[0][:3] == ["t_s", "q_rad", "qd_rad"]
    assert len(rows) == 1 + 1501
    assert float(rows[-1][0]) == 1.5


def test_run_refuses_bad_config_naming_the_field(tmp_path: Path) -> None:
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"valves": [{}, {}, {}, {"deadband_shift_pct": "x"}, {}]}))
    proc = _cli("run", str(cfg))
    assert proc.returncode == 2
    assert "valves[3].deadband_shift_pct" in proc.stderr
    assert proc.stdout == ""
    proc = _cli("run", str(tmp_path / "missing.json"))
    assert proc.returncode == 2 and "cannot read config" in proc.stderr


def test_flowmap_check_and_plot(tmp_path: Path) -> None:
    png = tmp_path / "curves.png"
    proc = _cli("flowmap", str(REPO / "data/flowmaps/generic-poppet-30lpm.csv"), "--plot", str(png))
    assert proc.returncode == 0, proc.stderr
    info = json.loads(proc.stdout)
    assert info["dp_bar"][0] == 3.5 and info["cracking_pct"][0] == 30.0
    assert abs(info["q_max_lpm"][2] - 30.0) < 1e-9
    assert png.read_bytes()[:4] == b"\x89PNG"
    bad = tmp_path / "bad.csv"
    bad.write_text("command_pct,dp_bar,q_lpm\n0,7,0\n50,7,abc\n")
    proc = _cli("flowmap", str(bad))
    assert proc.returncode == 2 and "line 3" in proc.stderr and "q_lpm" in proc.stderr


# -- experiments ------------------------------------------------------------------------------


def test_experiment_defaults_are_the_rig_and_the_whole_trajectory() -> None:
    for name in ("fig3", "robustness"):
        args = build_parser().parse_args(["experiment", name])
        assert args.profile == "rig" and args.duration_s is None and args.out is None
    assert FIG3_DURATION_S == 12.0
    assert robustness_config("arc", 0.0, 1.0, 0.0).duration_s == 12.0


def test_experiment_refuses_a_bad_duration(tmp_path: Path) -> None:
    proc = _cli("experiment", "robustness", "--out", str(tmp_path), "--duration-s", "-1")
    assert proc.returncode == 2 and "--duration-s" in proc.stderr
    assert not (tmp_path / "robustness.csv").exists()


@pytest.mark.slow
def test_experiment_fig3_runs_on_the_rig_by_default(tmp_path: Path) -> None:
    proc = _cli("experiment", "fig3", "--out", str(tmp_path), "--duration-s", "1", "--workers", "2")
    assert proc.returncode == 0, proc.stderr
    assert "profile: rig" in proc.stderr
    rows = json.loads((tmp_path / "metrics.json").read_text())
    assert len(rows) == 8 and {r["profile"] for r in rows} == {"rig"}
    for name in ("fig3.png", "estimates.png"):
        assert (tmp_path / name).read_bytes()[:4] == b"\x89PNG"
    drc = next(r for r in rows if r["controller"] == "drc" and r["payload_kg"] == 25.0)
    rig = simulate(fig3_config("drc", 25.0, profile="rig", duration_s=1.0)).metrics
    ideal = simulate(fig3_config("drc", 25.0, profile="ideal", duration_s=1.0)).metrics
    assert drc["e_rms_rad"] == rig["e_rms_rad"] != ideal["e_rms_rad"]


@pytest.mark.slow
def test_experiment_robustness_end_to_end(tmp_path: Path) -> None:
    duration = 2.0
    proc = _cli(
        "experiment",
        "robustness",
        "--out",
        str(tmp_path),
        "--duration-s",
        str(duration),
        "--workers",
        "2",
    )
    assert proc.returncode == 0, proc.stderr
    total = len(ROBUSTNESS_LAGS_MS) * len(ROBUSTNESS_RATE_FACTORS) * len(ROBUSTNESS_PAYLOADS_KG)
    assert total == 45
    progress = [int(d) for d in re.findall(rf"cells (\d+)/{total}\n", proc.stderr)]
    assert progress == list(range(1, total + 1))
    assert (tmp_path / "robustness.png").read_bytes()[:4] == b"\x89PNG"

    with (tmp_path / "robustness.csv").open() as fh:
        table = list(csv.reader(fh))
    assert tuple(table[0]) == ROBUSTNESS_COLUMNS
    rows = [dict(zip(table[0], line)) for line in table[1:]]
    cells = {(num(r, "lag_ms"), num(r, "rate_factor"), num(r, "payload_kg")): r for r in rows}
    assert len(rows) == total and set(cells) == {
        (lag, f, m)
        for lag in ROBUSTNESS_LAGS_MS
        for f in ROBUSTNESS_RATE_FACTORS
        for m in ROBUSTNESS_PAYLOADS_KG
    }

    drc_cols = ("drc_e_final_mrad", "drc_e_max_mrad", "drc_e_rms_mrad")
    for lag in ROBUSTNESS_LAGS_MS:
        for m in ROBUSTNESS_PAYLOADS_KG:
            same = [cells[(lag, f, m)] for f in ROBUSTNESS_RATE_FACTORS]
            # DRC does not adapt: one run per (lag, payload), the same in every factor's cell
            assert len({tuple(r[c] for c in drc_cols) for r in same}) == 1
            # the rate factor reaches ARC
            arc = {(r["arc_e_rms_mrad"], r["theta1_hat_final"]) for r in same}
            assert len(arc) == len(ROBUSTNESS_RATE_FACTORS)
    for m in ROBUSTNESS_PAYLOADS_KG:  # the lag reaches the valves
        drc_rms = {cells[(lag, 1.0, m)]["drc_e_rms_mrad"] for lag in ROBUSTNESS_LAGS_MS}
        assert len(drc_rms) == len(ROBUSTNESS_LAGS_MS)
    for r in rows:
        assert r["status"] == "done"
        th, true = num(r, "theta1_hat_final"), num(r, "theta1_true")
        assert num(r, "theta1_error") == pytest.approx(th - true, abs=1e-8)
        ratio = num(r, "arc_e_final_mrad") / num(r, "drc_e_final_mrad")
        assert num(r, "e_final_ratio") == pytest.approx(ratio, rel=1e-7)
        assert r["theta1_at_bound"] in ("true", "false")
    trues = [num(cells[(0.0, 1.0, m)], "theta1_true") for m in ROBUSTNESS_PAYLOADS_KG]
    assert trues == sorted(trues, reverse=True)  # more payload, more inertia, lower θ1

    # one cell against the run itself
    cell = cells[(10.0, 3.0, 25.0)]
    res = simulate(robustness_config("arc", 10.0, 3.0, 25.0, duration_s=duration))
    assert num(cell, "arc_e_final_mrad") == pytest.approx(1e3 * res.metrics["e_final_rad"], 1e-8)
    assert num(cell, "arc_e_rms_mrad") == pytest.approx(1e3 * res.metrics["e_rms_rad"], 1e-8)
    assert num(cell, "theta1_hat_final") == pytest.approx(float(res.series["theta1_hat"][-1]), 1e-8)
    assert num(cell, "theta1_true") == pytest.approx(res.metrics["theta_true"]["theta1"], 1e-8)

    # the summary on stderr is the one of the table
    not_worse = sum(num(r, "arc_e_final_mrad") <= num(r, "drc_e_final_mrad") for r in rows)
    converged = sum(abs(num(r, "theta1_error")) <= THETA1_TOLERANCE for r in rows)
    assert f"ARC e_final <= DRC e_final in {not_worse / total:.1%}" in proc.stderr
    assert f"<= {THETA1_TOLERANCE:g} in {converged / total:.1%}" in proc.stderr


def num(row: dict[str, str], column: str) -> float:
    return float(row[column])
