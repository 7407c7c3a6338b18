"""Every script in ``examples/`` runs, exits 0 and produces what its docstring says.

Each script runs as a subprocess, the way a reader would run it, with
``PROGVALVE_EXAMPLE_QUICK=1`` (short runs, small batches) and ``--out`` in a temporary
directory. The REST example talks to a real ``progvalve serve`` started with
``tests/server/serverproc.py``. A script added to ``examples/`` without a check here fails
:func:`test_every_example_is_checked`.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from progvalve.experiments import FIG3_GAIN_ERRORS, FIG3_SHIFTS_PCT
from tests.conftest import REPO
from tests.server.serverproc import ServerProcess, running_server, server_env

EXAMPLES = REPO / "examples"
NUMBER = r"[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?"


def run_example(name: str, *args: str, timeout_s: float = 600.0) -> str:
    """Run ``examples/<name>`` quick; assert exit 0 and return its stdout."""
    env = {**os.environ, "PROGVALVE_EXAMPLE_QUICK": "1", "MPLBACKEND": "Agg"}
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])
    proc = subprocess.run(
        [sys.executable, str(EXAMPLES / name), *args],
        capture_output=True,
        text=True,
        cwd=REPO,
        env=env,
        timeout=timeout_s,
    )
    assert proc.returncode == 0, f"{name} exited {proc.returncode}:\n{proc.stderr}"
    return proc.stdout


def value(stdout: str, label: str) -> float:
    """The first number after ``label:`` in the output."""
    m = re.search(rf"{re.escape(label)}:?\s*({NUMBER})", stdout)
    assert m, f"no '{label}' in:\n{stdout}"
    return float(m.group(1))


def valve_estimate(stdout: str, valve: int) -> tuple[float, float]:
    """(gain error, deadband shift %) that the calibration example printed for ``valve``."""
    m = re.search(
        rf"^valve {valve}: gain_error ({NUMBER}) .*deadband_shift_pct ({NUMBER})", stdout, re.M
    )
    assert m, f"no estimate of valve {valve} in:\n{stdout}"
    return float(m.group(1)), float(m.group(2))


def assert_png(path: Path) -> None:
    assert path.is_file(), f"{path} not written"
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert path.stat().st_size > 5_000  # a drawn figure, not an empty canvas


def check_simulate_and_plot(tmp_path: Path) -> None:
    out = run_example("simulate_and_plot.py", "--out", str(tmp_path))
    assert "status: done" in out
    assert 0.0 < value(out, "e_max_rad") < 0.03
    assert value(out, "energy_j") > 0.0
    # θ̂1 moved from its nominal 1 towards the payload's 0.413
    assert value(out, "theta1_hat final") < 0.7
    assert_png(tmp_path / "simulate_and_plot.png")


def check_arc_vs_drc(tmp_path: Path) -> None:
    out = run_example("arc_vs_drc.py", "--out", str(tmp_path))
    arc = value(out, "arc: e_final_rad")
    drc = value(out, "drc: e_final_rad")
    assert 0.0 < arc < drc
    assert value(out, "DRC / ARC final error") == pytest.approx(drc / arc, rel=0.01)
    assert_png(tmp_path / "arc_vs_drc.png")


def check_monte_carlo_valves(tmp_path: Path) -> None:
    out = run_example("monte_carlo_valves.py", "--runs", "4", "--out", str(tmp_path))
    assert "runs: 4, done: 4, failed: 0" in out
    median = value(out, "e_rms_rad median")
    assert 0.0 < median <= value(out, "e_rms_rad max") < 0.03
    assert_png(tmp_path / "monte_carlo_valves.png")


def check_calibrate_from_log(tmp_path: Path) -> None:
    out = run_example("calibrate_from_log.py", "--out", str(tmp_path))
    truth = zip(FIG3_GAIN_ERRORS, FIG3_SHIFTS_PCT, strict=True)
    for valve, (gain, shift) in enumerate(truth, start=1):
        g, d = valve_estimate(out, valve)
        assert abs(g - gain) < 0.03 and abs(d - shift) < 1.0
        calibrated = (tmp_path / f"valve{valve}_calibrated.csv").read_text()
        assert "command_pct,dp_bar,q_lpm" in calibrated
    assert (tmp_path / "amplifier.csv").read_text().startswith("valve,")
    m = re.search(rf"catalogue map ({NUMBER}), calibrated maps ({NUMBER})", out)
    assert m and float(m.group(2)) < 0.5 * float(m.group(1))


def check_rest_batch(tmp_path: Path, server: ServerProcess) -> None:
    out = run_example("rest_batch.py", "--url", server.url)
    assert "4 runs queued" in out
    rows = re.findall(rf"^(arc|drc)\s+(0|25)\s+done\s+({NUMBER})\s+({NUMBER})$", out, re.M)
    assert len(rows) == 4, out
    final = {(c, p): float(e) for c, p, e, _ in rows}
    assert final["drc", "25"] > final["arc", "25"]
    assert value(out, "DRC / ARC final error at 25 kg") > 1.0


CHECKS: dict[str, Callable[..., None]] = {
    "simulate_and_plot.py": check_simulate_and_plot,
    "arc_vs_drc.py": check_arc_vs_drc,
    "monte_carlo_valves.py": check_monte_carlo_valves,
    "calibrate_from_log.py": check_calibrate_from_log,
}


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    data = tmp_path_factory.mktemp("examples-store")
    env = server_env(PROGVALVE_WORKERS="2")
    with running_server(data, data / "server.log", env=env) as srv:
        yield srv


def test_every_example_is_checked() -> None:
    scripts = sorted(p.name for p in EXAMPLES.glob("*.py"))
    assert scripts, "no examples found"
    assert set(scripts) == {*CHECKS, "rest_batch.py"}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(CHECKS))
def test_example(name: str, tmp_path: Path) -> None:
    CHECKS[name](tmp_path)


@pytest.mark.slow
def test_rest_example_against_a_real_server(tmp_path: Path, server: ServerProcess) -> None:
    check_rest_batch(tmp_path, server)


@pytest.mark.slow
def test_calibration_example_reads_a_logged_run(tmp_path: Path) -> None:
    """``--log``: a run's series written by ``progvalve run --series`` calibrates valve 3."""
    config = tmp_path / "run.json"
    valves = [
        {"gain_error": g, "deadband_shift_pct": d}
        for g, d in zip(FIG3_GAIN_ERRORS, FIG3_SHIFTS_PCT, strict=True)
    ]
    trajectory = {"q_start_rad": -0.4, "q_end_rad": 0.65, "v_max_rad_s": 0.4}
    # the run-based calibration reads exact sensors: the ideal profile, as the example says
    run = {
        "controller": "drc",
        "payload_kg": 25,
        "duration_s": 7,
        "trajectory": trajectory,
        "profile": "ideal",
    }
    config.write_text(json.dumps({**run, "valves": valves}))
    log = tmp_path / "log.csv"
    proc = subprocess.run(
        [sys.executable, "-m", "progvalve.cli", "run", str(config), "--series", str(log)],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    out = run_example("calibrate_from_log.py", "--log", str(log), "--out", str(tmp_path))
    assert "(true" not in out  # a log carries no truth to compare with
    g, d = valve_estimate(out, 3)
    assert abs(g - FIG3_GAIN_ERRORS[2]) < 0.03 and abs(d - FIG3_SHIFTS_PCT[2]) < 1.0
    assert (tmp_path / "valve3_calibrated.csv").is_file()
    assert "DRC 0 kg" not in out  # the simulated comparison needs the simulated truth
