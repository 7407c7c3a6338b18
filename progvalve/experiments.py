"""The paper's experiment (docs/model/simulation.md, §The Fig. 3 experiment), the PID baseline's
gain search (docs/tuning.md, §The PID baseline's gains) and the robustness map
(docs/model/simulation.md, §Robustness map).

``fig3`` compares ARC with DRC (adaptation off) on the default point-to-point trajectory with
and without a 25 kg payload, using the catalogue map only, with the true-valve deviations of
docs/model/simulation.md, §The Fig. 3 experiment. It also runs the PID baseline and the ``standard``
(no regeneration) modes so that the
published "order of magnitude" claim and the energy saved by regeneration can be checked.
It runs on the rig profile (docs/model/rig.md) unless told ``profile="ideal"``.

``tune_pid`` is the search the PID baseline's default gains (:class:`~progvalve.config.PIDGains`)
come from; ``run_robustness`` sweeps valve lag, adaptation rate and payload for ARC and DRC.
"""

from __future__ import annotations

import csv
import dataclasses
import itertools
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from progvalve.batch import Executor, make_executor
from progvalve.config import Adaptation, ControllerKind, PIDGains, Profile, RunConfig
from progvalve.errors import ConfigError
from progvalve.flowmap import FlowMap
from progvalve.sim import SimResult, simulate
from progvalve.valves import ValveDeviation

FIG3_GAIN_ERRORS = (0.12, -0.15, 0.10, -0.10, 0.15)
FIG3_SHIFTS_PCT = (3.0, 4.0, -2.0, 3.0, -3.0)
FIG3_PAYLOADS_KG = (0.0, 25.0)
FIG3_DURATION_S = 12.0
"""Length of every run of the experiments here: the default trajectory and its final hold."""
FIG3_PROFILE: Profile = "rig"
"""The profile ``run_fig3`` and ``progvalve experiment fig3`` use unless told otherwise."""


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


def _run_all(
    fn: Callable[[T], R],
    jobs: list[T],
    workers: int,
    *,
    executor: Executor | None = None,
    on_result: Callable[[int, R], None] | None = None,
) -> list[R]:
    """``fn`` of every job, in order: here, or on a :mod:`progvalve.batch` executor of
    ``workers`` processes (a Dask cluster when ``PROGVALVE_DASK_SCHEDULER`` names one).

    ``executor``, when given, is used (and left open) instead of a new one; ``on_result(i,
    result)`` is called for every job as its result arrives, in job order.
    """
    if executor is None and workers <= 1:
        results = []
        for i, j in enumerate(jobs):
            results.append(fn(j))
            if on_result is not None:
                on_result(i, results[-1])
        return results
    ex = executor if executor is not None else make_executor(workers=workers)
    try:
        results = []
        for i, r in enumerate(ex.map(fn, jobs)):
            results.append(r)
            if on_result is not None:
                on_result(i, r)
        return results
    finally:
        if executor is None:
            ex.close()


# -- Fig. 3 ---------------------------------------------------------------------------------


@dataclass
class Fig3Run:
    label: str
    controller: str
    payload_kg: float
    modes: str
    result: SimResult
    profile: str = FIG3_PROFILE


def _fig3_case(
    args: tuple[ControllerKind, float, str, Profile, float, FlowMap | None],
) -> SimResult:
    c, m, modes, profile, duration_s, flowmap = args
    cfg = fig3_config(c, m, modes=modes, profile=profile, duration_s=duration_s)
    return simulate(cfg, flowmap=flowmap)


