"""Warm local pools of 1 and 2 workers timed on the same batch, rounds alternating.

Shared by ``bench_core.py`` and ``bench_service.py``: each pool runs the whole batch once a
round, in turn, so that other work on the shared machine biases neither pool size.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

from progvalve.batch import BatchRunResult, LocalExecutor, run_batch
from progvalve.config import RunConfig

WORKERS = (1, 2)


def alternate_pools(
    cfgs: Sequence[RunConfig],
    rounds: int,
    warm: Callable[[int, LocalExecutor], None],
) -> tuple[dict[int, list[float]], dict[int, list[BatchRunResult]]]:
    """Wall times of ``run_batch(cfgs)`` per pool size and round, and each pool's last
    results; ``warm(workers, pool)`` starts each pool before any clock starts."""
    pools = {w: LocalExecutor(w) for w in WORKERS}
    walls: dict[int, list[float]] = {w: [] for w in WORKERS}
    last: dict[int, list[BatchRunResult]] = {}
    try:
        for w, ex in pools.items():
            warm(w, ex)
        for _ in range(rounds):
            for w, ex in pools.items():
                t0 = time.perf_counter()
                last[w] = run_batch(cfgs, executor=ex)
                walls[w].append(time.perf_counter() - t0)
    finally:
        for ex in pools.values():
            ex.close()
    return walls, last
