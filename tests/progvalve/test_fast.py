"""The compiled core (progvalve.fast) against the reference loop (progvalve.sim).

Stated tolerance: metrics agree to 4 significant digits (rtol 5e-5) and every logged series
to rtol 1e-9 with an absolute floor of 1e-12 of that series' largest magnitude. The kernel
repeats the reference's floating-point operations in the same order, so today the two engines
agree bit for bit (``test_bit_identical``); the tolerance leaves room for a compiler that
rounds differently, not for different physics.
"""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from typing import Any

import numpy as np
import pytest

from progvalve import BoomParams, FlowMap, RunConfig, ValveError, load_default_flowmap, simulate
from progvalve.errors import ConfigError
from progvalve.experiments import fig3_config
from progvalve.fast import warm_up
from progvalve.sim import SERIES_NAMES, SimResult

pytest.importorskip("numba")

METRICS = ("e_max_rad", "e_final_rad", "e_rms_rad", "energy_j", "pump_volume_m3", "duration_s")


@pytest.fixture(scope="module", autouse=True)
def _compiled() -> None:
    warm_up()  # compile (or load from the cache) once, outside the comparisons


def run_both(cfg: RunConfig | dict[str, Any], **kwargs: Any) -> tuple[SimResult, SimResult]:
    return simulate(cfg, **kwargs), simulate(cfg, engine="fast", **kwargs)


def assert_same(ref: SimResult, fast: SimResult) -> None:
    assert fast.status == ref.status
    assert fast.error == ref.error
    for name in METRICS:
        np.testing.assert_allclose(fast.metrics[name], ref.metrics[name], rtol=5e-5, err_msg=name)
    assert fast.metrics["theta_true"] == ref.metrics["theta_true"]
    assert fast.metrics["theta_bounds"] == ref.metrics["theta_bounds"]
    assert set(fast.series) == set(SERIES_NAMES)
    for name in SERIES_NAMES:
        a, b = ref.series[name], fast.series[name]
        assert a.shape == b.shape, name
        scale = float(np.max(np.abs(a))) if a.size else 0.0
        np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-12 * scale, err_msg=name)


FIG3_CASES = [(c, m) for c in ("arc", "drc", "pid") for m in (0.0, 25.0)]


@pytest.mark.parametrize(("controller", "payload_kg"), FIG3_CASES)
def test_fig3_scenario(controller: str, payload_kg: float) -> None:
    # one up-and-down cycle of the fig3 trajectory, ending in the dwell (SPEC §4, §8)
    cfg = fig3_config(controller, payload_kg, duration_s=6.0)  # type: ignore[arg-type]
    assert_same(*run_both(cfg))


def test_bit_identical() -> None:
    ref, fast = run_both(fig3_config("arc", 25.0, duration_s=6.0))
    for name in SERIES_NAMES:
        np.testing.assert_array_equal(fast.series[name], ref.series[name], err_msg=name)
    for name in METRICS:
        assert fast.metrics[name] == ref.metrics[name], name


def test_hysteresis_lag_noise_disturbance_offsets() -> None:
    valves = tuple(
        ValveError(gain_error=g, deadband_shift_pct=s, hysteresis_pct=h, lag_s=tau)
        for g, s, h, tau in zip(
            (0.12, -0.15, 0.10, -0.10, 0.15),
            (3.0, 4.0, -2.0, 3.0, -3.0),
            (2.0, 1.0, 0.0, 3.0, 1.5),
            (0.005, 0.0, 0.01, 0.003, 0.02),
        )
    )
    cfg = RunConfig(
        payload_kg=25.0,
        duration_s=3.0,
        valves=valves,
        sensor_noise_q_rad=2e-5,
        sensor_noise_p_pa=2e3,
        seed=11,
        disturbance_nm=20.0,
        disturbance_amp_nm=15.0,
        disturbance_freq_hz=3.0,
        flow_offset_lpm=(0.5, -0.3),
        q0_offset_rad=0.01,
    )
    assert_same(*run_both(cfg))


def test_standard_modes_and_log_every() -> None:
    cfg = fig3_config("arc", 25.0, modes="standard", duration_s=4.0, log_every=7)
    ref, fast = run_both(cfg)
    assert set(np.unique(ref.series["mode"])) <= {0.0, 1.0, 3.0}
    assert_same(ref, fast)


def _scaled_map(fm: FlowMap, name: str, gain: float, curves: slice, commands: slice) -> FlowMap:
    return FlowMap(
        name=name,
        command_pct=fm.command_pct[commands],
        dp_pa=fm.dp_pa[curves],
        q_m3_s=fm.q_m3_s[curves, commands] * gain,
    )


def test_per_valve_maps_of_different_grids() -> None:
    fm = load_default_flowmap()
    maps = (
        fm,
        _scaled_map(fm, "coarse", 1.1, slice(None, None, 2), slice(None, None, 2)),
        _scaled_map(fm, "short", 0.9, slice(0, 5), slice(None)),
        fm,
        _scaled_map(fm, "wide", 1.2, slice(1, None), slice(None, None, 4)),
    )
    cfg = fig3_config("arc", 25.0, duration_s=4.0)
    assert_same(*run_both(cfg, valve_maps=maps))


def test_failed_run_reports_the_same() -> None:
    ref, fast = run_both({"duration_s": 3.0}, boom=BoomParams(beta_e_pa=7.0e10))
    assert ref.status == "failed"
    assert_same(ref, fast)