def run_fig3(
    flowmap: FlowMap | None = None,
    on_run: Callable[[str], None] | None = None,
    workers: int = 1,
    profile: Profile = FIG3_PROFILE,
    duration_s: float = FIG3_DURATION_S,
    on_done: Callable[[str], None] | None = None,
) -> list[Fig3Run]:
    """ARC and DRC at 0 and 25 kg (auto modes), plus PID and ARC with standard modes.

    ``profile`` is ``"rig"`` (default) or ``"ideal"`` (docs/model/rig.md); every run has it.
    ``workers`` > 1 runs the cases in that many processes (results are identical).
    ``on_run(label)`` is called for every case as it is queued, ``on_done(label)`` as its
    result arrives (in case order).
    """
    if profile not in ("ideal", "rig"):
        raise ConfigError("profile", f"must be 'ideal' or 'rig', got {profile!r}")
    cases: list[tuple[str, ControllerKind, float, str]] = []
    for m in FIG3_PAYLOADS_KG:
        for c in ("arc", "drc"):
            cases.append((f"{c.upper()} {m:g} kg", c, m, "auto"))
    for m in FIG3_PAYLOADS_KG:
        cases.append((f"ARC {m:g} kg standard modes", "arc", m, "standard"))
        cases.append((f"PID {m:g} kg", "pid", m, "standard"))
    jobs = [(c, m, modes, profile, duration_s, flowmap) for _, c, m, modes in cases]
    if on_run is not None:
        for label, *_ in cases:
            on_run(label)
    results = _run_all(
        _fig3_case,
        jobs,
        workers,
        on_result=None if on_done is None else (lambda i, _: on_done(cases[i][0])),
    )
    return [
        Fig3Run(label, c, m, modes, res, profile)
        for (label, c, m, modes), res in zip(cases, results)
    ]


def fig3_metrics_table(runs: Iterable[Fig3Run]) -> list[dict[str, Any]]:
    """``metrics.json`` rows: controller, payload, modes, profile and the metrics of each run."""
    rows = []
    for r in runs:
        row: dict[str, Any] = {
            "controller": r.controller,
            "payload_kg": r.payload_kg,
            "modes": r.modes,
            "profile": r.profile,
            "status": r.result.status,
        }
        row.update(r.result.metrics)
        rows.append(row)
    return rows


# -- the PID baseline's gains ---------------------------------------------------------------

PID_SEARCH_PROFILE: Profile = "rig"
"""The PID gains are searched on the rig profile: on the ideal one, gains that nearly
oscillate on real hardware score best."""
PID_SEARCH_PAYLOADS_KG = (0.0, 25.0)
"""The search's cost is the worst ``e_rms_rad`` over these payloads."""
PID_KP_GRID = (4.0, 8.0, 16.0, 32.0, 64.0)
"""Coarse grid of ``kp_1_s`` (1/s): a factor 2 apart, from sluggish to unstable on the rig."""
PID_KI_GRID = (0.0, 40.0, 160.0, 640.0)
"""Coarse grid of ``ki_1_s2`` (1/s²), a factor 4 apart, and no integral action."""
PID_KD_GRID = (0.0, 0.1, 0.4, 1.6)
"""Coarse grid of ``kd`` (1), a factor 4 apart, and no derivative action."""
PID_REFINE_FACTORS = (2.0**0.5, 2.0**0.25)
"""Each refinement tries every gain ÷, × and = this factor around the best so far."""
PID_REFINE_MAX_STEPS = 4
"""A refinement is repeated around the new best while the best moves, at most this often."""
PID_GAIN_DIGITS = 2
"""Refined gains are rounded to this many significant digits (gains an engineer would write)."""


@dataclass(frozen=True)
class PIDTrial:
    """One gain set of the search with its ``e_rms_rad`` at each payload and its cost."""

    gains: PIDGains
    e_rms_rad: tuple[float, ...]
    """At each of the search's payloads, in order; inf for a run that failed."""
    cost: float
    """The worst of ``e_rms_rad``."""


@dataclass(frozen=True)
class PIDSearch:
    """The result of :func:`tune_pid`: the best gains, their cost and every trial."""

    best: PIDGains
    cost: float
    """The best gains' worst-case ``e_rms_rad`` (rad)."""
    trials: tuple[PIDTrial, ...]
    """Every gain set tried, in the order tried (coarse grid, then each refinement)."""
    payloads_kg: tuple[float, ...]
    profile: str

    def ranked(self) -> list[PIDTrial]:
        """The trials best first (equal costs in the order tried)."""
        return sorted(self.trials, key=lambda t: t.cost)


