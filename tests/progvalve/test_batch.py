"""Batches: the Monte Carlo helper, the local pool and a Dask cluster give the same results."""

from __future__ import annotations

import os
import signal
from collections.abc import Iterator
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from progvalve import BoomParams, RunConfig, ValveDeviation, simulate
from progvalve.batch import (
    SCHEDULER_ENV,
    DaskExecutor,
    LocalExecutor,
    WorkerCrashedError,
    make_executor,
    monte_carlo_configs,
    run_batch,
)
from progvalve.errors import ConfigError
from progvalve.sim import SERIES_NAMES
from tests.waiting import eventually

SHORT = RunConfig(duration_s=2.0)
KEYS = ("e_max_rad", "e_final_rad", "e_rms_rad", "energy_j", "pump_volume_m3")


def test_monte_carlo_configs_ranges_and_determinism() -> None:
    base = RunConfig(duration_s=2.0, valves=(ValveDeviation(hysteresis_pct=1.0, lag_s=0.01),) * 5)
    a = monte_carlo_configs(200, seed=5, base=base)
    assert a == monte_carlo_configs(200, seed=5, base=base)
    assert a != monte_carlo_configs(200, seed=6, base=base)
    payload = np.array([c.payload_kg for c in a])
    gains = np.array([[v.gain_error for v in c.valves] for c in a])
    shifts = np.array([[v.deadband_shift_pct for v in c.valves] for c in a])
    assert payload.min() >= 0.0 and payload.max() <= 45.0 and payload.std() > 10.0
    assert np.abs(gains).max() <= 0.15 and np.abs(shifts).max() <= 5.0
    assert gains.std() > 0.05 and shifts.std() > 2.0
    assert all(v.hysteresis_pct == 1.0 and v.lag_s == 0.01 for c in a for v in c.valves)
    assert all(c.duration_s == 2.0 for c in a)
    with pytest.raises(ConfigError, match="payload_range_kg"):
        monte_carlo_configs(3, payload_range_kg=(10.0, 5.0))


class _InProcess:
    """A trivial executor: tasks run in the caller, at submit."""

    workers = 1

    def submit(self, fn: Any, item: Any) -> Future[Any]:
        f: Future[Any] = Future()
        f.set_result(fn(item))
        return f

    def map(self, fn: Any, items: Any) -> Iterator[Any]:
        return (fn(item) for item in items)

    def close(self) -> None:
        pass


def test_results_in_order_with_metrics_and_optional_series() -> None:
    cfgs = monte_carlo_configs(5, seed=2, base=SHORT)
    res = run_batch(cfgs, executor=_InProcess(), chunk_size=2)
    assert [r.index for r in res] == list(range(5))
    assert all(r.status == "done" and r.series is None for r in res)
    direct = simulate(cfgs[3], engine="compiled")
    assert res[3].metrics == direct.metrics and res[3].config == cfgs[3]
    kept = run_batch(cfgs[:2], executor=_InProcess(), keep_series=True, series_every=10)
    assert kept[1].series is not None and set(kept[1].series) == set(SERIES_NAMES)
    np.testing.assert_array_equal(
        kept[1].series["e_rad"], simulate(cfgs[1], engine="compiled").series["e_rad"][::10]
    )


def test_the_engine_names_of_simulate() -> None:
    cfgs = [RunConfig(duration_s=0.05, controller=c) for c in ("arc", "pid")]
    compiled = run_batch(cfgs, executor=_InProcess(), engine="compiled")
    python = run_batch(cfgs, executor=_InProcess(), engine="python")
    for a, b, cfg in zip(compiled, python, cfgs, strict=True):
        assert a.metrics == b.metrics == simulate(cfg, engine="python").metrics
    for old, new in (("auto", compiled), ("fast", compiled), ("reference", python)):
        assert [r.metrics for r in run_batch(cfgs, executor=_InProcess(), engine=old)] == [
            r.metrics for r in new
        ]
    with pytest.raises(ConfigError, match=r"^engine: must be one of compiled, python"):
        run_batch(cfgs, executor=_InProcess(), engine="turbo")


