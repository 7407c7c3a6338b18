"""The one engine, compiled (numba) against uncompiled (the same kernels in Python).

Stated tolerance: identical, bit for bit. Both runs execute the same functions with the same
floating-point operations in the same order; numba compiles without fast-math, so it neither
reorders nor fuses them. (Were a compiler to reorder, the brief allows 1e-12 relative; no test
here needs it.)
"""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from progvalve import BoomParams, FlowMap, RunConfig, ValveDeviation, load_default_flowmap, simulate
from progvalve.arc import (
    CTRL_OUT,
    ARCSetup,
    adapt,
    load_force_law_,
    proj_rate,
)
from progvalve.config import Adaptation
from progvalve.errors import ConfigError
from progvalve.experiments import fig3_valves
from progvalve.flowmap import command_for_flow, flow, full_open_dp, map_bank
from progvalve.jit import python_version
from progvalve.modes import (
    MODE_STATE,
    Mode,
    ValveBelief,
    allocate_commands,
    new_mode_state,
    select_mode,
)
from progvalve.records import to_record
from progvalve.sim import (
    SERIES_NAMES,
    TOTALS,
    Engine,
    SimResult,
    _drive,
    prepare_run,
    run_samples,
    warm_up,
)
from progvalve.trajectory import TrajectoryParams

FM = load_default_flowmap()
BOOM = BoomParams()
# short, quick moves: extend, dwell, retract and hold all happen within 0.8 s
QUICK = TrajectoryParams(
    q_start_rad=-0.30,
    q_end_rad=-0.15,
    a_max_rad_s2=8.0,
    jerk_max_rad_s3=200.0,
    hold_s=0.05,
    dwell_s=0.1,
)


@pytest.fixture(scope="module", autouse=True)
def _compiled() -> None:
    warm_up()  # compile (or load from the cache) once, outside the comparisons


def both(cfg: RunConfig | dict[str, Any], **kwargs: Any) -> tuple[SimResult, SimResult]:
    return simulate(cfg, **kwargs), simulate(cfg, engine="python", **kwargs)


def assert_identical(a: SimResult, b: SimResult) -> None:
    assert (a.status, a.error) == (b.status, b.error)
    assert a.info["engine"] == "compiled" and b.info["engine"] == "python"
    assert set(a.series) == set(SERIES_NAMES) == set(b.series)
    for name in SERIES_NAMES:
        np.testing.assert_array_equal(a.series[name], b.series[name], err_msg=name)
    assert a.metrics.keys() == b.metrics.keys()
    for key in a.metrics:
        assert a.metrics[key] == b.metrics[key] or (
            isinstance(a.metrics[key], float) and math.isnan(a.metrics[key])
        ), key


def quick(**changes: Any) -> RunConfig:
    # the ideal profile's engine, every path of it (test_rig.py compares the rig's)
    base: dict[str, Any] = {
        "profile": "ideal",
        "duration_s": 0.8,
        "trajectory": QUICK,
        "valves": fig3_valves(),
    }
    return RunConfig(**(base | changes))


def _grid_variant(name: str, gain: float, curves: slice, commands: slice) -> FlowMap:
    return FlowMap(
        name=name,
        command_pct=FM.command_pct[commands],
        dp_pa=FM.dp_pa[curves],
        q_m3_s=FM.q_m3_s[curves, commands] * gain,
    )


OTHER_MAPS = (
    FM,
    _grid_variant("coarse", 1.1, slice(None, None, 2), slice(None, None, 2)),
    _grid_variant("short", 0.9, slice(0, 5), slice(None)),
    FM,
    _grid_variant("wide", 1.2, slice(1, None), slice(None, None, 4)),
)

