"""The controller on the rig profile (docs/model/controller.md, §Least-squares motion estimator
and §Default gains): the Fig. 3 scenario's floors, and the estimator on other scenarios.

The Fig. 3 runs are the full 12 s on the rig with the fig3 valve errors; the PID baseline has
the gains of its own search (``progvalve.experiments.tune_pid``)."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from progvalve import RunConfig, ValveDeviation, simulate
from progvalve.arc import ARCSetup, ThetaBounds
from progvalve.boom import BoomParams
from progvalve.config import Adaptation
from progvalve.errors import ConfigError
from progvalve.experiments import fig3_config
from progvalve.trajectory import TrajectoryParams

Key = tuple[str, float]


@pytest.fixture(scope="module")
def rig_fig3() -> dict[Key, Any]:
    runs = {}
    for c in ("arc", "drc", "pid"):
        for m in (0.0, 25.0):
            modes = "standard" if c == "pid" else "auto"
            runs[(c, m)] = simulate(fig3_config(c, m, profile="rig", modes=modes))
    return runs


def _theta1_final(res: Any) -> float:
    return float(res.series["theta1_hat"][-1])


@pytest.mark.parametrize("payload_kg", [0.0, 25.0])
def test_arc_tracks_on_the_rig(rig_fig3: dict[Key, Any], payload_kg: float) -> None:
    arc = rig_fig3[("arc", payload_kg)]
    assert arc.status == "done"
    assert arc.metrics["e_final_rad"] <= 1.0e-3, arc.metrics["e_final_rad"]
    assert arc.metrics["e_max_rad"] <= 15.0e-3, arc.metrics["e_max_rad"]


@pytest.mark.parametrize("payload_kg", [0.0, 25.0])
def test_theta1_converges_to_the_rigs_true_value(
    rig_fig3: dict[Key, Any], payload_kg: float
) -> None:
    """θ̂1 ends within ±0.05 of J_c/J of the true machine (its J_c is 1.1 × the nominal)."""
    arc = rig_fig3[("arc", payload_kg)]
    b = BoomParams()
    true = b.j_c_kg_m2 / (1.1 * b.j_c_kg_m2 + payload_kg * b.l_e_m**2)
    assert abs(_theta1_final(arc) - true) <= 0.05, (_theta1_final(arc), true)


def test_theta1_is_not_at_a_bound_with_the_payload(rig_fig3: dict[Key, Any]) -> None:
    cfg = fig3_config("arc", 25.0, profile="rig")
    bounds = ThetaBounds.from_config(BoomParams(), cfg)
    th = rig_fig3[("arc", 25.0)].series["theta1_hat"]
    # not at a bound at the end, nor over the last 2 s
    assert np.all((th[-2000:] > bounds.lo[0] + 0.02) & (th[-2000:] < bounds.hi[0] - 0.02))


def test_arc_beats_drc_and_the_fair_pid(rig_fig3: dict[Key, Any]) -> None:
    arc0, arc25 = rig_fig3[("arc", 0.0)].metrics, rig_fig3[("arc", 25.0)].metrics
    drc25 = rig_fig3[("drc", 25.0)].metrics
    pid0, pid25 = rig_fig3[("pid", 0.0)].metrics, rig_fig3[("pid", 25.0)].metrics
    assert drc25["e_final_rad"] >= 3.0 * arc25["e_final_rad"]
    assert arc25["e_rms_rad"] <= pid25["e_rms_rad"] / 3.0, (arc25["e_rms_rad"], pid25["e_rms_rad"])
    assert arc0["e_rms_rad"] <= pid0["e_rms_rad"] / 1.5, (arc0["e_rms_rad"], pid0["e_rms_rad"])


def test_the_rigs_default_estimator_is_least_squares_and_the_ideals_the_papers() -> None:
    b = BoomParams()
    assert ARCSetup.from_config(b, fig3_config("arc", 0.0, profile="rig")).ls_on
    assert not ARCSetup.from_config(b, fig3_config("arc", 0.0, profile="ideal")).ls_on
    assert not ARCSetup.from_config(b, fig3_config("drc", 0.0, profile="rig")).ls_on
    explicit = fig3_config(
        "arc", 0.0, profile="ideal", adaptation=Adaptation(estimator="least_squares")
    )
    assert ARCSetup.from_config(b, explicit).ls_on


@pytest.mark.parametrize(
    ("payload_kg", "seed"),
    [(10.0, 3), (35.0, 4)],
)
def test_least_squares_finds_theta1_on_other_scenarios(payload_kg: float, seed: int) -> None:
    """Payloads, valve errors and a move other than Fig. 3's: θ̂1 still ends within ±0.05."""
    rng = np.random.default_rng(seed)
    valves = tuple(
        ValveDeviation(gain_error=float(g), deadband_shift_pct=float(s))
        for g, s in zip(rng.uniform(-0.15, 0.15, 5), rng.uniform(-4.0, 4.0, 5))
    )
    traj = TrajectoryParams(q_start_rad=-0.2, q_end_rad=0.35)
    cfg = RunConfig(
        controller="arc", payload_kg=payload_kg, profile="rig", valves=valves, trajectory=traj
    )
    res = simulate(cfg)
    b = BoomParams()
    true = b.j_c_kg_m2 / (1.1 * b.j_c_kg_m2 + payload_kg * b.l_e_m**2)
    assert res.status == "done"
    assert abs(_theta1_final(res) - true) <= 0.05, (_theta1_final(res), true)
    assert res.metrics["e_final_rad"] <= 2.0e-3


