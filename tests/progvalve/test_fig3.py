"""The paper's experiment (docs/model/simulation.md, §The Fig. 3 experiment) through the real CLI,
on the ideal profile, and its floors."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from progvalve import simulate
from progvalve.config import PIDGains
from progvalve.experiments import fig3_config

Key = tuple[str, float, str]


def test_outputs_written(fig3_dir: Path) -> None:
    for name in ("metrics.json", "fig3.png", "estimates.png"):
        p = fig3_dir / name
        assert p.exists() and p.stat().st_size > 1000, name
    assert (fig3_dir / "fig3.png").read_bytes()[:4] == b"\x89PNG"


def test_all_runs_done(fig3_metrics: dict[Key, dict[str, Any]]) -> None:
    assert len(fig3_metrics) == 8
    assert all(r["status"] == "done" for r in fig3_metrics.values())


def test_runs_are_on_the_ideal_profile(
    fig3_dir: Path, fig3_metrics: dict[Key, dict[str, Any]]
) -> None:
    assert {r["profile"] for r in fig3_metrics.values()} == {"ideal"}
    assert "profile: ideal" in (fig3_dir / "stderr.txt").read_text()


def test_arc_final_error_within_tolerance(fig3_metrics: dict[Key, dict[str, Any]]) -> None:
    for m in (0.0, 25.0):
        arc = fig3_metrics[("arc", m, "auto")]
        assert arc["e_final_rad"] <= 0.003, (m, arc["e_final_rad"])
        assert arc["e_max_rad"] <= 0.03, (m, arc["e_max_rad"])


def test_drc_keeps_steady_error_with_payload(fig3_metrics: dict[Key, dict[str, Any]]) -> None:
    arc = fig3_metrics[("arc", 25.0, "auto")]
    drc = fig3_metrics[("drc", 25.0, "auto")]
    assert drc["e_final_rad"] >= 3.0 * arc["e_final_rad"]


IDEAL_0KG_PID = PIDGains(kp_1_s=32.0, ki_1_s2=720.0, kd=0.1)
"""The PID gains the published claim was first checked against: tuned on the ideal profile
for the lowest e_rms at 0 kg only."""


def test_arc_against_the_pid_tuned_at_0_kg(fig3_metrics: dict[Key, dict[str, Any]]) -> None:
    """The published claim: more than an order of magnitude less tracking error than a PID
    tuned at 0 kg. With the unknown 25 kg payload its gravity feed-forward is wrong and ARC is
    more than 10x better; at 0 kg, in this noise-free simulation, the PID comes within a
    factor of about 5."""
    arc25 = fig3_metrics[("arc", 25.0, "auto")]
    arc0 = fig3_metrics[("arc", 0.0, "auto")]
    pid25, pid0 = (
        simulate(fig3_config("pid", m, profile="ideal", modes="standard", pid=IDEAL_0KG_PID))
        for m in (25.0, 0.0)
    )
    assert pid25.metrics["e_rms_rad"] >= 10.0 * arc25["e_rms_rad"]
    assert pid0.metrics["e_rms_rad"] >= 3.0 * arc0["e_rms_rad"]


def test_arc_against_the_fair_pid(fig3_metrics: dict[Key, dict[str, Any]]) -> None:
    """Against the baseline of the default gains, searched for the best worst case over 0 and
    25 kg on the rig (docs/tuning.md, §The PID baseline's gains), the order of magnitude holds
    at 0 kg only (9.7x): at 25 kg ARC's rms error is 2.8x smaller on this ideal plant."""
    arc25, pid25 = fig3_metrics[("arc", 25.0, "auto")], fig3_metrics[("pid", 25.0, "standard")]
    arc0, pid0 = fig3_metrics[("arc", 0.0, "auto")], fig3_metrics[("pid", 0.0, "standard")]
    assert pid25["e_rms_rad"] >= 2.5 * arc25["e_rms_rad"]
    assert pid0["e_rms_rad"] >= 9.0 * arc0["e_rms_rad"]


def test_regeneration_saves_energy(fig3_metrics: dict[Key, dict[str, Any]]) -> None:
    auto = fig3_metrics[("arc", 0.0, "auto")]
    std = fig3_metrics[("arc", 0.0, "standard")]
    assert auto["energy_j"] <= 0.60 * std["energy_j"]
    assert std["e_final_rad"] <= 0.003 and auto["e_final_rad"] <= 0.003


def test_payload_estimate_converges(fig3_metrics: dict[Key, dict[str, Any]]) -> None:
    arc = fig3_metrics[("arc", 25.0, "auto")]
    assert arc["theta_true"]["theta1"] < 0.5  # 25 kg is a large inertia change