CASES: dict[str, tuple[RunConfig, dict[str, Any]]] = {
    "arc-0kg": (quick(), {}),
    "arc-25kg": (quick(payload_kg=25.0), {}),
    "drc-25kg": (quick(controller="drc", payload_kg=25.0), {}),
    "pid-0kg": (quick(controller="pid"), {}),
    "pid-25kg": (quick(controller="pid", payload_kg=25.0), {}),
    "per-valve-adaptation": (
        quick(payload_kg=25.0, adaptation=Adaptation(flow_errors="per_valve")),
        {},
    ),
    "standard-modes-log-every": (quick(payload_kg=25.0, modes="standard", log_every=7), {}),
    "hysteresis-lag-noise-disturbance-offsets": (
        quick(
            payload_kg=25.0,
            valves=tuple(
                ValveDeviation(gain_error=g, deadband_shift_pct=s, hysteresis_pct=h, lag_s=tau)
                for g, s, h, tau in zip(
                    (0.12, -0.15, 0.10, -0.10, 0.15),
                    (3.0, 4.0, -2.0, 3.0, -3.0),
                    (2.0, 1.0, 0.0, 3.0, 1.5),
                    (0.005, 0.0, 0.01, 0.003, 0.02),
                )
            ),
            sensor_noise_q_rad=2e-5,
            sensor_noise_p_pa=2e3,
            seed=11,
            disturbance_nm=20.0,
            disturbance_amp_nm=15.0,
            disturbance_freq_hz=3.0,
            flow_offset_lpm=(0.5, -0.3),
            q0_offset_rad=0.01,
        ),
        {},
    ),
    "valve-maps-of-different-grids": (quick(payload_kg=25.0), {"valve_maps": OTHER_MAPS}),
    "separate-controller-maps": (quick(payload_kg=25.0), {"controller_maps": OTHER_MAPS}),
    "rig-least-squares-estimator": (
        quick(payload_kg=25.0, profile="rig", adaptation=Adaptation(estimator="least_squares")),
        {},
    ),
    "rig-rk4-integrator": (quick(payload_kg=25.0, profile="rig", plant_integrator="rk4"), {}),
    "rig-ros2-two-steps": (quick(payload_kg=25.0, profile="rig", plant_substeps=2), {}),
    "ideal-ros2-two-steps": (quick(payload_kg=25.0, plant_integrator="ros2", plant_substeps=2), {}),
    "per-valve-with-controller-maps": (
        quick(adaptation=Adaptation(flow_errors="per_valve")),
        {"controller_maps": OTHER_MAPS},
    ),
}


@pytest.mark.parametrize("case", list(CASES))
def test_compiled_equals_uncompiled(case: str) -> None:
    cfg, kwargs = CASES[case]
    a, b = both(cfg, **kwargs)
    assert a.status == "done", a.error
    assert_identical(a, b)


def test_the_cases_reach_every_mode() -> None:
    # together: the compiled and uncompiled engines are compared on every mode's code
    seen: set[float] = set()
    for cfg, kwargs in CASES.values():
        if cfg.controller != "pid":
            seen |= set(np.unique(simulate(cfg, **kwargs).series["mode"]).tolist())
    assert seen == {float(m) for m in Mode}


def test_per_valve_and_controller_maps_change_the_run() -> None:
    base = simulate(quick(payload_kg=25.0))
    per = simulate(quick(payload_kg=25.0, adaptation=Adaptation(flow_errors="per_valve")))
    other = simulate(quick(payload_kg=25.0), controller_maps=OTHER_MAPS)
    assert not np.array_equal(base.series["u2_pct"], per.series["u2_pct"])
    assert not np.array_equal(base.series["u2_pct"], other.series["u2_pct"])
    assert "valve_gain_hat" in per.metrics and "valve_gain_hat" not in base.metrics


def test_non_finite_state_fails_naming_it() -> None:
    # an oil this stiff puts the chambers beyond the RK4 step's stability limit
    a, b = both({"duration_s": 1.0, "profile": "ideal"}, boom=BoomParams(beta_e_pa=2.0e11))
    assert a.status == b.status == "failed"
    assert a.error is not None and b.error is not None
    assert a.error.startswith(("state ", "chamber pressure diverged"))
    assert_identical(a, b)


