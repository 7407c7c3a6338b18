"""Side-by-side benchmark of the simulation engine and of batch scaling.

Run from the repository root::

    python benchmarks/bench_core.py            # writes its part of benchmarks/RESULTS.md
    python benchmarks/bench_core.py --quick    # fewer repetitions and a 200-run batch

In one process it times the 12 s fig3 ARC run with 25 kg, on the ideal model
(``profile="ideal"``, the plant of docs/model/boom.md; benchmarks/bench_rig.py times the rig), on

1. the default ``progvalve.simulate(cfg)``: the engine compiled by numba, the whole call
   (setup, kernel, metrics), and the kernel call alone; the same run on ``profile: "rig"``
   (docs/model/rig.md), interleaved with the ideal one (ideal, rig, ideal, rig, ...) so that
   the shared machine's load falls on both alike;
2. the same kernels uncompiled (``simulate(cfg, engine="python")``);
3. ``scipy.integrate.solve_ivp`` (RK45) on the same plant derivative (the compiled kernel
   :func:`progvalve.plant.plant_derivative`), with the ARC controller sampled at 1 kHz and its
   commands held between samples: every 1 ms interval is one ``solve_ivp`` call
   (:func:`simulate_solve_ivp`);

then the compile time and the on-disk cache (two fresh processes), and a Monte Carlo batch
(:func:`progvalve.batch.monte_carlo_configs`) on a warm local pool of 1 and of 2 workers.
Times are medians of the repetitions (the machine is shared; the table also gives the minimum,
the CPU time and the load average).

``benchmarks/RESULTS.md`` holds the results of several scripts: this one replaces only its own
part, between the markers :data:`BEGIN` and :data:`END` (:func:`write_own_section`).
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

from benchmarks.pools import alternate_pools  # noqa: E402
from progvalve.arc import ARCController, Reference  # noqa: E402
from progvalve.batch import LocalExecutor, monte_carlo_configs, run_batch  # noqa: E402
from progvalve.boom import BoomParams  # noqa: E402
from progvalve.config import RunConfig  # noqa: E402
from progvalve.experiments import fig3_config  # noqa: E402
from progvalve.flowmap import load_default_flowmap  # noqa: E402
from progvalve.metrics import compute_metrics  # noqa: E402
from progvalve.plant import PLANT_STATE, apply_constraints, plant_derivative  # noqa: E402
from progvalve.sim import TOTALS, prepare_run, run_samples, simulate, warm_up  # noqa: E402
from progvalve.trajectory import Trajectory  # noqa: E402
from progvalve.valves import N_VALVES, apply_commands, hold_segments  # noqa: E402

# -- the solve_ivp baseline -------------------------------------------------------------------


def simulate_solve_ivp(
    cfg: RunConfig, *, rtol: float = 1e-6, boom: BoomParams | None = None
) -> dict[str, Any]:
    """The plant under ``solve_ivp`` (RK45), ARC sampled at 1 kHz with ZOH.

    The right-hand side is the engine's own compiled plant derivative; the supply volume is a
    fifth state. After every interval the end stops and the cavitation clamp are applied as
    in the engine. Returns the metrics and the RHS count.
    """
    from scipy.integrate import solve_ivp

    b = boom or BoomParams()
    maps = (load_default_flowmap(),) * N_VALVES
    r, s = prepare_run(cfg, b, maps)
    traj = Trajectory(cfg.trajectory)
    ctrl = ARCController(b, maps, cfg, adaptive=cfg.controller == "arc")
    dx = np.zeros(len(PLANT_STATE))
    qv = np.zeros(N_VALVES)

    def rhs(t: float, y: np.ndarray) -> np.ndarray:
        x = np.ascontiguousarray(y[:4])
        plant_derivative(r.plant, s.hold, t, x, dx, qv, s.st.aux, False)
        return np.array([dx[0], dx[1], dx[2], dx[3], qv[1] + qv[3]])

    dt = cfg.dt_control_s
    n = round(cfg.duration_s / dt)
    x = np.array([*s.x, 0.0])
    atol = [1e-9, 1e-8, 1.0, 1.0, 1e-12]
    t_log = np.empty(n + 1)
    e_log = np.empty(n + 1)
    nfev = 0
    for k in range(n + 1):
        t = k * dt
        qd = traj.eval_scalar(t)
        out = ctrl.step(t, x[0], x[1], x[2], x[3], Reference(*qd))
        h = s.hold
        apply_commands(r.plant.dev, np.array(out.u_pct), h.u_play, h.u_eff, dt)
        hold_segments(r.plant.maps, r.plant.dev, h.u_eff, h.seg_j, h.seg_w, h.kc)
        t_log[k], e_log[k] = t, x[0] - qd[0]
        if k == n:
            break
        sol = solve_ivp(rhs, (t, t + dt), x, method="RK45", rtol=rtol, atol=atol)
        nfev += sol.nfev
        x = np.ascontiguousarray(sol.y[:, -1])
        xs = np.ascontiguousarray(x[:4])
        apply_constraints(r.plant.q_min_rad, r.plant.q_max_rad, xs)
        x[:4] = xs
    metrics = compute_metrics(
        {"t_s": t_log, "e_rad": e_log}, energy_j=b.p_supply_pa * x[4], pump_volume_m3=x[4]
    )
    metrics["nfev"] = nfev
    return metrics


# -- measurement helpers ----------------------------------------------------------------------

BEGIN = "<!-- bench_core.py writes from here to its end marker; other scripts own the rest -->"
END = "<!-- end of bench_core.py -->"
OWN_HEADINGS = ("Machine", "One run", "Compile and cache", "Batch")
"""The ``## `` sections this script writes (to find its part in a file without markers)."""
IDEAL_GOAL_X = 1000.0
RIG_GOAL_X = 500.0
"""Real-time factors asked of one 12 s run: ideal profile and rig profile."""