def test_hooks_same_samples_and_values() -> None:
    cfg = fig3_config("arc", 25.0, duration_s=2.5)
    seen: dict[str, list[tuple[float, dict[str, float]]]] = {"reference": [], "fast": []}
    for engine in seen:
        calls = seen[engine]

        def progress(f: float, row: Any, calls: list[Any] = calls) -> None:
            calls.append((f, dict(row)))

        simulate(cfg, engine=engine, progress=progress, progress_every_s=0.5)  # type: ignore[arg-type]
    assert seen["fast"] == seen["reference"] and len(seen["fast"]) == 6

    def cancel_after(n: int) -> Any:
        calls = {"n": 0}

        def cancel() -> bool:
            calls["n"] += 1
            return calls["n"] >= n

        return cancel

    ref = simulate(cfg, cancel=cancel_after(3), progress_every_s=0.5)
    fast = simulate(cfg, engine="fast", cancel=cancel_after(3), progress_every_s=0.5)
    assert ref.status == "cancelled"
    assert_same(ref, fast)


def test_deterministic_and_independent_of_chunking() -> None:
    cfg = fig3_config("arc", 25.0, duration_s=3.0, sensor_noise_q_rad=1e-5, seed=7)
    a = simulate(cfg, engine="fast")
    b = simulate(cfg, engine="fast")
    c = simulate(cfg, engine="fast", progress=lambda f, row: None, progress_every_s=0.013)
    for name in SERIES_NAMES:
        np.testing.assert_array_equal(a.series[name], b.series[name])
        np.testing.assert_array_equal(a.series[name], c.series[name])
    assert a.metrics == b.metrics == c.metrics
    other = simulate(dataclasses.replace(cfg, seed=8), engine="fast")
    assert not np.array_equal(a.series["u2_pct"], other.series["u2_pct"])


def test_full_open_dp_matches_bisection() -> None:
    """The shortcut bisection equals modes.full_open_dp_pa, monotone map or not, and the
    bounds the mode selection decides on enclose it."""
    import numba

    from progvalve.fast import layout
    from progvalve.fast._flowmap import full_open_dp, full_open_dp_bounds
    from progvalve.fast._jit import as_ptr
    from progvalve.fast.pack import pack_flowmaps
    from progvalve.modes import full_open_dp_pa

    @numba.njit
    def solve(flat: np.ndarray, row: int, qs: np.ndarray, out: np.ndarray) -> None:
        m = as_ptr(flat)
        for i in range(qs.shape[0]):
            out[i, 0] = full_open_dp(m, row, qs[i])
            out[i, 1], out[i, 2] = full_open_dp_bounds(m, row, qs[i])

    fm = load_default_flowmap()
    # flow that falls with ΔP at high pressure drop: not monotone, so no shortcut
    q = fm.q_m3_s.copy()
    q[-1] = q[-3] * 0.6
    droop = FlowMap(name="droop", command_pct=fm.command_pct, dp_pa=fm.dp_pa, q_m3_s=q)
    rng = np.random.default_rng(3)
    qs = np.concatenate(
        [rng.uniform(0.0, 2.5e-3, 3000), 10.0 ** rng.uniform(-12, -3, 500), [0.0, -1e-4, 1.0]]
    )
    for m, monotone in ((fm, 1.0), (droop, 0.0)):
        flat, rows = pack_flowmaps((m,) * 5, (1.0,) * 5)
        assert flat[rows[0] + layout.M_MONOTONE] == monotone
        out = np.empty((qs.size, 3))
        solve(flat, rows[0], qs, out)
        expected = np.array([full_open_dp_pa(m, float(x)) for x in qs])
        np.testing.assert_array_equal(out[:, 0], expected)
        assert np.all(out[:, 1] <= expected) and np.all(expected <= out[:, 2])
        finite = np.isfinite(expected)
        width = out[finite, 2] - out[finite, 1]
        assert np.all(width <= 1e-9 * expected[finite] + 1e-3)
        if monotone:
            assert np.mean(width > 0.0) > 0.9  # mostly decided without the bisection


def test_errors() -> None:
    with pytest.raises(ConfigError, match=r"^engine: must be one of auto, reference, fast"):
        simulate({"duration_s": 0.1}, engine="turbo")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="valve_maps"):
        simulate({"duration_s": 0.1}, engine="fast", valve_maps=(load_default_flowmap(),) * 4)


def test_missing_numba_is_a_clear_error() -> None:
    code = (
        "import sys; sys.modules['numba'] = None\n"
        "import progvalve\n"
        "from progvalve.errors import EngineUnavailableError\n"
        "try:\n"
        "    progvalve.simulate({'duration_s': 0.1}, engine='fast')\n"
        "except EngineUnavailableError as exc:\n"
        "    print('unavailable:', exc)\n"
        "r = progvalve.simulate({'duration_s': 0.1})\n"
        "print(r.status)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "unavailable: the fast engine needs numba" in proc.stdout
    assert proc.stdout.strip().endswith("done")


def test_compiled_kernel_cached_across_processes() -> None:
    # a fresh process loads the kernel from the on-disk cache instead of compiling it
    code = (
        "from progvalve.fast import warm_up, kernel_function\n"
        "warm_up()\n"
        "st = kernel_function().stats\n"
        "print(sum(st.cache_hits.values()), sum(st.cache_misses.values()))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    hits, misses = (int(v) for v in proc.stdout.split())
    assert hits >= 1 and misses == 0


def test_metrics_finite_for_a_full_run() -> None:
    r = simulate(fig3_config("arc", 25.0), engine="fast")
    assert r.status == "done" and r.info["engine"] == "fast"
    assert all(math.isfinite(r.metrics[k]) for k in METRICS)
    assert r.metrics["e_final_rad"] <= 0.003