def test_division_by_zero_in_the_controller_fails_naming_it() -> None:
    # s_F² underflows to 0: the robust gain k3s of eq. (30) divides by it. The config
    # validation refuses such a z3 scale, so the record is changed after validation to reach
    # the loop's own guard, which must hold for any route to a non-finite controller output.
    cfg = quick()
    outcomes = []
    for step in (run_samples, python_version(run_samples)):
        consts, state = prepare_run(cfg, BoomParams(), (FM,) * 5)
        gains = consts.arc.gains._replace(z3_scale_n=1.0e-200)
        consts = consts._replace(arc=consts.arc._replace(gains=gains))
        outcome = _drive(step, cfg, consts, state, None, None, 0.5)
        outcomes.append((outcome, state.log[:, : int(state.totals[TOTALS.i_log])].copy()))
    (status_a, error_a), log_a = outcomes[0]
    (status_b, error_b), log_b = outcomes[1]
    assert status_a == status_b == "failed"
    assert error_a is not None and error_a == error_b
    m = re.fullmatch(r"controller output (\w+) became non-finite at t = (\S+) s \(.*\)", error_a)
    assert m is not None and m.group(1) in CTRL_OUT._fields and float(m.group(2)) > 0.0
    # uncompiled, the kernels divide numpy scalars: the same inf, the same report, same log
    np.testing.assert_array_equal(log_a, log_b)


def test_progress_gets_the_final_values_and_cancel_stops() -> None:
    cfg = quick(duration_s=0.55)
    engines: tuple[Engine, ...] = ("compiled", "python")
    for engine in engines:
        calls: list[tuple[float, dict[str, float]]] = []

        def progress(f: float, row: Any, calls: list[Any] = calls) -> None:
            calls.append((f, dict(row)))

        r = simulate(cfg, engine=engine, progress=progress, progress_every_s=0.2)
        assert [round(f, 6) for f, _ in calls] == [
            0.0,
            round(200 / 550, 6),
            round(400 / 550, 6),
            1.0,
        ]
        assert calls[-1][1] == {k: float(v[-1]) for k, v in r.series.items()}

    def cancel_after(n: int) -> Any:
        count = {"n": 0}

        def cancel() -> bool:
            count["n"] += 1
            return count["n"] >= n

        return cancel

    a = simulate(cfg, cancel=cancel_after(2), progress_every_s=0.1)
    b = simulate(cfg, engine="python", cancel=cancel_after(2), progress_every_s=0.1)
    assert a.status == "cancelled" and a.error == "cancelled at t = 0.1000 s"
    assert_identical(a, b)


def test_result_independent_of_chunking() -> None:
    cfg = quick(payload_kg=25.0, sensor_noise_q_rad=1e-5, seed=7)
    a = simulate(cfg)
    c = simulate(cfg, progress=lambda f, row: None, progress_every_s=0.013)
    for name in SERIES_NAMES:
        np.testing.assert_array_equal(a.series[name], c.series[name])
    assert a.metrics == c.metrics


def test_progress_with_thinned_logs_comes_at_every_hook() -> None:
    # logged every 10th sample, hooked every 100th: each hook has a new logged row to show
    cfg = quick(duration_s=0.55, log_every=10)
    times: list[float] = []
    r = simulate(cfg, progress=lambda f, row: times.append(row["t_s"]), progress_every_s=0.1)
    assert times == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.55])
    assert times[-1] == r.series["t_s"][-1]


def test_hooks_paced_by_wall_time_stop_less_and_change_nothing() -> None:
    cfg = quick(payload_kg=25.0, sensor_noise_q_rad=1e-5, seed=7, duration_s=2.0)
    a = simulate(cfg)
    fine: list[float] = []
    paced: list[float] = []
    c = simulate(cfg, progress=lambda f, row: fine.append(row["t_s"]), progress_every_s=0.01)
    d = simulate(
        cfg,
        progress=lambda f, row: paced.append(row["t_s"]),
        progress_every_s=0.01,
        hook_wall_s=60.0,  # far longer than the run: the chunks grow fourfold each time
    )
    for r in (c, d):
        for name in SERIES_NAMES:
            np.testing.assert_array_equal(a.series[name], r.series[name])
        assert a.metrics == r.metrics
    assert len(fine) == 201
    # sample 0, then 1, 4, 16 and 64 blocks of 10 samples, then the rest: 6 calls, not 201
    assert paced == pytest.approx([0.0, 0.01, 0.05, 0.21, 0.85, 2.0])
    assert all(abs(t / 0.01 - round(t / 0.01)) < 1e-9 for t in paced)  # on the grid