def test_the_gradient_law_is_kept_on_request_and_differs() -> None:
    """On the rig, the paper's law is what the least-squares estimator replaces: it ends far
    from the true θ1 where the estimator ends close (the reason for the rig's default)."""
    cfg = fig3_config("arc", 25.0, profile="rig", duration_s=6.0)
    grad = simulate(cfg.replace(adaptation=Adaptation(estimator="gradient")))
    ls = simulate(cfg)
    b = BoomParams()
    true = b.j_c_kg_m2 / (1.1 * b.j_c_kg_m2 + 25.0 * b.l_e_m**2)
    assert abs(_theta1_final(ls) - true) < abs(_theta1_final(grad) - true)
    assert abs(_theta1_final(ls) - true) <= 0.05


def test_estimator_settings_are_checked() -> None:
    with pytest.raises(ConfigError, match=r"adaptation\.estimator"):
        RunConfig(adaptation=Adaptation(estimator="kalman")).validate()  # type: ignore[arg-type]
    for name in ("ls_filter_hz", "ls_memory_s", "ls_friction_velocity_m_s"):
        with pytest.raises(ConfigError, match=rf"adaptation\.{name}"):
            changes: dict[str, Any] = {name: 0.0}
            RunConfig(adaptation=dataclasses.replace(Adaptation(), **changes)).validate()
    with pytest.raises(ConfigError, match=r"adaptation\.ls_p0"):
        RunConfig(adaptation=Adaptation(ls_p0=float("nan"))).validate()
    RunConfig(adaptation=Adaptation(ls_p0=0.0, ls_p_max=0.0)).validate()


def test_scaled_scales_the_least_squares_rates() -> None:
    a = Adaptation().scaled(3.0)
    assert a.ls_p0 == 3.0 * Adaptation().ls_p0
    assert a.ls_p_max == 3.0 * Adaptation().ls_p_max
    assert a.ls_memory_s == Adaptation().ls_memory_s


def test_zero_rates_leave_the_estimates_at_their_start() -> None:
    """ls_p0 = 0 is the least-squares form of Γ = 0: θ̂1 stays at θ̂1(0)."""
    cfg = fig3_config("arc", 25.0, profile="rig", duration_s=2.0)
    res = simulate(cfg.replace(adaptation=Adaptation().scaled(0.0)))
    assert np.all(res.series["theta1_hat"] == 1.0)
