"""The command line as a user runs it (a real subprocess)."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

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
