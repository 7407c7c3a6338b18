"""Automatic tuning of the ARC gains for one scenario (bounded ``scipy.optimize``).

The cost of a run weighs what a machine builder trades off:

    J = w_e · e_rms / e_ref + w_E · E_supply / E_ref + w_c · chatter / chatter_ref

with e_ref, E_ref and chatter_ref the values of the default gains on the same scenario, so each
term is 1 at the defaults and the weights are the user's. ``chatter`` is what a machine feels of
a loop that hunts (docs/model/simulation.md, §Metrics): the mean of the busiest valve's travel
(``valve_travel_per_s``, full strokes per second, which wears the valve and is heard) and the
chamber pressures' ripple (``p_ripple_pa``, which a pressure limit cycle raises), each relative
to its value at the default gains.

The search runs over log-scaled k1, k2, k3, kp, the robust-term ε (ε2 and ε3 together) and one
factor on all adaptation rates, each within a bounded factor of its default, with Powell's
method (derivative-free, bounded). A failed run costs ``FAILED_COST``. Runs use the compiled
engine (``engine="compiled"``, the default): a tuning is hundreds of runs.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np

from progvalve.config import Adaptation, Gains, RunConfig
from progvalve.errors import ConfigError
from progvalve.flowmap import FlowMap
from progvalve.sim import Engine, SimResult, simulate

FAILED_COST = 1.0e3
PARAMS = ("k1", "k2", "k3", "kp", "eps", "gamma")
MIN_MAX_FACTOR = 1.01
"""Narrowest search: each parameter within ×/÷ this of its default (a narrower box is no search)."""
MAX_MAX_FACTOR = 100.0
MIN_MOTION_S = 0.5
"""A scenario must run this long past its initial hold: a cost of a boom at rest is 0 at any
gains, so there is nothing to compare or tune."""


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
        """Relative cost reduction against the default gains (0.25 = 25 % lower; 0 when the
        default cost is already 0)."""
        if self.default_cost == 0.0:
            return 0.0
        return 1.0 - self.cost / self.default_cost

    def to_dict(self) -> dict[str, Any]:
        """The result as JSON-ready values: what the service stores of a tuning and the
        command line writes (the metrics' scalars only)."""
        return {
            "gains": asdict(self.gains),
            "adaptation": asdict(self.adaptation),
            "cost": self.cost,
            "default_cost": self.default_cost,
            "improvement": self.improvement,
            "history": self.history,
            "best_metrics": scalar_metrics(self.best_metrics),
            "default_metrics": scalar_metrics(self.default_metrics),
        }


def tuned_config(scenario: RunConfig, result: Mapping[str, Any]) -> RunConfig:
    """``scenario`` with the gains and adaptation rates of a stored tuning result
    (:meth:`TuningResult.to_dict`)."""
    gains = Gains(**result["gains"])
    ad = dict(result["adaptation"])
    adaptation = Adaptation(**{**ad, "gamma": tuple(ad["gamma"]), "theta0": tuple(ad["theta0"])})
    return scenario.replace(gains=gains, adaptation=adaptation)


def scalar_metrics(metrics: Mapping[str, Any]) -> dict[str, float]:
    """The metrics that are single numbers, as floats."""
    return {
        k: float(v)
        for k, v in metrics.items()
        if isinstance(v, int | float) and not isinstance(v, bool)
    }


def validation_dict(cost_tuned: float, cost_default: float) -> dict[str, float | None]:
    """The check of tuned gains on another scenario (:func:`evaluate`), JSON-ready."""
    return {
        "cost_tuned": cost_tuned,
        "cost_default": cost_default,
        "improvement": 1.0 - cost_tuned / cost_default if cost_default else None,
    }


def check_tuning(
    scenario: RunConfig | None, weights: CostWeights | None, max_factor: float
) -> None:
    """Refuse a tuning request that :func:`tune` could not carry out meaningfully.

    Raises :class:`ConfigError` naming ``max_factor``, ``weights`` or ``scenario.<field>``:
    the gain box narrower than :data:`MIN_MAX_FACTOR` or wider than :data:`MAX_MAX_FACTOR`,
    all weights 0 (every gain costs the same), or a scenario whose reference does not move
    for :data:`MIN_MOTION_S` after its hold (its cost is 0 at any gains). ``None`` skips the
    check of that part.
    """
    if not (math.isfinite(max_factor) and MIN_MAX_FACTOR <= max_factor <= MAX_MAX_FACTOR):
        raise ConfigError(
            "max_factor",
            f"must be in [{MIN_MAX_FACTOR:g}, {MAX_MAX_FACTOR:g}], got {max_factor!r}",
        )
    if weights is not None:
        values = (weights.tracking, weights.energy, weights.chatter)
        if not all(math.isfinite(v) and v >= 0.0 for v in values):
            raise ConfigError("weights", f"must be finite and >= 0, got {values!r}")
        if not any(v > 0.0 for v in values):
            raise ConfigError("weights", "at least one weight must be > 0; all are 0")
    if scenario is not None:
        traj = scenario.trajectory
        if traj.q_end_rad == traj.q_start_rad:
            raise ConfigError(
                "scenario.trajectory.q_end_rad",
                "must differ from q_start_rad: a boom at rest costs the same at any gains",
            )
        shortest = traj.hold_s + MIN_MOTION_S
        if scenario.duration_s < shortest:
            raise ConfigError(
                "scenario.duration_s",
                f"must be at least {shortest:g} s (the {traj.hold_s:g} s hold and "
                f"{MIN_MOTION_S:g} s of motion), got {scenario.duration_s!r}",
            )


CHATTER_METRICS = ("valve_travel_per_s", "p_ripple_pa")
"""The metrics the chatter term averages, each relative to the default gains' value."""


def chatter_ratio(metrics: Mapping[str, Any], ref: Mapping[str, float]) -> float:
    """The chatter term of the cost: the mean over :data:`CHATTER_METRICS` of each metric over
    its reference value (1 at the default gains)."""
    return sum(float(metrics[k]) / ref[k] for k in CHATTER_METRICS) / len(CHATTER_METRICS)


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
        + w.chatter * chatter_ratio(m, ref)
    )
    return float(c) if math.isfinite(c) else FAILED_COST


def reference_values(res: SimResult) -> dict[str, float]:
    """The default run's e_rms, energy, valve travel and pressure ripple, which normalise the
    cost."""
    m = res.metrics
    return {
        "e_rms_rad": max(m["e_rms_rad"], 1e-12),
        "energy_j": max(m["energy_j"], 1e-9),
        "valve_travel_per_s": max(m["valve_travel_per_s"], 1e-9),
        "p_ripple_pa": max(m["p_ripple_pa"], 1e-3),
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
    engine: Engine = "compiled",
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
        gains=tuned.gains.resolved(scenario.profile),  # the gains as the runs used them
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
    engine: Engine = "compiled",
) -> tuple[float, float]:
    """(cost with ``gains``, cost with the scenario's own gains) on another scenario."""
    w = weights or CostWeights()
    base = simulate(scenario, flowmap=flowmap, engine=engine)
    ref = reference_values(base)
    other = simulate(
        scenario.replace(gains=gains, adaptation=adaptation), flowmap=flowmap, engine=engine
    )
    return run_cost(other, ref, w), run_cost(base, ref, w)