def _pid_case(args: tuple[PIDGains, float, Profile, float, FlowMap | None]) -> float:
    gains, payload_kg, profile, duration_s, flowmap = args
    cfg = fig3_config(
        "pid", payload_kg, modes="standard", pid=gains, profile=profile, duration_s=duration_s
    )
    res = simulate(cfg, flowmap=flowmap)
    e = float(res.metrics["e_rms_rad"])
    return e if res.status == "done" and math.isfinite(e) else math.inf


def _round_gain(value: float) -> float:
    return float(f"{value:.{PID_GAIN_DIGITS}g}")


def _neighbours(value: float, factor: float) -> tuple[float, ...]:
    """``value`` ÷ and × ``factor`` (rounded) and itself; a zero gain stays zero."""
    if value == 0.0:
        return (0.0,)
    return tuple(sorted({_round_gain(value / factor), value, _round_gain(value * factor)}))


def tune_pid(
    kp_grid: Iterable[float] = PID_KP_GRID,
    ki_grid: Iterable[float] = PID_KI_GRID,
    kd_grid: Iterable[float] = PID_KD_GRID,
    refine: Sequence[float] = PID_REFINE_FACTORS,
    payloads_kg: Sequence[float] = PID_SEARCH_PAYLOADS_KG,
    profile: Profile = PID_SEARCH_PROFILE,
    duration_s: float = FIG3_DURATION_S,
    flowmap: FlowMap | None = None,
    workers: int = 1,
) -> PIDSearch:
    """Search the PID baseline's gains for the best worst case of ``e_rms_rad`` over payloads.

    Every trial runs the PID on the fig3 scenario (fig3 valve errors, default trajectory,
    ``duration_s``, ``standard`` modes) on ``profile`` at each of ``payloads_kg``; its cost is
    the largest ``e_rms_rad`` of those runs, a failed run counting as inf. The search is the
    coarse grid ``kp_grid`` × ``ki_grid`` × ``kd_grid`` (``kff`` = 1), then, for each factor
    of ``refine`` in turn, the 3 × 3 × 3 gains around the best so far (each gain ÷, = and ×
    the factor, rounded to :data:`PID_GAIN_DIGITS` significant digits; a zero gain stays
    zero), skipping gains already tried. The best is the lowest cost, the first tried among
    equals. Deterministic: the defaults of :class:`~progvalve.config.PIDGains` are this
    function's result with its default arguments (docs/tuning.md, §The PID baseline's gains).

    ``workers`` > 1 runs the trials in that many processes (results are identical).
    """
    payloads = tuple(float(m) for m in payloads_kg)
    if not payloads:
        raise ConfigError("payloads_kg", "must list at least one payload")
    for i, r in enumerate(refine):
        if not (math.isfinite(r) and r > 1.0):
            raise ConfigError(f"refine[{i}]", f"must be a finite factor > 1, got {r!r}")
    tried: dict[tuple[float, float, float], PIDTrial] = {}
    order: list[PIDTrial] = []
    ex = make_executor(workers=workers) if workers > 1 else None

    def evaluate(points: Iterable[tuple[float, float, float]]) -> None:
        new = []
        for p in points:
            if p not in tried and p not in new:
                new.append(p)
        grid = [PIDGains(kp_1_s=kp, ki_1_s2=ki, kd=kd) for kp, ki, kd in new]
        jobs = [(g, m, profile, duration_s, flowmap) for g in grid for m in payloads]
        costs = _run_all(_pid_case, jobs, workers, executor=ex)
        n = len(payloads)
        for k, (p, g) in enumerate(zip(new, grid)):
            e = tuple(costs[k * n : (k + 1) * n])
            trial = PIDTrial(gains=g, e_rms_rad=e, cost=max(e))
            tried[p] = trial
            order.append(trial)

    try:
        evaluate(
            (float(kp), float(ki), float(kd))
            for kp, ki, kd in itertools.product(kp_grid, ki_grid, kd_grid)
        )
        if not order:
            raise ConfigError("kp_grid", "the coarse grid is empty")
        for factor in refine:
            for _ in range(PID_REFINE_MAX_STEPS):
                b = min(order, key=lambda t: t.cost).gains
                evaluate(
                    itertools.product(
                        _neighbours(b.kp_1_s, factor),
                        _neighbours(b.ki_1_s2, factor),
                        _neighbours(b.kd, factor),
                    )
                )
                if min(order, key=lambda t: t.cost).gains == b:
                    break
    finally:
        if ex is not None:
            ex.close()
    best = min(order, key=lambda t: t.cost)
    return PIDSearch(
        best=best.gains,
        cost=best.cost,
        trials=tuple(order),
        payloads_kg=payloads,
        profile=profile,
    )


