"""The plant integrator's one-sample local error, against a fine RK4 reference.

A closed loop with noise is chaotic, so a change of the integrator is not judged by the
run's results but by what it does in one controller sample (docs/model/simulation.md,
§Accuracy of the plant step): from plant states taken from real runs (the state at a sample
and the valves' hold of that sample, :func:`sample_states`), one sample is stepped with the
integrator under test and with many RK4 substeps (:func:`local_errors`), both through the
simulation loop's own :func:`~progvalve.sim.hold_interval`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from progvalve.arc import CTRL_OUT
from progvalve.boom import BoomParams
from progvalve.config import RunConfig
from progvalve.flowmap import load_default_flowmap
from progvalve.plant import (
    PLANT_STATE,
    PlantSetup,
    ValveHold,
    integrator_code,
    new_stages,
)
from progvalve.sim import RUN_PAUSED, TOTALS, hold_interval, prepare_run, run_samples
from progvalve.valves import N_VALVES

FloatArray = NDArray[np.float64]

REFERENCE_SUBSTEPS = 256
"""RK4 substeps per sample of the reference step."""


@dataclass(frozen=True)
class PlantSamples:
    """Plant states of one run at chosen samples, with what steps them over their sample.

    ``x`` is (n, n_x), ``t_s`` and ``mode`` (the working mode the controller chose) are (n,),
    and ``holds`` are the valves' holds of those samples (:class:`ValveHold`)."""

    plant: PlantSetup
    dt_s: float
    t_s: FloatArray
    x: FloatArray
    mode: NDArray[np.int64]
    holds: tuple[ValveHold, ...]


def _copy_hold(hold: ValveHold) -> ValveHold:
    return hold._replace(**{name: np.array(a, copy=True) for name, a in hold._asdict().items()})


def sample_states(cfg: RunConfig, every: int = 10, boom: BoomParams | None = None) -> PlantSamples:
    """Run ``cfg`` (compiled) and keep the plant state and the valves' hold at every
    ``every``-th sample (the state at the sample, before its interval)."""
    b = boom or BoomParams()
    cfg.validate(b)
    consts, state = prepare_run(cfg, b, (load_default_flowmap(),) * N_VALVES)
    n = consts.n_samples
    ts, xs, modes, holds = [], [], [], []
    k = 0
    while k < n:
        code, _, _ = run_samples(consts, state, k, k + 1)
        if code != RUN_PAUSED:
            break
        ts.append(k * cfg.dt_control_s)
        xs.append(state.x_log.copy())
        modes.append(int(state.out[CTRL_OUT.mode]))
        holds.append(_copy_hold(state.hold))
        k_next = min(k + every, n)
        if k_next > k + 1:
            code, _, _ = run_samples(consts, state, k + 1, k_next)
            if code != RUN_PAUSED:
                break
        k = k_next
    return PlantSamples(
        plant=consts.plant,
        dt_s=cfg.dt_control_s,
        t_s=np.array(ts),
        x=np.array(xs),
        mode=np.array(modes, dtype=np.int64),
        holds=tuple(holds),
    )


def step_sample(
    plant: PlantSetup,
    hold: ValveHold,
    t_s: float,
    x: FloatArray,
    dt_s: float,
    integrator: str,
    substeps: int,
) -> tuple[FloatArray, FloatArray]:
    """The plant state after one sample of ``dt_s`` from ``x`` at ``t_s`` with ``integrator``
    and ``substeps`` (:func:`~progvalve.sim.hold_interval`), and the run totals it adds
    (:data:`~progvalve.sim.TOTALS`)."""
    p = plant._replace(integrator=integrator_code(integrator), substeps=substeps)
    out = np.array(x, dtype=np.float64, copy=True)
    totals = np.zeros(len(TOTALS))
    hold_interval(
        p,
        _copy_hold(hold),
        dt_s,
        t_s,
        out,
        new_stages(out.shape[0]),
        np.zeros(N_VALVES),
        np.zeros(2),
        totals,
        False,
    )
    return out, totals


def local_errors(
    samples: PlantSamples,
    integrator: str,
    substeps: int,
    reference_substeps: int = REFERENCE_SUBSTEPS,
) -> tuple[FloatArray, FloatArray]:
    """(n, n_x) absolute errors of one sample stepped with ``integrator`` against
    ``reference_substeps`` RK4 substeps from the same states, and (n, 2) the errors of the
    sample's supplied volume and energy (:data:`~progvalve.sim.TOTALS`)."""
    n, n_x = samples.x.shape
    err = np.zeros((n, n_x))
    err_totals = np.zeros((n, 2))
    for i in range(n):
        hold, t_s, x = samples.holds[i], float(samples.t_s[i]), samples.x[i]
        x_ref, tot_ref = step_sample(
            samples.plant, hold, t_s, x, samples.dt_s, "rk4", reference_substeps
        )
        x_new, tot_new = step_sample(
            samples.plant, hold, t_s, x, samples.dt_s, integrator, substeps
        )
        err[i] = np.abs(x_new - x_ref)
        err_totals[i, 0] = abs(tot_new[TOTALS.pump_volume_m3] - tot_ref[TOTALS.pump_volume_m3])
        err_totals[i, 1] = abs(tot_new[TOTALS.energy_j] - tot_ref[TOTALS.energy_j])
    return err, err_totals


def accuracy_cases(profile: str = "rig", duration_s: float = 12.0) -> dict[str, RunConfig]:
    """The runs whose states judge the plant step: the fig3 scenario with ARC, DRC and PID at
    0 and 25 kg, and ARC at 25 kg with random valves (gain errors, dead-band shifts, lags of
    3-15 ms and hystereses drawn from a fixed seed)."""
    from progvalve.experiments import fig3_config
    from progvalve.valves import ValveDeviation

    out: dict[str, RunConfig] = {}
    for ctrl in ("arc", "drc", "pid"):
        for m in (0.0, 25.0):
            out[f"{ctrl} {m:g} kg"] = fig3_config(ctrl, m, profile=profile, duration_s=duration_s)
    rng = np.random.default_rng(26)
    lag = rng.uniform(0.003, 0.015, N_VALVES) if profile == "rig" else np.zeros(N_VALVES)
    valves = tuple(
        ValveDeviation(
            gain_error=float(rng.uniform(-0.2, 0.2)),
            deadband_shift_pct=float(rng.uniform(-4.0, 4.0)),
            hysteresis_pct=float(rng.uniform(0.0, 4.0)) if profile == "rig" else None,
            lag_s=float(lag[i]) if profile == "rig" else None,
        )
        for i in range(N_VALVES)
    )
    out["arc 25 kg random valves"] = dataclasses.replace(
        fig3_config("arc", 25.0, profile=profile, duration_s=duration_s), valves=valves
    )
    return out


STATE_UNITS = {
    "q_rad": "rad",
    "qdot_rad_s": "rad/s",
    "p1_pa": "Pa",
    "p2_pa": "Pa",
    "ps_pa": "Pa",
    **{f"u{i + 1}_eff_pct": "%" for i in range(N_VALVES)},
    "void1_m3": "m³",
    "void2_m3": "m³",
}
"""The unit of each plant state (:data:`~progvalve.plant.PLANT_STATE`), for tables."""
assert tuple(STATE_UNITS) == PLANT_STATE._fields
