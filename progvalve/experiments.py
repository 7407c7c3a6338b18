"""The paper's experiment (docs/model/simulation.md, §The Fig. 3 experiment) and the baseline's gain
search.

``fig3`` compares ARC with DRC (adaptation off) on the default point-to-point trajectory with
and without a 25 kg payload, using the catalogue map only, with the true-valve deviations of
docs/model/simulation.md, §The Fig. 3 experiment. It also runs the PID baseline and the ``standard``
(no regeneration) modes so that the
published "order of magnitude" claim and the energy saved by regeneration can be checked.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, TypeVar

from progvalve.batch import make_executor
from progvalve.config import ControllerKind, PIDGains, RunConfig
from progvalve.flowmap import FlowMap
from progvalve.sim import SimResult, simulate
from progvalve.valves import ValveDeviation

FIG3_GAIN_ERRORS = (0.12, -0.15, 0.10, -0.10, 0.15)
FIG3_SHIFTS_PCT = (3.0, 4.0, -2.0, 3.0, -3.0)
FIG3_PAYLOADS_KG = (0.0, 25.0)


def fig3_valves() -> tuple[ValveDeviation, ...]:
    """True-valve deviations of docs/model/simulation.md, §The Fig. 3 experiment."""
    return tuple(
        ValveDeviation(gain_error=g, deadband_shift_pct=s)
        for g, s in zip(FIG3_GAIN_ERRORS, FIG3_SHIFTS_PCT)
    )


def fig3_config(controller: ControllerKind, payload_kg: float, **changes: Any) -> RunConfig:
    """Run config of the fig3 scenario for one controller and payload."""
    return RunConfig(
        controller=controller,
        payload_kg=payload_kg,
        valves=fig3_valves(),
        **changes,
    )


T = TypeVar("T")
R = TypeVar("R")


def _run_all(fn: Callable[[T], R], jobs: list[T], workers: int) -> list[R]:
    """``fn`` of every job, in order: here, or on a :mod:`progvalve.batch` executor of
    ``workers`` processes (a Dask cluster when ``PROGVALVE_DASK_SCHEDULER`` names one)."""
    if workers <= 1:
        return [fn(j) for j in jobs]
    ex = make_executor(workers=workers)
    try:
        return list(ex.map(fn, jobs))
    finally:
        ex.close()


@dataclass
class Fig3Run:
    label: str
    controller: str
    payload_kg: float
    modes: str
    result: SimResult


def _fig3_case(args: tuple[ControllerKind, float, str, FlowMap | None]) -> SimResult:
    c, m, modes, flowmap = args
    return simulate(fig3_config(c, m, modes=modes), flowmap=flowmap)


def run_fig3(
    flowmap: FlowMap | None = None,
    on_run: Callable[[str], None] | None = None,
    workers: int = 1,
) -> list[Fig3Run]:
    """ARC and DRC at 0 and 25 kg (auto modes), plus PID and ARC with standard modes.

    ``workers`` > 1 runs the cases in that many processes (results are identical).
    """
    cases: list[tuple[str, ControllerKind, float, str]] = []
    for m in FIG3_PAYLOADS_KG:
        for c in ("arc", "drc"):
            cases.append((f"{c.upper()} {m:g} kg", c, m, "auto"))
    for m in FIG3_PAYLOADS_KG:
        cases.append((f"ARC {m:g} kg standard modes", "arc", m, "standard"))
        cases.append((f"PID {m:g} kg", "pid", m, "standard"))
    jobs = [(c, m, modes, flowmap) for _, c, m, modes in cases]
    if on_run is not None:
        for label, *_ in cases:
            on_run(label)
    results = _run_all(_fig3_case, jobs, workers)
    return [Fig3Run(label, c, m, modes, res) for (label, c, m, modes), res in zip(cases, results)]


def fig3_metrics_table(runs: Iterable[Fig3Run]) -> list[dict[str, Any]]:
    """``metrics.json`` rows: controller, payload, modes and the metrics of each run."""
    rows = []
    for r in runs:
        row: dict[str, Any] = {
            "controller": r.controller,
            "payload_kg": r.payload_kg,
            "modes": r.modes,
            "status": r.result.status,
        }
        row.update(r.result.metrics)
        rows.append(row)
    return rows


def _pid_case(args: tuple[PIDGains, float, FlowMap | None]) -> float:
    gains, payload_kg, flowmap = args
    res = simulate(fig3_config("pid", payload_kg, modes="standard", pid=gains), flowmap=flowmap)
    return float(res.metrics["e_rms_rad"]) if res.status == "done" else float("inf")


def tune_pid(
    kp_grid: Iterable[float] = (4.0, 8.0, 12.0, 16.0, 24.0, 32.0),
    ki_grid: Iterable[float] = (0.0, 10.0, 20.0, 40.0, 80.0),
    kd_grid: Iterable[float] = (0.0, 0.05, 0.1),
    payload_kg: float = 0.0,
    flowmap: FlowMap | None = None,
    workers: int = 1,
) -> list[tuple[PIDGains, float]]:
    """Grid search of the PID baseline for the lowest ``e_rms_rad`` (fig3 valves, no payload).

    Returns every tried gain set with its ``e_rms_rad`` (inf for a failed run), best first.
    """
    grid = [
        PIDGains(kp_1_s=kp, ki_1_s2=ki, kd=kd)
        for kp, ki, kd in itertools.product(kp_grid, ki_grid, kd_grid)
    ]
    jobs = [(g, payload_kg, flowmap) for g in grid]
    costs = _run_all(_pid_case, jobs, workers)
    tried = sorted(zip(grid, costs), key=lambda gv: gv[1])
    return tried