# -- the robustness map ---------------------------------------------------------------------

ROBUSTNESS_LAGS_MS = (0.0, 5.0, 10.0, 15.0, 20.0)
"""Valve time constants (ms), the same on all five valves."""
ROBUSTNESS_RATE_FACTORS = (0.3, 1.0, 3.0)
"""Factors on every adaptation rate (:meth:`~progvalve.config.Adaptation.scaled`)."""
ROBUSTNESS_PAYLOADS_KG = (0.0, 25.0, 45.0)
THETA1_TOLERANCE = 0.1
"""A cell's θ̂1 counts as converged when it ends within this of the true θ1."""
BOUND_TOLERANCE = 1.0e-3
"""θ̂1 ends at a projection bound when within this fraction of θ1max − θ1min of one."""
ROBUSTNESS_COLUMNS = (
    "lag_ms",
    "rate_factor",
    "payload_kg",
    "arc_e_final_mrad",
    "arc_e_max_mrad",
    "arc_e_rms_mrad",
    "drc_e_final_mrad",
    "drc_e_max_mrad",
    "drc_e_rms_mrad",
    "e_final_ratio",
    "arc_p_ripple_mpa",
    "drc_p_ripple_mpa",
    "arc_valve_travel_per_s",
    "drc_valve_travel_per_s",
    "arc_energy_kj",
    "drc_energy_kj",
    "theta1_hat_final",
    "theta1_true",
    "theta1_error",
    "theta1_at_bound",
    "status",
)
"""Columns of ``robustness.csv``: errors in mrad, ``e_final_ratio`` = ARC/DRC e_final, the
pressure ripple (MPa), the busiest valve's travel (full strokes per second) and the pump
energy (kJ) of each (docs/model/simulation.md, §Metrics), ``theta1_error`` = θ̂1(end) − θ1,
``status`` ``done`` or which run failed."""


def robustness_config(
    controller: ControllerKind,
    lag_ms: float,
    rate_factor: float,
    payload_kg: float,
    profile: Profile = "rig",
    duration_s: float = FIG3_DURATION_S,
) -> RunConfig:
    """The fig3 scenario with every valve's ``lag_s`` = ``lag_ms`` and the adaptation rates
    scaled by ``rate_factor``."""
    valves = tuple(dataclasses.replace(v, lag_s=lag_ms / 1000.0) for v in fig3_valves())
    return fig3_config(
        controller,
        payload_kg,
        profile=profile,
        duration_s=duration_s,
        adaptation=Adaptation().scaled(rate_factor),
    ).replace(valves=valves)


def _robustness_case(args: tuple[RunConfig, FlowMap | None]) -> dict[str, Any]:
    """The few numbers a cell needs of one run (the series stay in the worker)."""
    cfg, flowmap = args
    res = simulate(cfg, flowmap=flowmap)
    m = res.metrics
    th1 = res.series["theta1_hat"]
    return {
        "status": res.status,
        "error": res.error,
        "e_final_rad": float(m["e_final_rad"]),
        "e_max_rad": float(m["e_max_rad"]),
        "e_rms_rad": float(m["e_rms_rad"]),
        "p_ripple_pa": float(m["p_ripple_pa"]),
        "valve_travel_per_s": float(m["valve_travel_per_s"]),
        "energy_j": float(m["energy_j"]),
        "theta1_hat_final": float(th1[-1]) if th1.size else math.nan,
        "theta1_true": float(m["theta_true"]["theta1"]),
        "theta1_bounds": (float(m["theta_bounds"]["lo"][0]), float(m["theta_bounds"]["hi"][0])),
    }