def test_a_batch_is_validated_against_its_boom() -> None:
    big = BoomParams(payload_max_kg=80.0)
    (res,) = run_batch([{"payload_kg": 60.0, "duration_s": 0.05}], executor=_InProcess(), boom=big)
    assert res.status == "done" and res.config.payload_kg == 60.0
    with pytest.raises(ConfigError, match=r"configs\[0\]\.payload_kg: must be within 0 … 45 kg"):
        run_batch([{"payload_kg": 60.0, "duration_s": 0.05}], executor=_InProcess())


def test_hooks_and_bad_input() -> None:
    cfgs = monte_carlo_configs(6, seed=3, base=SHORT)
    seen: list[int] = []
    res = run_batch(
        cfgs,
        executor=_InProcess(),
        chunk_size=2,
        on_result=lambda r: seen.append(r.index),
        cancel=lambda: len(seen) >= 2,
    )
    assert seen == [0, 1]
    assert [r.status for r in res] == ["done"] * 2 + ["cancelled"] * 4
    with pytest.raises(ConfigError, match=r"configs\[1\]\.payload_kg"):
        run_batch([{}, {"payload_kg": 99.0}], executor=_InProcess())
    with pytest.raises(ConfigError, match="workers"):
        LocalExecutor(0)


def test_scheduler_setting_picks_the_backend(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(SCHEDULER_ENV, raising=False)
    ex = make_executor(workers=3)
    assert isinstance(ex, LocalExecutor) and ex.workers == 3
    ex.close()


@pytest.fixture(scope="module")
def dask_cluster() -> Iterator[Any]:
    distributed = pytest.importorskip("dask.distributed")
    cluster = distributed.LocalCluster(
        n_workers=2, processes=True, threads_per_worker=1, dashboard_address=":0"
    )
    try:
        yield cluster
    finally:
        cluster.close()


@pytest.mark.slow
def test_dask_equals_local_pool(dask_cluster: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    cfgs = monte_carlo_configs(6, seed=4, base=SHORT)
    local = run_batch(cfgs, workers=2, chunk_size=2)
    monkeypatch.setenv(SCHEDULER_ENV, dask_cluster.scheduler_address)
    ex = make_executor()
    assert isinstance(ex, DaskExecutor)
    try:
        remote = run_batch(cfgs, executor=ex, chunk_size=2, keep_series=True, series_every=50)
    finally:
        ex.close()
    assert [r.index for r in remote] == list(range(6))
    for a, b in zip(local, remote):
        assert a.status == b.status == "done"
        assert a.config == b.config
        assert a.metrics == b.metrics
        assert {k: b.metrics[k] for k in KEYS} == {k: a.metrics[k] for k in KEYS}
    assert remote[0].series is not None and remote[0].series["t_s"].size == 41


def _die_or_echo(item: str) -> str:
    """A task for the crash test: ``die`` ends its worker process as ``kill -9`` would;
    ``hold:<path>`` keeps its worker busy until that file exists."""
    if item == "die":
        os.kill(os.getpid(), signal.SIGKILL)
    if item.startswith("hold:"):
        flag = Path(item.removeprefix("hold:"))
        eventually(flag.exists, 60, what=f"{flag} to exist")
    return item


def test_a_killed_worker_fails_only_its_own_task(tmp_path: Path) -> None:
    flag = tmp_path / "release"
    with LocalExecutor(2, initializer=None) as ex:
        held = ex.submit(_die_or_echo, f"hold:{flag}")  # in flight while the other one dies
        dead = ex.submit(_die_or_echo, "die")
        with pytest.raises(WorkerCrashedError, match="died"):
            dead.result(timeout=60)
        assert not held.done()
        flag.touch()
        assert held.result(timeout=60) == f"hold:{flag}"
        assert [ex.submit(_die_or_echo, s).result(timeout=60) for s in "ab"] == ["a", "b"]
        assert list(ex.map(_die_or_echo, ["x", "y", "z"])) == ["x", "y", "z"]
        assert len(ex.pids()) == 2