def write_own_section(path: Path, text: str) -> None:
    """Replace this script's part of ``path`` with ``text``, keeping every other section.

    The part is marked by :data:`BEGIN` and :data:`END`. In a file without the markers (as
    written before), it is the top of the file down to the first ``## `` heading that is not
    one of :data:`OWN_HEADINGS`.
    """
    own = f"{BEGIN}\n{text.rstrip()}\n{END}\n"
    if not path.exists():
        path.write_text(own)
        return
    old = path.read_text()
    if BEGIN in old and END in old:
        head, rest = old.split(BEGIN, 1)
        tail = rest.split(END, 1)[1].lstrip("\n")
        path.write_text(head + own + ("\n" + tail if tail else ""))
        return
    lines = old.splitlines(keepends=True)
    cut = next(
        (
            i
            for i, line in enumerate(lines)
            if line.startswith("## ") and not line[3:].startswith(OWN_HEADINGS)
        ),
        len(lines),
    )
    rest_text = "".join(lines[cut:])
    path.write_text(own + ("\n" + rest_text if rest_text else ""))


@dataclass
class Timing:
    label: str
    times_s: list[float]
    peak_traced_mb: float = math.nan
    metrics: dict[str, Any] | None = None
    cpu_s: list[float] | None = None

    @property
    def cpu_median_s(self) -> float:
        return statistics.median(self.cpu_s) if self.cpu_s else math.nan

    @property
    def median_s(self) -> float:
        return statistics.median(self.times_s)

    @property
    def min_s(self) -> float:
        return min(self.times_s)


def repeat(fn: Callable[[], Any], n: int) -> tuple[list[float], Any, list[float]]:
    times, cpu, out = [], [], None
    for _ in range(n):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return times, out, cpu


def repeat_interleaved(
    fns: list[Callable[[], Any]], n: int
) -> list[tuple[list[float], Any, list[float]]]:
    """:func:`repeat` of several functions taking turns (a, b, a, b, ...), one result each."""
    runs: list[tuple[list[float], Any, list[float]]] = [([], None, []) for _ in fns]
    for _ in range(n):
        for i, fn in enumerate(fns):
            times, _, cpu = runs[i]
            t0, c0 = time.perf_counter(), time.process_time()
            out = fn()
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
            runs[i] = (times, out, cpu)
    return runs