MACHINE_FIGURES = (
    ("p_ripple_mpa", "p_ripple_pa", 1.0e-6),
    ("valve_travel_per_s", "valve_travel_per_s", 1.0),
    ("energy_kj", "energy_j", 1.0e-3),
)
"""What a machine would feel, per cell: (column suffix, metric, scale)."""


def _machine(run: dict[str, Any], metric: str, scale: float) -> float:
    """A cell's machine figure; NaN for a failed run."""
    return scale * float(run[metric]) if run["status"] == "done" else math.nan


def _errors_mrad(run: dict[str, Any]) -> tuple[float, float, float]:
    """(e_final, e_max, e_rms) in mrad; inf for a failed run."""
    if run["status"] != "done":
        return (math.inf, math.inf, math.inf)
    return (1e3 * run["e_final_rad"], 1e3 * run["e_max_rad"], 1e3 * run["e_rms_rad"])


def robustness_row(
    lag_ms: float, rate_factor: float, payload_kg: float, arc: dict[str, Any], drc: dict[str, Any]
) -> dict[str, Any]:
    """One cell of the map from its ARC and DRC runs (columns :data:`ROBUSTNESS_COLUMNS`)."""
    a, d = _errors_mrad(arc), _errors_mrad(drc)
    ratio = a[0] / d[0] if d[0] > 0.0 and math.isfinite(d[0]) else math.inf
    th, th_true = arc["theta1_hat_final"], arc["theta1_true"]
    lo, hi = arc["theta1_bounds"]
    tol = BOUND_TOLERANCE * (hi - lo)
    failed = [name for name, r in (("arc", arc), ("drc", drc)) if r["status"] != "done"]
    return {
        "lag_ms": lag_ms,
        "rate_factor": rate_factor,
        "payload_kg": payload_kg,
        "arc_e_final_mrad": a[0],
        "arc_e_max_mrad": a[1],
        "arc_e_rms_mrad": a[2],
        "drc_e_final_mrad": d[0],
        "drc_e_max_mrad": d[1],
        "drc_e_rms_mrad": d[2],
        "e_final_ratio": ratio,
        **{
            f"{name}_{key}": _machine(run, src, scale)
            for key, src, scale in MACHINE_FIGURES
            for name, run in (("arc", arc), ("drc", drc))
        },
        "theta1_hat_final": th,
        "theta1_true": th_true,
        "theta1_error": th - th_true,
        "theta1_at_bound": bool(th <= lo + tol or th >= hi - tol),
        "status": "done" if not failed else " and ".join(failed) + " failed",
    }


@dataclass(frozen=True)
class RobustnessResult:
    """The cells of the robustness map (:data:`ROBUSTNESS_COLUMNS`) and their summary."""

    rows: list[dict[str, Any]]
    """One per (lag, rate factor, payload), in that nesting order."""
    summary: dict[str, float]
    """``cells``; ``arc_not_worse_fraction``: cells where ARC finished with e_final ≤ DRC's;
    ``arc_rms_not_worse_fraction``: the same of e_rms; ``arc_ripple_max_mpa``: the largest
    ARC pressure ripple of any cell; ``theta1_converged_fraction``: cells where ARC finished
    with |θ̂1 error| ≤ :data:`THETA1_TOLERANCE`; ``theta1_at_bound_fraction``;
    ``failed_cells``."""
    profile: str
    lags_ms: tuple[float, ...]
    rate_factors: tuple[float, ...]
    payloads_kg: tuple[float, ...]


