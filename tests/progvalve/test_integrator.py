"""The plant's integrators: ROS2's one-sample local error, its stability where RK4's single
step is not stable, and the settings (docs/model/simulation.md, §Sampling and integration)."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest

from progvalve import ConfigError, RunConfig
from progvalve.experiments import fig3_config
from progvalve.modes import HSRE
from progvalve.plant import AUX, PLANT_STATE, plant_derivative
from progvalve.steperror import PlantSamples, local_errors, sample_states, step_sample
from progvalve.valves import N_VALVES

P = PLANT_STATE

LIMITS = {
    # state: (largest, 99th percentile) of the default rig step's one-sample error
    # (docs/model/simulation.md, §Accuracy of the plant step)
    "q_rad": (1e-6, 2e-7),
    "p1_pa": (1e4, 2e3),
    "p2_pa": (1e4, 2e3),
    "ps_pa": (1e4, 2e3),
    "u1_eff_pct": (0.5, 0.05),
}
"""The stated limits, in rad, Pa and % (the openings: the largest over the five valves)."""


def over_limits(err: np.ndarray) -> list[str]:
    """Which of :data:`LIMITS` the (n, n_x) one-sample errors ``err`` break."""
    out = []
    for name, (most, p99) in LIMITS.items():
        c = getattr(P, name)
        e = err[:, c : c + N_VALVES] if name == "u1_eff_pct" else err[:, c]
        if e.max() > most:
            out.append(f"{name} max")
        if np.percentile(e, 99) > p99:
            out.append(f"{name} p99")
    return out


@functools.cache
def rig_states() -> PlantSamples:
    """States of the first 4 s of the fig3 ARC 25 kg rig run (a hold, the first move up in
    HSRE, the move down), every 10th sample."""
    return sample_states(fig3_config("arc", 25.0, duration_s=4.0), every=10)


def jacobian(smp: PlantSamples, i: int) -> np.ndarray:
    """∂f/∂x of the plant at sample state ``i`` by central differences."""
    x = smp.x[i]
    n = x.shape[0]
    jac = np.zeros((n, n))
    fp, fm = np.zeros(n), np.zeros(n)
    for c in range(n):
        d = 1e-6 * abs(x[c]) + (1.0 if P.p1_pa <= c <= P.ps_pa else 1e-7)
        xp, xm = x.copy(), x.copy()
        xp[c] += d
        xm[c] -= d
        for xx, ff in ((xp, fp), (xm, fm)):
            plant_derivative(
                smp.plant,
                smp.holds[i],
                smp.t_s[i],
                xx,
                ff,
                np.zeros(N_VALVES),
                np.zeros(len(AUX)),
                False,
            )
        jac[:, c] = (fp - fm) / (2.0 * d)
    return jac


def test_rig_default_is_ros2_one_step_and_ideal_keeps_rk4() -> None:
    assert RunConfig().plant_steps() == ("ros2", 1)
    assert RunConfig(profile="ideal").plant_steps() == ("rk4", 4)
    assert RunConfig(plant_integrator="rk4").plant_steps() == ("rk4", 4)
    assert RunConfig(profile="ideal", plant_integrator="ros2", plant_substeps=3).plant_steps() == (
        "ros2",
        3,
    )
    assert RunConfig().cost(1)[1] == RunConfig().n_samples


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"plant_integrator": "euler"}, "plant_integrator"),
        ({"plant_integrator": 4}, "plant_integrator"),
        ({"plant_substeps": 0}, "plant_substeps"),
        ({"plant_substeps": 1001}, "plant_substeps"),
        ({"plant_substeps": 2.5}, "plant_substeps"),
        ({"plant_substeps": True}, "plant_substeps"),
    ],
)
def test_bad_integrator_settings_name_the_field(changes: dict[str, object], field: str) -> None:
    with pytest.raises(ConfigError, match=field) as exc:
        RunConfig.from_dict(changes)
    assert exc.value.field == field
    with pytest.raises(ConfigError, match=field):
        dataclasses.replace(RunConfig(), **changes).validate()  # type: ignore[arg-type]


def test_ros2_local_error_within_the_stated_limit_and_euler_is_not() -> None:
    smp = rig_states()
    assert HSRE in set(smp.mode.tolist()) and len(smp.t_s) == 400
    err, err_totals = local_errors(smp, "ros2", 1)
    assert over_limits(err) == []
    # the sample's energy: one step's trapezoid against 256 steps' (a sample spends ~0.2 J)
    assert err_totals[:, 1].max() < 0.1
    # one explicit Euler step of the same samples breaks the limits: the check can fail
    euler = np.zeros_like(err)
    dx = np.zeros(smp.x.shape[1])
    for i in range(len(smp.t_s)):
        x_ref, _ = step_sample(smp.plant, smp.holds[i], smp.t_s[i], smp.x[i], smp.dt_s, "rk4", 256)
        plant_derivative(
            smp.plant,
            smp.holds[i],
            smp.t_s[i],
            smp.x[i],
            dx,
            np.zeros(N_VALVES),
            np.zeros(len(AUX)),
            False,
        )
        euler[i] = np.abs(smp.x[i] + smp.dt_s * dx - x_ref)
    broken = over_limits(euler)
    assert {"q_rad max", "q_rad p99", "p2_pa p99", "u1_eff_pct max"} <= set(broken), broken


def test_ros2_stays_on_the_solution_where_one_rk4_step_per_sample_does_not() -> None:
    """A regenerative extension (HSRE) through the open cross-port valve: the chamber
    pressures' mode is stiffer than one RK4 step of 1 ms can follow."""
    smp = rig_states()
    # the HSRE state with the stiffest mode: the eigenvalues of ∂f/∂x by central differences
    stiffest, i = 0.0, -1
    for j in np.flatnonzero(smp.mode == HSRE):
        lam = np.abs(np.linalg.eigvals(jacobian(smp, int(j)))).max()
        if lam > stiffest:
            stiffest, i = lam, int(j)
    assert stiffest * smp.dt_s > 2.8  # beyond one RK4 step's stability on the real axis
    hold, t, x0 = smp.holds[i], float(smp.t_s[i]), smp.x[i]
    # 30 samples with the sample's commands held, each way from the same state
    ends: dict[tuple[str, int], np.ndarray] = {}
    for method in (("rk4", 256), ("rk4", 1), ("ros2", 1)):
        x = x0.copy()
        path = []
        for k in range(30):
            x, _ = step_sample(smp.plant, hold, t + k * smp.dt_s, x, smp.dt_s, *method)
            path.append(x.copy())
        ends[method] = np.array(path)
    ref = ends[("rk4", 256)]
    dp_ros2 = np.abs(ends[("ros2", 1)][:, P.p1_pa : P.p2_pa + 1] - ref[:, P.p1_pa : P.p2_pa + 1])
    dp_rk4 = np.abs(ends[("rk4", 1)][:, P.p1_pa : P.p2_pa + 1] - ref[:, P.p1_pa : P.p2_pa + 1])
    assert np.all(np.isfinite(ends[("ros2", 1)]))
    assert dp_ros2.max() < 5e3
    # RK4's error grows by |R(hλ)| > 1 per sample until the flow's square root bounds it,
    # tens of kPa off the solution
    assert not np.all(np.isfinite(dp_rk4)) or dp_rk4.max() > 10 * dp_ros2.max()
