"""The command line's help, exit codes and messages for people (quick: no long simulation).

``progvalve --help`` lists every command on one line; every command's ``--help`` has examples
and no markup; bad input exits 2 naming the file, line and column or the field, a failure 1;
progress bars appear only on a terminal and never with ``--quiet``."""

from __future__ import annotations

import json
import os
import pty
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from progvalve.cli import build_parser, main
from tests.conftest import REPO

COMMANDS = (
    "excitation",
    "practice",
    "calibrate",
    "validate",
    "tune",
    "export",
    "run",
    "experiment",
    "flowmap",
    "serve",
)
MARKUP = re.compile(r"`|:[a-z]+:|docs/|§|\.md\b")
"""Backquotes, colon roles (``:func:``), references to doc sections or pages."""


def _cli(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "progvalve.cli", *args],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=300,
        env=env,
    )


def _subparsers() -> dict[str, Any]:
    parser = build_parser()
    action = next(a for a in parser._actions if a.dest == "command")
    assert isinstance(action.choices, dict)
    return dict(action.choices)


def test_top_level_help_lists_one_line_per_command_without_markup() -> None:
    proc = _cli("--help")
    assert proc.returncode == 0, proc.stderr
    text = proc.stdout
    assert not MARKUP.search(text), MARKUP.search(text)
    for name in COMMANDS:
        lines = [ln for ln in text.splitlines() if re.match(rf"^\s+{name}\s{{2,}}\S", ln)]
        assert len(lines) == 1, (name, text)  # the name and its help on the same line
        assert len(lines[0]) <= 100
    assert "examples:" in text and "Exit codes: 0 done, 2 bad input" in text
    assert set(_subparsers()) == set(COMMANDS)


@pytest.mark.parametrize("name", COMMANDS)
def test_every_command_s_help_has_examples_and_no_markup(name: str) -> None:
    text = _subparsers()[name].format_help()
    assert not MARKUP.search(text), (name, MARKUP.search(text))
    assert "examples:" in text
    examples = text.split("examples:", 1)[1]
    assert re.search(rf"^\s+(\S+=\S+ )?progvalve {name}\b", examples, re.M), examples
    if name != "serve":
        assert "--url" in text or name == "experiment"
        assert "--quiet" in text


def test_help_of_a_command_through_the_real_process() -> None:
    proc = _cli("calibrate", "--help")
    assert proc.returncode == 0
    assert "progvalve calibrate rig.csv --max-current-ma 800 --out cal" in proc.stdout


# -- bad input: exit 2 with the file, line and column, or the field --------------------------


def _bad_log(tmp_path: Path) -> Path:
    from progvalve.excitation import excitation_plan
    from progvalve.measured_log import write_measured_log
    from progvalve.sim import simulate

    res = simulate(
        {"profile": "rig", "duration_s": 0.6, "log_every": 1},
        reference=excitation_plan(5.0).table,
    )
    path = tmp_path / "rig.csv"
    write_measured_log(res, path, units={"angle": "deg", "pressure": "psi"}, rate_hz=500.0)
    lines = path.read_text().splitlines()
    cells = lines[5].split(",")
    cells[2] = "NaN"  # p1_psi of the fifth sample, on line 6
    lines[5] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")
    return path