def test_engine_names_and_errors() -> None:
    cfg = quick(duration_s=0.1)
    ref = simulate(cfg)
    for alias in ("auto", "fast"):
        assert simulate(cfg, engine=alias).metrics == ref.metrics
    assert simulate(cfg, engine="reference").info["engine"] == "python"
    with pytest.raises(ConfigError, match=r"^engine: must be one of compiled, python"):
        simulate(cfg, engine="turbo")
    with pytest.raises(ConfigError, match="valve_maps"):
        simulate(cfg, valve_maps=(FM,) * 4)
    with pytest.raises(ConfigError, match="controller_maps"):
        simulate(cfg, controller_maps=(FM,) * 6)


def test_kernels_load_from_the_cache_in_a_fresh_process() -> None:
    code = (
        "from progvalve.sim import warm_up, run_samples\n"
        "warm_up()\n"
        "st = run_samples.stats\n"
        "print(sum(st.cache_hits.values()), sum(st.cache_misses.values()))\n"
    )
    env = dict(os.environ)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stderr
    hits, misses = (int(v) for v in proc.stdout.split())
    assert hits >= 1 and misses == 0


# -- components, compiled against uncompiled ---------------------------------------------------


def same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or a == b


@pytest.fixture(autouse=True)
def _quiet_numpy() -> Any:
    # the uncompiled kernels see numpy scalars: inf·0 gives NaN as compiled code does, silently
    with np.errstate(all="ignore"):
        yield


BANK = map_bank((FM, *OTHER_MAPS[1:]))
dp_values = st.one_of(
    st.floats(-3.0e7, 3.0e7, allow_nan=False),
    st.floats(-1.0e5, 1.0e5, allow_nan=False),
    st.sampled_from([0.0, -0.0, math.nan, math.inf, float(FM.dp_pa[0]), float(FM.dp_pa[-1])]),
)
u_values = st.one_of(st.floats(-20.0, 120.0), st.sampled_from([0.0, 30.0, 100.0, math.nan]))
q_values = st.one_of(
    st.floats(-2.0e-3, 2.0e-3, allow_nan=False), st.sampled_from([0.0, 1e-12, math.nan])
)
valve = st.integers(0, 4)
props = settings(max_examples=300, deadline=None, database=None)


@props
@given(v=valve, dp=dp_values, u=u_values)
def test_flow_map_forward(v: int, dp: float, u: float) -> None:
    assert same(flow(BANK, v, dp, u), python_version(flow)(BANK, v, dp, u))


@props
@given(v=valve, q=q_values, dp=dp_values)
def test_flow_map_inverse(v: int, q: float, dp: float) -> None:
    a = command_for_flow(BANK, v, q, dp)
    assert same(a, python_version(command_for_flow)(BANK, v, q, dp))
    if q > 0.0 and 0.0 < dp < 1e7 and q < 0.999 * flow(BANK, v, dp, 100.0) and a > 0.0:
        assert flow(BANK, v, dp, a) == pytest.approx(q, rel=1e-9)


def test_no_kernel_raises_a_float_to_a_power() -> None:
    # numba squares x**2 by multiplication; the interpreter's float power calls libm's pow,
    # which may round differently by an ulp (glibc's pow is within 0.52 ulp, not always
    # correctly rounded): the uncompiled twin must compute what the compiled kernel does
    import ast
    import inspect
    import textwrap

    import progvalve.validation  # noqa: F401  (its kernels too)
    from progvalve.jit import _KERNELS, KERNEL_MODULES

    found = []
    for k in _KERNELS:
        fn = getattr(k, "py_func", k)
        assert fn.__module__.split(".")[-1] in KERNEL_MODULES
        tree = ast.parse(textwrap.dedent(inspect.getsource(fn)))
        found += [
            f"{fn.__module__}.{fn.__name__}:{node.lineno}"
            for node in ast.walk(tree)
            if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Pow)
        ]
    assert len(_KERNELS) > 40
    assert found == []


@props
@given(v=valve, q=st.floats(-1e-4, 3e-3))
def test_full_open_pressure_drop(v: int, q: float) -> None:
    a = full_open_dp(BANK, v, q)
    assert same(a, python_version(full_open_dp)(BANK, v, q))
    if q > 0.0 and math.isfinite(a):
        # the root of f_m(ΔP, 100 %) = Q (the default maps are monotone in ΔP)
        assert flow(BANK, v, a, 100.0) == pytest.approx(q, rel=1e-9)


ARC = to_record(ARCSetup.from_config(BOOM, RunConfig()))


