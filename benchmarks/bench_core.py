"""Side-by-side benchmark of the simulation cores and of batch scaling (issue 5).

Run from the repository root::

    python benchmarks/bench_core.py            # writes benchmarks/RESULTS.md
    python benchmarks/bench_core.py --quick    # fewer repetitions and a 200-run batch

In one process it times the 12 s fig3 ARC run with 25 kg (SPEC §8) on

1. the compiled core (``simulate(..., engine="fast")``, :mod:`progvalve.fast`);
2. the readable reference loop (``simulate(...)``, :mod:`progvalve.sim`);
3. ``scipy.integrate.solve_ivp`` (RK45) on the same plant, with the reference ARC controller
   sampled at 1 kHz and its commands held between samples: every 1 ms interval is one
   ``solve_ivp`` call (:func:`simulate_solve_ivp`);

then the compile time and the on-disk cache (two fresh processes), and a Monte Carlo batch
(:func:`progvalve.batch.monte_carlo_configs`) on a warm local pool of 1 and of 2 workers.
Times are medians of the repetitions (the machine is shared; the table also gives the minimum
and the load average). Peak memory: tracemalloc's peak of Python allocations for one run
(measured in a separate pass, since tracing slows the Python loops) and the peak resident set
size of the processes (``resource.getrusage``).
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
import tracemalloc
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from progvalve.arc import ARCController, Reference  # noqa: E402
from progvalve.batch import LocalExecutor, monte_carlo_configs, run_batch  # noqa: E402
from progvalve.boom import (  # noqa: E402
    BoomParams,
    boom_derivative,
    chamber_flows,
    valve_pressure_drops,
)
from progvalve.config import RunConfig  # noqa: E402
from progvalve.experiments import fig3_config  # noqa: E402
from progvalve.flowmap import load_default_flowmap  # noqa: E402
from progvalve.metrics import compute_metrics  # noqa: E402
from progvalve.sim import initial_state, simulate  # noqa: E402
from progvalve.trajectory import Trajectory  # noqa: E402
from progvalve.units import M3_S_PER_LPM  # noqa: E402
from progvalve.valves import N_VALVES, TrueValveBank  # noqa: E402

# -- the solve_ivp baseline -------------------------------------------------------------------


def simulate_solve_ivp(
    cfg: RunConfig, *, rtol: float = 1e-6, boom: BoomParams | None = None
) -> dict[str, Any]:
    """The reference plant under ``solve_ivp`` (RK45), ARC sampled at 1 kHz with ZOH.

    Same machine, true valves, trajectory and controller objects as :mod:`progvalve.sim`;
    the supply volume is a fifth state. After every interval the end stops and the
    cavitation clamp are applied as in the reference. Returns the metrics and the RHS count.
    """
    from scipy.integrate import solve_ivp

    b = boom or BoomParams()
    maps = (load_default_flowmap(),) * N_VALVES
    traj = Trajectory(cfg.trajectory)
    valves = TrueValveBank(maps, cfg.valves)
    ctrl = ARCController(b, maps, cfg, adaptive=cfg.controller == "arc")
    off1 = cfg.flow_offset_lpm[0] * M3_S_PER_LPM
    off2 = cfg.flow_offset_lpm[1] * M3_S_PER_LPM
    omega = 2.0 * math.pi * cfg.disturbance_freq_hz

    def rhs(t: float, y: np.ndarray) -> list[float]:
        qv = valves.flows(valve_pressure_drops(b, y[2], y[3]))
        q1, q2 = chamber_flows(qv)
        torque = cfg.disturbance_nm + cfg.disturbance_amp_nm * math.sin(omega * t)
        d = boom_derivative(b, cfg.payload_kg, y[0], y[1], y[2], y[3], q1 + off1, q2 + off2, torque)
        dp1 = d[2] if y[2] > 0.0 or d[2] > 0.0 else 0.0
        dp2 = d[3] if y[3] > 0.0 or d[3] > 0.0 else 0.0
        return [d[0], d[1], dp1, dp2, qv[1] + qv[3]]

    dt = cfg.dt_control_s
    n = round(cfg.duration_s / dt)
    x = [*initial_state(b, cfg, traj.eval_scalar(0.0)[0]), 0.0]
    atol = [1e-9, 1e-8, 1.0, 1.0, 1e-12]
    t_log = np.empty(n + 1)
    e_log = np.empty(n + 1)
    nfev = 0
    q_min, q_max = b.q_min_rad, b.q_max_rad
    for k in range(n + 1):
        t = k * dt
        qd = traj.eval_scalar(t)
        out = ctrl.step(t, x[0], x[1], x[2], x[3], Reference(*qd))
        valves.apply_command(out.u_pct, dt)
        t_log[k], e_log[k] = t, x[0] - qd[0]
        if k == n:
            break
        sol = solve_ivp(rhs, (t, t + dt), x, method="RK45", rtol=rtol, atol=atol)
        nfev += sol.nfev
        x = [float(v) for v in sol.y[:, -1]]
        if x[0] < q_min:
            x[0], x[1] = q_min, max(x[1], 0.0)
        elif x[0] > q_max:
            x[0], x[1] = q_max, min(x[1], 0.0)
        x[2], x[3] = max(x[2], 0.0), max(x[3], 0.0)
    metrics = compute_metrics(
        {"t_s": t_log, "e_rad": e_log}, energy_j=b.p_supply_pa * x[4], pump_volume_m3=x[4]
    )
    metrics["nfev"] = nfev
    return metrics


# -- measurement helpers ----------------------------------------------------------------------


@dataclass
class Timing:
    label: str
    times_s: list[float]
    peak_traced_mb: float = math.nan
    metrics: dict[str, Any] | None = None

    @property
    def median_s(self) -> float:
        return statistics.median(self.times_s)

    @property
    def min_s(self) -> float:
        return min(self.times_s)


def repeat(fn: Callable[[], Any], n: int) -> tuple[list[float], Any]:
    times, out = [], None
    for _ in range(n):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return times, out


def traced_peak_mb(fn: Callable[[], Any]) -> float:
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1] / 2**20
    finally:
        tracemalloc.stop()


def maxrss_mb(who: int) -> float:
    return resource.getrusage(who).ru_maxrss / 1024.0  # kB on Linux


def machine() -> dict[str, str]:
    import numba
    import scipy

    try:
        import dask

        dask_v = str(getattr(dask, "__version__", "?"))
    except ImportError:  # pragma: no cover
        dask_v = "not installed"
    model = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:  # pragma: no cover
        pass
    return {
        "nproc": str(os.cpu_count()),
        "cpu": model,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "numba": numba.__version__,
        "dask": dask_v,
        "os": platform.platform(),
    }


def load_average() -> str:
    try:
        return " ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:  # pragma: no cover
        return "n/a"


_CHILD = """
import time, sys
t0 = time.perf_counter()
from progvalve.fast import warm_up, kernel_function
w = warm_up()
st = kernel_function().stats
print(time.perf_counter() - t0, w, sum(st.cache_hits.values()), sum(st.cache_misses.values()))
"""


def compile_and_cache() -> dict[str, float]:
    """Cold compile in a fresh process and empty cache dir, then a second process."""
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "PROGVALVE_CACHE_DIR": cache, "PYTHONPATH": str(ROOT)}
        out: dict[str, float] = {}
        for tag in ("first", "second"):
            t0 = time.perf_counter()
            proc = subprocess.run(
                [sys.executable, "-c", _CHILD], env=env, capture_output=True, text=True, check=True
            )
            wall = time.perf_counter() - t0
            in_proc, warm, hits, misses = (float(v) for v in proc.stdout.split())
            out[f"{tag}_process_wall_s"] = wall
            out[f"{tag}_import_and_first_run_s"] = in_proc
            out[f"{tag}_kernel_ready_s"] = warm
            out[f"{tag}_cache_hits"] = hits
            out[f"{tag}_cache_misses"] = misses
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", "import progvalve"], env=env, check=True)
        out["bare_python_import_s"] = time.perf_counter() - t0
    return out


def batch_scaling(n_runs: int, seed: int, rounds: int = 2) -> dict[str, Any]:
    """Runs/s of an ``n_runs`` Monte Carlo on warm pools of 1 and 2 workers.

    The two pool sizes alternate for ``rounds`` rounds and each keeps its best round, so
    that other work on the machine biases neither.
    """
    cfgs = monte_carlo_configs(n_runs, seed=seed)
    out: dict[str, Any] = {"n_runs": n_runs, "rounds": rounds}
    metrics: dict[int, list[dict[str, Any]]] = {}
    pools = {w: LocalExecutor(w) for w in (1, 2)}
    try:
        for w, ex in pools.items():
            t0 = time.perf_counter()
            run_batch(cfgs[: 4 * w], executor=ex, chunk_size=1)  # start and warm the pool
            out[f"start_{w}_s"] = time.perf_counter() - t0
        walls: dict[int, list[float]] = {1: [], 2: []}
        for _ in range(rounds):
            for w, ex in pools.items():
                t0 = time.perf_counter()
                res = run_batch(cfgs, executor=ex)
                walls[w].append(time.perf_counter() - t0)
                metrics[w] = [r.metrics for r in res]
                out[f"failed_{w}"] = sum(r.status != "done" for r in res)
    finally:
        for ex in pools.values():
            ex.close()
    for w in (1, 2):
        out[f"walls_{w}_s"] = walls[w]
        out[f"wall_{w}_s"] = min(walls[w])
        out[f"runs_per_s_{w}"] = n_runs / min(walls[w])
    out["scaling"] = out["runs_per_s_2"] / out["runs_per_s_1"]
    out["identical"] = metrics[1] == metrics[2]
    out["parent_rss_mb"] = maxrss_mb(resource.RUSAGE_SELF)
    out["worker_rss_mb"] = maxrss_mb(resource.RUSAGE_CHILDREN)
    e = np.array([m["e_rms_rad"] for m in metrics[2]])
    out["e_rms_median_rad"] = float(np.median(e))
    out["e_rms_p95_rad"] = float(np.percentile(e, 95))
    return out


# -- report -----------------------------------------------------------------------------------


def fmt_s(s: float) -> str:
    return f"{s * 1e3:.2f} ms" if s < 1.0 else f"{s:.2f} s"


def report(
    info: dict[str, str],
    runs: list[Timing],
    cache: dict[str, float],
    batch: dict[str, Any],
    command: str,
    load_before: str,
    load_after: str,
    kernel_only: Timing,
) -> str:
    fast, ref, ivp = runs
    sim_s = 12.0
    lines = [
        "# Simulation core benchmark",
        "",
        f"Reproduce: `{command}` (from the repository root; about 5 minutes).",
        "",
        "## Machine",
        "",
        "| | |",
        "|---|---|",
        *(f"| {k} | {v} |" for k, v in info.items()),
        f"| load average before / after | {load_before} / {load_after} |",
        "",
        "The machine is shared with other work (see the load average): compare medians and",
        "ratios, not single numbers.",
        "",
        "## One run: fig3 scenario, ARC, 25 kg, 12 s simulated (SPEC §8)",
        "",
        "| core | reps | median wall | min wall | real-time factor (median) "
        "| × fast | peak traced alloc |",
        "|---|---|---|---|---|---|---|",
    ]
    for t in runs:
        lines.append(
            f"| {t.label} | {len(t.times_s)} | {fmt_s(t.median_s)} | {fmt_s(t.min_s)} "
            f"| {sim_s / t.median_s:,.0f}× | {t.median_s / fast.median_s:,.1f} "
            f"| {t.peak_traced_mb:.1f} MB |"
        )
    lines += [
        f"| fast, kernel call only (no packing, no metrics) | {len(kernel_only.times_s)} "
        f"| {fmt_s(kernel_only.median_s)} | {fmt_s(kernel_only.min_s)} "
        f"| {sim_s / kernel_only.median_s:,.0f}× | {kernel_only.median_s / fast.median_s:.2f} "
        "| — |",
        "",
        f"Ratios of medians: reference / fast = {ref.median_s / fast.median_s:,.0f}, "
        f"solve_ivp / fast = {ivp.median_s / fast.median_s:,.0f}, "
        f"solve_ivp / reference = {ivp.median_s / ref.median_s:.1f}.",
        "",
        "Same run, metrics of each core (the fast core equals the reference bit for bit):",
        "",
        "| core | e_max_rad | e_rms_rad | e_final_rad | energy_j |",
        "|---|---|---|---|---|",
    ]
    for t in runs:
        m = t.metrics or {}
        lines.append(
            f"| {t.label} | {m['e_max_rad']:.6g} | {m['e_rms_rad']:.6g} "
            f"| {m['e_final_rad']:.6g} | {m['energy_j']:.6g} |"
        )
    assert ivp.metrics is not None
    lines += [
        "",
        f"solve_ivp used rtol 1e-6 and {ivp.metrics['nfev']:,} right-hand-side evaluations "
        "(the fixed-step cores use 16 per 1 ms sample, 192,000 per run).",
        "",
        "## Compile and cache",
        "",
        "Two fresh processes on an empty cache directory (`PROGVALVE_CACHE_DIR`):",
        "",
        "| process | process wall (start to exit) | import + kernel + first run "
        "| kernel ready (compile or load) | cache hits / misses |",
        "|---|---|---|---|---|",
    ]
    for tag in ("first", "second"):
        lines.append(
            f"| {tag} | {fmt_s(cache[f'{tag}_process_wall_s'])} "
            f"| {fmt_s(cache[f'{tag}_import_and_first_run_s'])} "
            f"| {fmt_s(cache[f'{tag}_kernel_ready_s'])} "
            f"| {cache[f'{tag}_cache_hits']:.0f} / {cache[f'{tag}_cache_misses']:.0f} |"
        )
    lines += [
        f"| (python -c 'import progvalve', for scale) | {fmt_s(cache['bare_python_import_s'])} "
        "| | | |",
        "",
        f"## Batch: {batch['n_runs']}-run Monte Carlo (gain ±15 %, shift ±5 %, payload 0-45 kg)",
        "",
        "Fast engine, 12 s runs, metrics only, on warm local pools (started and warmed before "
        "the clock starts; the start-up is listed separately). The two pool sizes alternate "
        f"for {batch['rounds']} rounds; runs/s is from each one's best round.",
        "",
        "| workers | pool start + warm-up | batch wall per round | runs/s |",
        "|---|---|---|---|",
    ]
    for w in (1, 2):
        rounds = ", ".join(fmt_s(v) for v in batch[f"walls_{w}_s"])
        lines.append(
            f"| {w} | {fmt_s(batch[f'start_{w}_s'])} | {rounds} | {batch[f'runs_per_s_{w}']:.1f} |"
        )
    lines += [
        "",
        f"Scaling 1 → 2 workers: {batch['scaling']:.2f}× (goal ≥ 1.8×). "
        f"Metrics identical between the two: {batch['identical']}. "
        f"Failed runs: {batch['failed_1']} / {batch['failed_2']}. "
        f"Tracking error over the batch: median e_rms {batch['e_rms_median_rad']:.3g} rad, "
        f"95th percentile {batch['e_rms_p95_rad']:.3g} rad.",
        "",
        f"Peak RSS: parent (this benchmark process, all of the above) "
        f"{batch['parent_rss_mb']:.0f} MB; largest worker {batch['worker_rss_mb']:.0f} MB.",
        "",
    ]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions, 200-run batch")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "RESULTS.md")
    ap.add_argument("--runs", type=int, default=None, help="batch size (default 1000)")
    args = ap.parse_args()
    reps_fast, reps_ref, reps_ivp = (11, 3, 1) if args.quick else (101, 5, 5)
    n_batch = args.runs or (200 if args.quick else 1000)
    load_before = load_average()
    info = machine()
    cfg = fig3_config("arc", 25.0)

    from progvalve.fast import layout as lay
    from progvalve.fast import warm_up
    from progvalve.fast.engine import run_packed
    from progvalve.fast.pack import pack_run

    warm_up()
    print("fast core ...", flush=True)
    times, r_fast = repeat(lambda: simulate(cfg, engine="fast"), reps_fast)
    fast = Timing("fast (numba)", times, metrics=r_fast.metrics)
    pk = pack_run(cfg, BoomParams(), (load_default_flowmap(),) * N_VALVES)

    def kernel() -> None:
        log = np.empty((lay.N_SERIES, pk.n_log))
        run_packed(pk, 0, pk.n_samples + 1, pk.state0.copy(), log)

    kernel_only = Timing("kernel", repeat(kernel, reps_fast)[0])
    print("reference loop ...", flush=True)
    times, r_ref = repeat(lambda: simulate(cfg), reps_ref)
    ref = Timing("reference (Python)", times, metrics=r_ref.metrics)
    print("solve_ivp ...", flush=True)
    times, m_ivp = repeat(lambda: simulate_solve_ivp(cfg), reps_ivp)
    ivp = Timing("solve_ivp RK45 + ZOH", times, metrics=m_ivp)
    print("memory ...", flush=True)
    fast.peak_traced_mb = traced_peak_mb(lambda: simulate(cfg, engine="fast"))
    ref.peak_traced_mb = traced_peak_mb(lambda: simulate(cfg))
    ivp.peak_traced_mb = traced_peak_mb(lambda: simulate_solve_ivp(cfg.replace(duration_s=2.0)))
    ivp.label += " (memory of 2 s)"
    print("compile and cache ...", flush=True)
    cache = compile_and_cache()
    print(f"batch of {n_batch} ...", flush=True)
    batch = batch_scaling(n_batch, seed=2026)
    load_after = load_average()
    command = "python benchmarks/bench_core.py" + (" --quick" if args.quick else "")
    text = report(
        info, [fast, ref, ivp], cache, batch, command, load_before, load_after, kernel_only
    )
    args.out.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
