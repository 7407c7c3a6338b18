"""Job functions for tests; module level so that spawned workers can import them."""

from __future__ import annotations

import os

from server.worker import JobResult, JobSpec, run_job

CRASH_SEED = 13


def crash_on_seed(spec: JobSpec) -> JobResult:
    """Kill the worker process for runs with seed 13, run normally otherwise."""
    if spec.config.get("seed") == CRASH_SEED:
        os._exit(3)
    return run_job(spec)
