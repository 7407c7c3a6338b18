"""Job functions for tests; module level so that spawned workers can import them."""

from __future__ import annotations

import dataclasses
import os

from server.worker import JobResult, JobSpec, run_job

CRASH_SEED = 13


def crash_on_seed(spec: JobSpec) -> JobResult:
    """Kill the worker process for runs with seed 13, run normally otherwise."""
    if spec.config.get("seed") == CRASH_SEED:
        os._exit(3)
    return run_job(spec)


def quick_job(spec: JobSpec) -> JobResult:
    """Run the job's simulation for at most 0.05 s of simulated time (fuzzing, load tests)."""
    config = dict(spec.config)
    config["duration_s"] = min(float(config.get("duration_s", 0.05)), 0.05)
    return run_job(dataclasses.replace(spec, config=config))


def raise_error(spec: JobSpec) -> JobResult:
    """A job function with a bug: it raises instead of returning a result."""
    raise RuntimeError(f"boom in {spec.run_id}")


def non_finite_metrics(spec: JobSpec) -> JobResult:
    """A finished run whose metrics overflowed: NaN and infinity."""
    result = quick_job(spec)
    metrics = dict(result.metrics or {})
    metrics.update(e_max_rad=float("nan"), energy_j=float("inf"))
    return dataclasses.replace(result, metrics=metrics)


def unstorable_metrics(spec: JobSpec) -> JobResult:
    """A finished run whose metrics cannot be serialised for the store."""
    result = quick_job(spec)
    return dataclasses.replace(result, metrics={"e_max_rad": {1, 2}})
