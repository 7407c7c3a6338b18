"""The compiled engine's build (progvalve.warmup): one build per cache, progress, and runs
that go on uncompiled meanwhile with the same results."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numba.core import event

import progvalve
from progvalve import warmup
from progvalve.config import RunConfig
from progvalve.flowmap import load_default_flowmap
from progvalve.jit import active_cache_dir
from progvalve.sim import warm_up
from progvalve.trajectory import Trajectory
from progvalve.validation import ReplayPlant, validate_log
from tests.waiting import eventually

CFG = {"duration_s": 1.0, "payload_kg": 20.0}


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(np.array_equal(np.asarray(a).view(np.uint64), np.asarray(b).view(np.uint64)))


def assert_same_run(a: progvalve.SimResult, b: progvalve.SimResult) -> None:
    assert a.status == b.status == "done"
    assert list(a.series) == list(b.series)
    for name in a.series:
        assert same_bits(a.series[name], b.series[name]), name
    assert a.metrics == b.metrics


@pytest.fixture
def building(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """The engine looks unbuilt for the next ``calls[0]`` looks at it, then built; no build
    is started (the compiled kernels of the test session, built first, are the ones moved
    to)."""
    assert warmup.wait_for_build().state == "ready"
    warm_up()
    calls = [0]

    def ready() -> bool:
        if calls[0] > 0:
            calls[0] -= 1
            return False
        return True

    monkeypatch.setenv(warmup.COLD_START_ENV, "background")
    monkeypatch.setattr(warmup, "ready_for_runs", ready)
    monkeypatch.setattr(warmup, "start_background_build", lambda **_: None)
    return calls


def test_a_run_that_moves_to_the_compiled_engine_midway_gives_the_same_result(
    building: list[int],
) -> None:
    compiled = progvalve.simulate(CFG)
    assert compiled.info["engine"] == "compiled"
    building[0] = 3  # run_steps looks once, then two chunks of the twin, then compiled
    moved = progvalve.simulate(CFG, progress=lambda f, row: None)
    assert moved.info["engine"] == "python, then compiled"
    assert_same_run(moved, compiled)


def test_a_run_that_ends_before_the_build_is_uncompiled_throughout_and_the_same(
    building: list[int],
) -> None:
    compiled = progvalve.simulate({**CFG, "duration_s": 0.4})
    building[0] = 10**6
    uncompiled = progvalve.simulate({**CFG, "duration_s": 0.4})
    assert uncompiled.info["engine"] == "python"
    assert_same_run(uncompiled, compiled)


def test_once_built_nothing_a_run_uses_compiles_again() -> None:
    """The build covers every kernel of every kind of run, the validation replay and the
    vectorised functions: after it, none of them compiles in a run."""
    assert warmup.wait_for_build().state == "ready"
    assert warm_up() >= 0.0
    compiled: list[str] = []

    class Listener(event.Listener):
        def on_start(self, ev: Any) -> None:
            compiled.append(ev.data["dispatcher"].py_func.__qualname__)

        def on_end(self, ev: Any) -> None:
            pass

    listener = Listener()
    event.register("numba:compile", listener)  # type: ignore[no-untyped-call]
    try:
        for cfg in (
            {"duration_s": 0.05},
            {"duration_s": 0.05, "profile": "ideal"},
            {"duration_s": 0.05, "controller": "drc", "modes": "standard"},
            {"duration_s": 0.05, "controller": "pid", "profile": "ideal"},
            {"duration_s": 0.05, "adaptation": {"flow_errors": "per_valve"}},
        ):
            assert progvalve.simulate(cfg).info["engine"] == "compiled"
        fm = load_default_flowmap()
        fm.command_for_flow(fm.flow([1e5], [55.0]), [1e5])
        Trajectory(RunConfig().trajectory).evaluate([0.3])
        n = 8
        series = {
            "t_s": np.arange(n) * 2e-3,
            "q_rad": np.zeros(n),
            "p1_pa": np.full(n, 3e6),
            "p2_pa": np.full(n, 1e6),
            **{f"u{i}_pct": np.zeros(n) for i in range(1, 6)},
        }
        validate_log(series, plant=ReplayPlant(profile="rig"))
    finally:
        event.unregister("numba:compile", listener)  # type: ignore[no-untyped-call]
    assert compiled == []


def builder(root: Path, *args: str) -> subprocess.Popen[str]:
    env = {**os.environ, "PROGVALVE_CACHE_DIR": str(root)}
    return subprocess.Popen(
        [sys.executable, *warmup.BUILD_COMMAND, *args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def test_one_build_per_cache_with_its_progress_and_an_interrupted_one_is_said_so(
    tmp_path: Path,
) -> None:
    root = tmp_path / "cache"
    d = root / active_cache_dir().name
    first = builder(root)
    try:
        state = eventually(
            lambda: warmup.build_state(d),
            120.0,
            until=lambda st: st.state == "compiling" and st.kernels_total > 0,
            what="the first build to say it compiles",
        )
        assert state.pid == first.pid and not state.ready_for_runs
        assert 0 <= state.kernels_done < state.kernels_total
        assert "compiling the simulation engine" in state.describe()
        # a second build of the same cache does not compile: it finds the first one at it
        second = builder(root)
        out, _ = second.communicate(timeout=120)
        assert second.returncode == 0, out
        assert "compiling" in out
        assert warmup.start_background_build(cache_root=root) is None  # nor does a third
        assert json.loads((d / warmup.STATE_FILE).read_text())["pid"] == first.pid
    finally:
        first.send_signal(signal.SIGKILL)
        first.communicate(timeout=30)
    st = warmup.build_state(d)
    assert st.state == "interrupted" and not st.ready_for_runs
    assert "not built yet" in st.describe()