def robustness_summary(rows: Sequence[dict[str, Any]]) -> dict[str, float]:
    """The summary of :class:`RobustnessResult` from its rows."""
    n = len(rows)
    ok = [r for r in rows if r["status"] == "done" or r["status"] == "drc failed"]
    not_worse = sum(1 for r in ok if r["arc_e_final_mrad"] <= r["drc_e_final_mrad"])
    rms_not_worse = sum(1 for r in ok if r["arc_e_rms_mrad"] <= r["drc_e_rms_mrad"])
    ripples = [r["arc_p_ripple_mpa"] for r in rows if math.isfinite(r["arc_p_ripple_mpa"])]
    converged = sum(1 for r in ok if abs(r["theta1_error"]) <= THETA1_TOLERANCE)
    at_bound = sum(1 for r in rows if r["theta1_at_bound"])
    return {
        "cells": float(n),
        "arc_not_worse_fraction": not_worse / n if n else math.nan,
        "arc_rms_not_worse_fraction": rms_not_worse / n if n else math.nan,
        "arc_ripple_max_mpa": max(ripples) if ripples else math.nan,
        "theta1_converged_fraction": converged / n if n else math.nan,
        "theta1_at_bound_fraction": at_bound / n if n else math.nan,
        "failed_cells": float(sum(1 for r in rows if r["status"] != "done")),
    }


def run_robustness(
    lags_ms: Sequence[float] = ROBUSTNESS_LAGS_MS,
    rate_factors: Sequence[float] = ROBUSTNESS_RATE_FACTORS,
    payloads_kg: Sequence[float] = ROBUSTNESS_PAYLOADS_KG,
    profile: Profile = "rig",
    duration_s: float = FIG3_DURATION_S,
    flowmap: FlowMap | None = None,
    workers: int = 1,
    on_cell: Callable[[int, int], None] | None = None,
) -> RobustnessResult:
    """ARC and DRC over valve lag × adaptation-rate factor × payload on the fig3 scenario.

    Each cell is one ARC run (:func:`robustness_config`); DRC does not adapt, so it runs
    once per (lag, payload) and serves every rate factor. ``on_cell(done, total)`` is called
    as each cell completes. ``workers`` > 1 runs in that many processes (results identical).
    """
    lags = tuple(float(v) for v in lags_ms)
    factors = tuple(float(v) for v in rate_factors)
    payloads = tuple(float(v) for v in payloads_kg)
    for name, seq in (("lags_ms", lags), ("rate_factors", factors), ("payloads_kg", payloads)):
        if not seq:
            raise ConfigError(name, "must list at least one value")
    # DRC of a (lag, payload), then its ARC cells: a cell is complete when its ARC run is
    jobs: list[tuple[RunConfig, FlowMap | None]] = []
    keys: list[tuple[str, float, float, float]] = []
    for lag in lags:
        for m in payloads:
            jobs.append((robustness_config("drc", lag, 1.0, m, profile, duration_s), flowmap))
            keys.append(("drc", lag, 1.0, m))
            for f in factors:
                jobs.append((robustness_config("arc", lag, f, m, profile, duration_s), flowmap))
                keys.append(("arc", lag, f, m))
    total = len(lags) * len(factors) * len(payloads)
    done = 0

    def arrived(i: int, _: dict[str, Any]) -> None:
        nonlocal done
        if keys[i][0] == "arc":
            done += 1
            if on_cell is not None:
                on_cell(done, total)

    results = _run_all(_robustness_case, jobs, workers, on_result=arrived)
    runs = dict(zip(keys, results))
    rows = [
        robustness_row(lag, f, m, runs[("arc", lag, f, m)], runs[("drc", lag, 1.0, m)])
        for lag in lags
        for f in factors
        for m in payloads
    ]
    return RobustnessResult(
        rows=rows,
        summary=robustness_summary(rows),
        profile=profile,
        lags_ms=lags,
        rate_factors=factors,
        payloads_kg=payloads,
    )


def _csv_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return f"{v:.9g}"
    return str(v)


def write_robustness_csv(rows: Sequence[dict[str, Any]], path: str | Path) -> None:
    """``robustness.csv``: a header of :data:`ROBUSTNESS_COLUMNS`, one line per cell."""
    with Path(path).open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(ROBUSTNESS_COLUMNS)
        for r in rows:
            w.writerow([_csv_value(r[c]) for c in ROBUSTNESS_COLUMNS])