def test_a_bad_log_names_the_file_line_and_column(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = _bad_log(tmp_path)
    for argv in (
        ["calibrate", str(bad), "--out", str(tmp_path / "cal")],
        ["validate", str(bad), "--out", str(tmp_path / "val")],
    ):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.strip() == f"error: {bad}: line 6, column 'p1_psi': non-finite number 'NaN'"
    assert not (tmp_path / "cal" / "controller.json").exists()


def test_missing_files_and_bad_json_are_named(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["calibrate", str(tmp_path / "none.csv"), "--out", str(tmp_path / "c")]) == 2
    assert f"cannot read the log {tmp_path / 'none.csv'}" in capsys.readouterr().err
    ch = tmp_path / "map.json"
    ch.write_text('{"t_s": "Zeit",\n  "q_deg" "BoomAngle"}')
    assert main(["calibrate", str(_bad_log(tmp_path)), "--channels", str(ch), "--out", "x"]) == 2
    assert f"{ch}: line 2, column 11:" in capsys.readouterr().err
    ch.write_text('["t_s"]')
    assert main(["validate", str(tmp_path / "rig.csv"), "--channels", str(ch)]) == 2
    assert "must be a JSON object of names" in capsys.readouterr().err
    fm = tmp_path / "map.csv"
    fm.write_text("command_pct,dp_bar,q_lpm\n0,7,0\n50,7,abc\n")
    assert main(["practice", "--flowmap", str(fm), "--out", str(tmp_path / "p.csv")]) == 2
    err = capsys.readouterr().err
    assert f"{fm}: line 3" in err and "q_lpm" in err
    assert not (tmp_path / "p.csv").exists()


def test_bad_fields_are_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "scenario.json"
    cfg.write_text(json.dumps({"payload_kg": -3}))
    assert main(["tune", str(cfg), "--out", str(tmp_path / "t")]) == 2
    assert "payload_kg: must be within 0 … 45 kg" in capsys.readouterr().err
    cfg.write_text(json.dumps({"duration_s": 3}))
    assert (
        main(
            [
                "tune",
                str(cfg),
                "--energy",
                "0",
                "--tracking",
                "0",
                "--chatter",
                "0",
                "--out",
                str(tmp_path / "t"),
            ]
        )
        == 2
    )
    assert "weights: at least one weight must be > 0" in capsys.readouterr().err
    out = str(tmp_path / "p.csv")
    assert main(["practice", "--rate-hz", "300", "--out", out]) == 2
    assert "rate_hz: must divide the run's 1000 Hz" in capsys.readouterr().err
    assert main(["practice", "--command-unit", "ma", "--out", out]) == 2
    assert "max_current_ma: commands in mA need" in capsys.readouterr().err
    assert main(["practice", "--duration-s", "100", "--out", out]) == 2
    assert "duration_s: must be within 5 … 60 s" in capsys.readouterr().err
    valves = tmp_path / "valves.json"
    valves.write_text(json.dumps([{"gain_error": 0.1}] * 4 + [{"gain_error": "x"}]))
    assert main(["practice", "--valves", str(valves), "--out", out]) == 2
    assert "valves[4].gain_error" in capsys.readouterr().err
    assert main(["excitation", "--rate-hz", "5000", "--out", out]) == 2
    assert "--rate-hz must be within 1 … 1000" in capsys.readouterr().err
    assert main(["calibrate", "x.csv", "--lag-ms", "-1", "--out", str(tmp_path / "c")]) == 2
    assert "--lag-ms must be within 0 … 1000" in capsys.readouterr().err
    assert main(["validate", "x.csv", "--calibration", "c", "--flowmap", "m.csv"]) == 2
    assert "give --calibration or --flowmap, not both" in capsys.readouterr().err
    assert main(["validate", str(_bad_log(tmp_path)), "--calibration", str(tmp_path)]) == 2
    assert "not a calibration directory" in capsys.readouterr().err
    assert not Path(out).exists()


def test_argparse_refusals_exit_2() -> None:
    proc = _cli("validate", "x.csv", "--profile", "real")
    assert proc.returncode == 2 and "invalid choice: 'real'" in proc.stderr


def test_an_unreachable_service_fails_with_1(tmp_path: Path) -> None:
    env = {**os.environ, "PROGVALVE_URL": "http://127.0.0.1:9"}
    proc = _cli("excitation", "--out", str(tmp_path / "plan.csv"), env=env)
    assert proc.returncode == 1
    assert proc.stderr.startswith("error: cannot reach the service:"), proc.stderr
    assert not (tmp_path / "plan.csv").exists()


# -- progress and quiet ---------------------------------------------------------------------


def test_progress_shows_on_a_terminal_only_and_never_with_quiet(tmp_path: Path) -> None:
    args = ["practice", "--duration-s", "5", "--out", str(tmp_path / "p.csv")]
    piped = _cli(*args)
    assert piped.returncode == 0, piped.stderr
    assert "%|" not in piped.stderr and "\r" not in piped.stderr  # no bar into a pipe
    assert "wrote" in piped.stderr  # the summary for people
    quiet = _cli(*args, "--quiet")
    assert quiet.returncode == 0 and quiet.stderr == ""
    assert json.loads(quiet.stdout)["duration_s"] == 5.0
    # on a terminal the bar is drawn on stderr (tqdm's "…%|" and carriage returns)
    master, slave = pty.openpty()
    proc = subprocess.Popen(
        [sys.executable, "-m", "progvalve.cli", *args],
        stdout=subprocess.PIPE,
        stderr=slave,
        cwd=REPO,
    )
    os.close(slave)
    seen = b""
    while True:
        try:
            chunk = os.read(master, 4096)
        except OSError:  # the child closed the terminal
            break
        if not chunk:
            break
        seen += chunk
    assert proc.wait(timeout=300) == 0
    proc.stdout.close()  # type: ignore[union-attr]
    os.close(master)
    assert b"practice run on the simulated rig" in seen and b"%|" in seen, seen[-400:]
