"""Job functions for tests; module level so that spawned workers can import them."""

from __future__ import annotations

import dataclasses
import os

from progvalve_server.worker import JobInputs, JobResult, run_job

CRASH_SEED = 13


def crash_on_seed(inputs: JobInputs) -> JobResult:
    """Kill the worker process for runs with seed 13, run normally otherwise."""
    if inputs.config.get("seed") == CRASH_SEED:
        os._exit(3)
    return run_job(inputs)


def quick_job(inputs: JobInputs) -> JobResult:
    """Run the job's simulation for at most 0.05 s of simulated time (fuzzing, load tests)."""
    config = dict(inputs.config)
    config["duration_s"] = min(float(config.get("duration_s", 0.05)), 0.05)
    return run_job(dataclasses.replace(inputs, config=config))


def raise_error(inputs: JobInputs) -> JobResult:
    """A job function with a bug: it raises instead of returning a result."""
    raise RuntimeError(f"boom in {inputs.run_id}")


def non_finite_metrics(inputs: JobInputs) -> JobResult:
    """A finished run whose metrics overflowed: NaN and infinity."""
    result = quick_job(inputs)
    metrics = dict(result.metrics or {})
    metrics.update(e_max_rad=float("nan"), energy_j=float("inf"))
    return dataclasses.replace(result, metrics=metrics)


def unstorable_metrics(inputs: JobInputs) -> JobResult:
    """A finished run whose metrics cannot be serialised for the store."""
    result = quick_job(inputs)
    return dataclasses.replace(result, metrics={"e_max_rad": {1, 2}})