@props
@given(
    q=st.floats(-0.6, 0.9),
    qdot=st.floats(-2.0, 2.0),
    ref=st.tuples(st.floats(-0.6, 0.9), st.floats(-1, 1), st.floats(-2, 2), st.floats(-20, 20)),
    th=st.tuples(st.floats(0.28, 1.0), st.floats(-2.3, 2.3)),
)
def test_load_force_law(q, qdot, ref, th) -> None:
    args: tuple[Any, ...] = (BOOM.record, ARC.law, *th, q, qdot, ref, 0.2, -0.05)  # ∂x/∂q, ∂²x/∂q²
    a = load_force_law_(*args)
    b_ = python_version(load_force_law_)(*args)
    assert all(same(x, y) for x, y in zip(a, b_))


@props
@given(
    th=st.floats(-2.0, 2.0),
    rate=st.floats(-1e3, 1e3),
    lo=st.floats(-1.0, 0.0),
    hi=st.floats(0.0, 1.0),
)
def test_projection_and_adaptation(th, rate, lo, hi) -> None:
    assert same(proj_rate(th, rate, lo, hi), python_version(proj_rate)(th, rate, lo, hi))
    a = adapt(th, rate, lo, hi, 1e-3)
    assert same(a, python_version(adapt)(th, rate, lo, hi, 1e-3))
    assert lo <= a <= hi


@props
@given(
    state=st.tuples(
        st.sampled_from([int(m) for m in Mode]),
        st.floats(0.0, 1.0),
        st.booleans(),
        st.floats(0.0, 1.0),
        st.sampled_from([int(m) for m in Mode]),
    ),
    t=st.floats(0.0, 2.0),
    qd_dot=st.floats(-1.2, 1.2),
    p_l_req=st.floats(-2e4, 2e4),
    z1=st.floats(-1e-3, 1e-3),
    qdot=st.floats(-1e-2, 1e-2),
    standard=st.booleans(),
)
def test_mode_selection(state, t, qd_dot, p_l_req, z1, qdot, standard) -> None:
    ms = new_mode_state()
    ms[MODE_STATE.mode], ms[MODE_STATE.last_switch_s] = state[0], state[1]
    ms[MODE_STATE.has_still], ms[MODE_STATE.still_since_s] = float(state[2]), state[3]
    ms[MODE_STATE.last_motion] = state[4]
    ms2 = ms.copy()
    args = (ARC.task, standard, BOOM.record, BANK)
    a = select_mode(*args, ms, t, qd_dot, 0.2, p_l_req, z1, qdot, qd_dot, 1.0e5)
    b = python_version(select_mode)(*args, ms2, t, qd_dot, 0.2, p_l_req, z1, qdot, qd_dot, 1.0e5)
    assert a == b
    np.testing.assert_array_equal(ms, ms2)


@props
@given(
    mode=st.sampled_from([int(m) for m in Mode]),
    q1=st.floats(-6e-4, 6e-4),
    q2=st.floats(-4e-4, 4e-4),
    p1=st.floats(0.0, 7e6),
    p2=st.floats(0.0, 7e6),
    gain=st.lists(st.floats(0.7, 1.3), min_size=5, max_size=5),
    shift=st.lists(st.floats(-5.0, 5.0), min_size=5, max_size=5),
    sides=st.tuples(st.sampled_from([-1.0, 0.0, 1.0]), st.sampled_from([-1.0, 0.0, 1.0])),
    park=st.lists(st.floats(0.0, 30.0), min_size=5, max_size=5),
)
def test_allocation(mode, q1, q2, p1, p2, gain, shift, sides, park) -> None:
    k, sh = np.array(gain), np.array(shift)
    u, u2 = np.zeros(5), np.zeros(5)
    ms = new_mode_state()
    ms[MODE_STATE.head_side], ms[MODE_STATE.rod_side] = sides
    ms2 = ms.copy()
    belief = ValveBelief(k, sh, np.array(park))
    allocate_commands(mode, q1, q2, p1, p2, BOOM.record, BANK, belief, ms, 5.0e-6, u)
    python_version(allocate_commands)(
        mode, q1, q2, p1, p2, BOOM.record, BANK, belief, ms2, 5.0e-6, u2
    )
    np.testing.assert_array_equal(u, u2)
    np.testing.assert_array_equal(ms, ms2)
    assert np.all((u >= 0.0) & (u <= 100.0))