def goal_line(what: str, t: Timing, goal_x: float, sim_s: float) -> str:
    """Whether ``t`` (a 12 s run) reaches ``goal_x`` times real time, by its median."""
    met = sim_s / t.median_s >= goal_x
    return (
        f"Goal ≥ {goal_x:,.0f}× real time for {what} (≤ {sim_s / goal_x * 1e3:.0f} ms for the "
        f"whole call): **{'met' if met else 'not met'}**, {fmt_s(t.median_s)} median "
        f"({sim_s / t.median_s:,.0f}×), {fmt_s(t.min_s)} minimum ({sim_s / t.min_s:,.0f}×)."
    )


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
from progvalve.sim import warm_up, run_samples
w = warm_up()
st = run_samples.stats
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
    cfgs = monte_carlo_configs(n_runs, seed=seed, base=RunConfig(profile="ideal"))
    out: dict[str, Any] = {"n_runs": n_runs, "rounds": rounds}

    def warm(w: int, ex: LocalExecutor) -> None:
        t0 = time.perf_counter()
        run_batch(cfgs[: 4 * w], executor=ex, chunk_size=1)  # start and warm the pool
        out[f"start_{w}_s"] = time.perf_counter() - t0

    walls, last = alternate_pools(cfgs, rounds, warm)
    metrics = {w: [r.metrics for r in res] for w, res in last.items()}
    for w, res in last.items():
        out[f"failed_{w}"] = sum(r.status != "done" for r in res)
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
    rig: Timing,
) -> str:
    comp, py, ivp = runs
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
        "ratios, not single numbers; the CPU time of this process is less sensitive to the load",
        "than the wall time.",
        "",
        "## One run: fig3 scenario on the ideal model, ARC, 25 kg, 12 s simulated",
        "",
        "One engine (`progvalve.jit`): the default `progvalve.simulate(cfg)` runs its kernels",
        'compiled by numba, `engine="python"` the same functions uncompiled. The rig row is',
        'the same scenario on `profile: "rig"` (docs/model/rig.md), timed in turns with the',
        "first row (ideal, rig, ideal, rig, ...).",
        "",
        "| engine | reps | median wall | min wall | median CPU | real-time factor (median wall) "
        "| × compiled | peak traced alloc (python, solve_ivp: of a 2 s run) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for t in [comp, kernel_only, rig, py, ivp]:
        lines.append(
            f"| {t.label} | {len(t.times_s)} | {fmt_s(t.median_s)} | {fmt_s(t.min_s)} "
            f"| {fmt_s(t.cpu_median_s)} | {sim_s / t.median_s:,.0f}× "
            f"| {t.median_s / comp.median_s:,.2f} "
            f"| {'—' if math.isnan(t.peak_traced_mb) else f'{t.peak_traced_mb:.1f} MB'} |"
        )
    overhead = comp.median_s - kernel_only.median_s
    lines += [
        "",
        f"Per-call overhead of `simulate()` besides the kernel (config records, trajectory "
        f"table, arrays, metrics): {fmt_s(overhead)} of {fmt_s(comp.median_s)} (median wall).",
        "",
        goal_line("the ideal run", comp, IDEAL_GOAL_X, sim_s),
        "",
        goal_line("the rig run", rig, RIG_GOAL_X, sim_s)
        + f" Rig / ideal: {rig.median_s / comp.median_s:.2f} (medians), "
        f"{rig.min_s / comp.min_s:.2f} (minima).",
        "",
        f"Ratios of medians: python / compiled = {py.median_s / comp.median_s:,.0f}, "
        f"solve_ivp / compiled = {ivp.median_s / comp.median_s:,.0f}, "
        f"solve_ivp / python = {ivp.median_s / py.median_s:.2f}.",
        "",
        "Same run, metrics of each (compiled and python are identical bit for bit):",
        "",
        "| engine | e_max_rad | e_rms_rad | e_final_rad | energy_j |",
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
        "(the engine's fixed-step RK4 uses 16 per 1 ms sample, 192,000 per run).",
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
    ]
    if not batch:
        lines += ["(Batch not run: `--no-batch`.)", ""]
        return "\n".join(lines)
    lines += [
        f"## Batch: {batch['n_runs']}-run Monte Carlo (gain ±15 %, shift ±5 %, payload 0-45 kg)",
        "",
        "Compiled engine, 12 s runs, metrics only, on warm local pools (started and warmed before "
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
    ap.add_argument("--no-batch", action="store_true", help="skip the batch (report without it)")
    args = ap.parse_args()
    reps_fast, reps_ref, reps_ivp = (11, 1, 1) if args.quick else (101, 3, 3)
    n_batch = args.runs or (200 if args.quick else 1000)
    load_before = load_average()
    info = machine()
    cfg = fig3_config("arc", 25.0, profile="ideal")  # the ideal model (solve_ivp's plant)

    cfg_rig = fig3_config("arc", 25.0, profile="rig")

    warm_up()
    print("compiled engine, ideal and rig ...", flush=True)
    (times, r_comp, cpu), (times_rig, r_rig, cpu_rig) = repeat_interleaved(
        [lambda: simulate(cfg), lambda: simulate(cfg_rig)], reps_fast
    )
    comp = Timing("compiled (default)", times, metrics=r_comp.metrics, cpu_s=cpu)
    rig = Timing(
        "compiled, rig profile (same scenario)", times_rig, metrics=r_rig.metrics, cpu_s=cpu_rig
    )
    maps = (load_default_flowmap(),) * N_VALVES

    def kernel() -> None:
        consts, state = prepare_run(cfg, BoomParams(), maps)
        t0, c0 = time.perf_counter(), time.process_time()
        run_samples(consts, state, 0, consts.n_samples + 1)
        kernel_t.append(time.perf_counter() - t0)
        kernel_c.append(time.process_time() - c0)
        assert int(state.totals[TOTALS.i_log]) == consts.n_samples + 1

    kernel_t: list[float] = []
    kernel_c: list[float] = []
    repeat(kernel, reps_fast)
    kernel_only = Timing("compiled, kernel call only", kernel_t, cpu_s=kernel_c)
    print("uncompiled ...", flush=True)
    times, r_py, cpu = repeat(lambda: simulate(cfg, engine="python"), reps_ref)
    py = Timing("python (same kernels, uncompiled)", times, metrics=r_py.metrics, cpu_s=cpu)
    assert r_py.metrics == r_comp.metrics
    print("solve_ivp ...", flush=True)
    times, m_ivp, cpu = repeat(lambda: simulate_solve_ivp(cfg), reps_ivp)
    ivp = Timing("solve_ivp RK45 + ZOH", times, metrics=m_ivp, cpu_s=cpu)
    print("memory ...", flush=True)
    comp.peak_traced_mb = traced_peak_mb(lambda: simulate(cfg))
    py.peak_traced_mb = traced_peak_mb(
        lambda: simulate(cfg.replace(duration_s=2.0), engine="python")
    )
    ivp.peak_traced_mb = traced_peak_mb(lambda: simulate_solve_ivp(cfg.replace(duration_s=2.0)))
    print("compile and cache ...", flush=True)
    cache = compile_and_cache()
    print(f"batch of {n_batch} ...", flush=True)
    batch = batch_scaling(n_batch, seed=2026) if not args.no_batch else {}
    load_after = load_average()
    command = "python benchmarks/bench_core.py" + (" --quick" if args.quick else "")
    text = report(
        info, [comp, py, ivp], cache, batch, command, load_before, load_after, kernel_only, rig
    )
    write_own_section(args.out, text)
    print(text)


if __name__ == "__main__":
    main()
