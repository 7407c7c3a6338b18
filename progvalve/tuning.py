"""Automatic tuning of the ARC gains for one scenario (bounded ``scipy.optimize``).

The cost of a run weighs what a machine builder trades off:

    J = w_e · e_rms / e_ref + w_E · E_supply / E_ref + w_c · chatter / chatter_ref

with e_ref, E_ref and chatter_ref the values of the default gains on the same scenario, so each
term is 1 at the defaults and the weights are the user's. ``chatter`` is the total variation of
the five valve commands per second of run (%/s): a controller that hunts at the valves' cracking
points wears them and is heard.

The search runs over log-scaled k1, k2, k3, kp, the robust-term ε (ε2 and ε3 together) and one
factor on all adaptation rates, each within a bounded factor of its default, with Powell's
method (derivative-free, bounded). A failed run costs ``FAILED_COST``. Runs use the compiled
core when it is installed (``engine="auto"``): a tuning is hundreds of runs.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from progvalve.config import Adaptation, Gains, RunConfig
from progvalve.flowmap import FlowMap
from progvalve.sim import Engine, SimResult, simulate

FAILED_COST = 1.0e3
PARAMS = ("k1", "k2", "k3", "kp", "eps", "gamma")


@dataclass(frozen=True)
class CostWeights:
    """Weights of the tuning cost (dimensionless, each term is 1 at the default gains)."""

    tracking: float = 1.0
    energy: float = 0.2
    chatter: float = 0.2


@dataclass(frozen=True)
class TuningResult:
    """Best gains found, their cost against the defaults, and the history of the search."""

    gains: Gains
    adaptation: Adaptation
    cost: float
    default_cost: float
    history: list[dict[str, float]]
    best_metrics: dict[str, Any]
    default_metrics: dict[str, Any]

    @property
    def improvement(self) -> float:
        """Relative cost reduction against the default gains (0.25 = 25 % lower)."""
        return 1.0 - self.cost / self.default_cost


def chatter_pct_s(series: dict[str, np.ndarray]) -> float:
    """Total variation of the five valve commands per second of run (%/s)."""
    t = series["t_s"]
    if t.size < 2:
        return 0.0
    tv = sum(float(np.abs(np.diff(series[f"u{i}_pct"])).sum()) for i in range(1, 6))
    return tv / float(t[-1] - t[0])


def apply_params(cfg: RunConfig, x: np.ndarray) -> RunConfig:
    """Config with the gains of the log-scaled parameter vector ``x`` (factors on the defaults)."""
    f = [float(v) for v in np.exp(x)]
    g, a = cfg.gains, cfg.adaptation
    gains = replace(
        g,
        k1=g.k1 * f[0],
        k2=g.k2 * f[1],
        k3=g.k3 * f[2],
        kp=g.kp * f[3],
        eps2=g.eps2 * f[4],
        eps3=g.eps3 * f[4],
    )
    adaptation = replace(
        a,
        gamma=tuple(v * f[5] for v in a.gamma),  # type: ignore[arg-type]
        gamma_q=a.gamma_q * f[5],
    )
    return cfg.replace(gains=gains, adaptation=adaptation)


def run_cost(res: SimResult, ref: dict[str, float], w: CostWeights) -> float:
    """Cost of one run relative to the reference values (see the module docstring)."""
    if res.status != "done":
        return FAILED_COST
    m = res.metrics
    c = (
        w.tracking * m["e_rms_rad"] / ref["e_rms_rad"]
        + w.energy * m["energy_j"] / ref["energy_j"]
        + w.chatter * chatter_pct_s(res.series) / ref["chatter"]
    )
    return float(c) if math.isfinite(c) else FAILED_COST


def reference_values(res: SimResult) -> dict[str, float]:
    """The default run's e_rms, energy and chatter, which normalise the cost."""
    return {
        "e_rms_rad": max(res.metrics["e_rms_rad"], 1e-12),
        "energy_j": max(res.metrics["energy_j"], 1e-9),
        "chatter": max(chatter_pct_s(res.series), 1e-9),
    }


def tune(
    scenario: RunConfig,
    *,
    weights: CostWeights | None = None,
    max_factor: float = 4.0,
    max_evals: int = 40,
    flowmap: FlowMap | None = None,
    progress: Callable[[int, int, float, float], None] | None = None,
    cancel: Callable[[], bool] | None = None,
    engine: Engine = "auto",
) -> TuningResult:
    """Tune the ARC gains of ``scenario`` (its own gains are the starting point and the reference).

    ``progress(evaluation, max_evals, cost, best_cost)`` is called after every run; ``cancel()``
    returning True stops the search and returns the best gains found so far.
    """
    from scipy.optimize import minimize

    w = weights or CostWeights()
    base = simulate(scenario, flowmap=flowmap, engine=engine)
    if base.status != "done":
        raise ValueError(f"the scenario's default run did not finish: {base.error}")
    ref = reference_values(base)
    default_cost = run_cost(base, ref, w)
    history: list[dict[str, float]] = []
    best: dict[str, Any] = {
        "cost": default_cost,
        "x": np.zeros(len(PARAMS)),
        "metrics": base.metrics,
    }

    class _StopError(Exception):
        pass

    def f(x: np.ndarray) -> float:
        if len(history) >= max_evals or (cancel is not None and cancel()):
            raise _StopError
        res = simulate(apply_params(scenario, x), flowmap=flowmap, engine=engine)
        c = run_cost(res, ref, w)
        row = {p: float(math.exp(v)) for p, v in zip(PARAMS, x)}
        row.update(
            cost=c,
            e_rms_rad=float(res.metrics["e_rms_rad"]),
            energy_j=float(res.metrics["energy_j"]),
        )
        history.append(row)
        if c < best["cost"]:
            best.update(cost=c, x=np.array(x), metrics=res.metrics)
        if progress is not None:
            progress(len(history), max_evals, c, best["cost"])
        return c

    lim = math.log(max_factor)
    with contextlib.suppress(_StopError):
        minimize(
            f,
            np.zeros(len(PARAMS)),
            method="Powell",
            bounds=[(-lim, lim)] * len(PARAMS),
            options={"maxfev": max_evals, "xtol": 0.05, "ftol": 1e-3},
        )
    tuned = apply_params(scenario, best["x"])
    return TuningResult(
        gains=tuned.gains,
        adaptation=tuned.adaptation,
        cost=float(best["cost"]),
        default_cost=float(default_cost),
        history=history,
        best_metrics=best["metrics"],
        default_metrics=base.metrics,
    )


def evaluate(
    scenario: RunConfig,
    gains: Gains,
    adaptation: Adaptation,
    weights: CostWeights | None = None,
    flowmap: FlowMap | None = None,
    engine: Engine = "auto",
) -> tuple[float, float]:
    """(cost with ``gains``, cost with the scenario's own gains) on another scenario."""
    w = weights or CostWeights()
    base = simulate(scenario, flowmap=flowmap, engine=engine)
    ref = reference_values(base)
    other = simulate(
        scenario.replace(gains=gains, adaptation=adaptation), flowmap=flowmap, engine=engine
    )
    return run_cost(other, ref, w), run_cost(base, ref, w)
