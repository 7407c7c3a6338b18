"""Service benchmarks: one run's POST → ``end`` event, a batch through the REST API, and a
1000-run Monte Carlo on ``progvalve.batch`` with 1 and 2 workers; each beside the same
figures of another checkout (``--base DIR``) measured in the same session.

1. **POST → end** of the 12 s reference run (all defaults: the rig profile) through a real
   ``progvalve serve`` with two warm workers: the clock starts before ``POST /api/runs`` and
   stops when the run's ``end`` event arrives on ``GET /api/runs/{id}/events`` (read from the
   stream, not by polling). Median and quartiles over ``--reps`` runs, after warm-up runs.
2. **Batch** through the REST API on the same server (2 workers, series stored):
   ``POST /api/batches`` of ``--batch-runs`` 12 s runs (payload × seed sweep), until the batch
   is done (the list ``GET /api/batches`` polled every 50 ms). Runs/s = runs / that wall time, per
   round; the CPU time per run of the API process and of the workers (psutil).
3. **Monte Carlo**: 1000 runs with :func:`progvalve.batch.run_batch` (metrics only) on warm
   local pools of 1 and 2 workers, in a process of each code, all of them in turns every
   round; the ratio of the medians and of each round. Beside it the machine's own 1 → 2
   scaling: the same runs split over two independent processes (plain ``simulate`` loops)
   against one.

Every code uses a kernel cache of its own, compiled before anything is timed. Each round
serves every code once, in turns (the order alternates). The load average is printed before
and after: the machine is shared with other work, so compare medians and ratios.

    python benchmarks/bench_service.py [--reps 21] [--rounds 2] [--batch-runs 200]
                                       [--base DIR] [--skip-monte-carlo]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a script: the tests' server helper is importable
    sys.path.insert(0, str(REPO))
from benchmarks.codes import code_env, warm_cache  # noqa: E402
from tests.server.serverproc import ServerProcess  # noqa: E402

N_MONTE_CARLO = 1000
PAYLOADS_KG = [0.0, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 40.0, 45.0]

MONTE_CARLO_SCRIPT = """\
import json, sys, time
from progvalve.batch import LocalExecutor, monte_carlo_configs, run_batch

def main():
    cfgs = monte_carlo_configs(int(sys.argv[1]), seed=0)
    pools = {w: LocalExecutor(w) for w in (1, 2)}
    for w, ex in pools.items():  # started and warm before any clock starts
        run_batch(cfgs[: 2 * w], executor=ex)
    print("ready", flush=True)
    last = {}
    for line in sys.stdin:  # one batch on the pool of that many workers per line
        w = int(line)
        t0 = time.perf_counter()
        last[w] = [r.metrics for r in run_batch(cfgs, executor=pools[w])]
        print(json.dumps({"wall_s": time.perf_counter() - t0}), flush=True)
    print(json.dumps({"metrics_identical": last.get(1) == last.get(2)}), flush=True)
    for ex in pools.values():
        ex.close()

if __name__ == "__main__":
    main()
"""
"""A process of one code with warm pools of 1 and 2 workers, running the Monte Carlo on the
pool each line of its input names."""

CONTROL_SCRIPT = """\
import json, sys, time
from progvalve.batch import monte_carlo_configs
from progvalve.sim import simulate, warm_up

n, part, parts = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
warm_up()
cfgs = monte_carlo_configs(n, seed=0)[part::parts]
print("ready", flush=True)
sys.stdin.readline()
t0 = time.perf_counter()
for c in cfgs:
    simulate(c)
print(json.dumps({"wall_s": time.perf_counter() - t0, "runs": len(cfgs)}), flush=True)
"""


def quartiles(values: list[float]) -> dict[str, float]:
    q = statistics.quantiles(values, n=4) if len(values) >= 2 else [values[0]] * 3
    return {"p25": q[0], "median": statistics.median(values), "p75": q[2], "n": len(values)}


def post_to_end_s(http: httpx.Client) -> tuple[float, dict[str, Any]]:
    """Seconds from the POST of the 12 s reference run to its ``end`` event."""
    t0 = time.perf_counter()
    rid = http.post("/api/runs", json={}).raise_for_status().json()["id"]
    kind = ""
    with http.stream("GET", f"/api/runs/{rid}/events") as r:
        for line in r.iter_lines():
            if line.startswith("event:"):
                kind = line[6:].strip()
            elif line.startswith("data:") and kind == "end":
                wall = time.perf_counter() - t0
                end: dict[str, Any] = json.loads(line[5:])
                return wall, end
    raise RuntimeError(f"the stream of {rid} closed without an end event")


def batch_wall_s(http: httpx.Client, n_runs: int, seed0: int) -> tuple[float, dict[str, int]]:
    """Seconds from ``POST /api/batches`` of ``n_runs`` runs until the batch is done."""
    seeds = list(range(seed0, seed0 + n_runs // len(PAYLOADS_KG)))
    body = {"base": {}, "sweep": {"payload_kg": PAYLOADS_KG, "seed": seeds}}
    t0 = time.perf_counter()
    r = http.post("/api/batches", json=body)
    r.raise_for_status()
    batch_id = r.json()["id"]
    while True:
        rows = http.get("/api/batches").json()
        row = next(b for b in rows if b["id"] == batch_id)
        if row["status"] == "done":
            return time.perf_counter() - t0, row["counts"]
        time.sleep(0.05)


def cpu_s(pid: int) -> dict[str, float]:
    """CPU seconds (user + system) of the server process and of its child processes."""
    try:
        import psutil  # type: ignore[import-untyped]
    except ImportError:  # the CPU accounting is optional
        return {}
    parent = psutil.Process(pid)
    out = {"api": sum(parent.cpu_times()[:2])}
    out["workers"] = sum(sum(c.cpu_times()[:2]) for c in parent.children(recursive=True))
    return out


def service_round(
    code: Path, cache: Path, reps: int, n_runs: int, seed0: int, niceness: int
) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        env = code_env(
            code,
            cache,
            PROGVALVE_WORKERS="2",
            PROGVALVE_MAX_QUEUED="100000",
            PROGVALVE_WORKER_NICENESS=str(niceness),
        )
        proc = ServerProcess(Path(tmp) / "store", Path(tmp) / "server.log", env=env, cwd=code)
        try:
            proc.wait_healthy()
            with httpx.Client(base_url=proc.url, timeout=120.0) as http:
                for _ in range(6):  # both workers warm: kernels loaded, first runs done
                    post_to_end_s(http)
                walls, worker_s = [], []
                for _ in range(reps):
                    wall, end = post_to_end_s(http)
                    assert end["status"] == "done", end
                    walls.append(wall)
                    worker_s.append(float(http.get(f"/api/runs/{end['id']}").json()["wall_s"]))
                cpu0 = cpu_s(proc.proc.pid)
                wall, counts = batch_wall_s(http, n_runs, seed0)
                cpu1 = cpu_s(proc.proc.pid)
                assert counts["done"] == n_runs, counts
        finally:
            proc.stop()
    cpu_ms = {k: (cpu1[k] - cpu0[k]) / n_runs * 1e3 for k in cpu0}
    return {
        "post_to_end_ms": [w * 1e3 for w in walls],
        "worker_wall_ms": [w * 1e3 for w in worker_s],
        "batch_wall_s": wall,
        "batch_runs_per_s": n_runs / wall,
        "batch_cpu_ms_per_run": cpu_ms,
    }


def monte_carlo(
    codes: dict[str, Path], caches: dict[str, Path], rounds: int
) -> dict[str, dict[str, Any]]:
    """The Monte Carlo on pools of 1 and 2 workers of every code, all kept warm in a process
    per code and run in turns (code after code, pool after pool, every round), so that the
    machine's load changes all of them alike."""
    procs = {}
    for name, code in codes.items():
        p = subprocess.Popen(
            [sys.executable, "-c", MONTE_CARLO_SCRIPT, str(N_MONTE_CARLO)],
            env=code_env(code, caches[name]),
            cwd=code,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert p.stdout is not None and p.stdout.readline().strip() == "ready"
        procs[name] = p
    walls: dict[str, dict[int, list[float]]] = {name: {1: [], 2: []} for name in codes}
    for k in range(rounds):
        order = list(procs) if k % 2 == 0 else list(reversed(procs))
        for name in order:
            p = procs[name]
            assert p.stdin is not None and p.stdout is not None
            for w in (1, 2):
                p.stdin.write(f"{w}\n")
                p.stdin.flush()
                walls[name][w].append(float(json.loads(p.stdout.readline())["wall_s"]))
    out: dict[str, dict[str, Any]] = {}
    for name, p in procs.items():
        assert p.stdin is not None and p.stdout is not None
        p.stdin.close()
        identical = json.loads(p.stdout.readline())["metrics_identical"]
        p.wait(timeout=120)
        w = walls[name]
        med = {n: statistics.median(v) for n, v in w.items()}
        out[name] = {
            "wall_s": w,
            "ratio_per_round": [a / b for a, b in zip(w[1], w[2], strict=True)],
            "runs_per_s_median": {n: N_MONTE_CARLO / m for n, m in med.items()},
            "scaling_1_to_2": med[1] / med[2],
            "metrics_identical": identical,
        }
    return out


def control(code: Path, cache: Path, rounds: int) -> dict[str, Any]:
    """The same 1000 runs in one plain process against two side by side (no pool)."""
    walls: dict[int, list[float]] = {1: [], 2: []}
    for _ in range(rounds):
        for parts in (1, 2):
            procs = [
                subprocess.Popen(
                    [sys.executable, "-c", CONTROL_SCRIPT, str(N_MONTE_CARLO), str(i), str(parts)],
                    env=code_env(code, cache),
                    cwd=code,
                    stdin=subprocess.PIPE,
                    stdout=subprocess.PIPE,
                    text=True,
                )
                for i in range(parts)
            ]
            for p in procs:
                assert p.stdout is not None and p.stdout.readline().strip() == "ready"
            t0 = time.perf_counter()
            for p in procs:
                assert p.stdin is not None
                p.stdin.write("go\n")
                p.stdin.flush()
            for p in procs:
                assert p.stdout is not None
                p.stdout.readline()
                p.wait(timeout=600)
            walls[parts].append(time.perf_counter() - t0)
    med = {w: statistics.median(v) for w, v in walls.items()}
    return {
        "wall_s": walls,
        "runs_per_s_median": {w: N_MONTE_CARLO / m for w, m in med.items()},
        "scaling_1_to_2": med[1] / med[2],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=21, help="POST → end repetitions")
    ap.add_argument("--rounds", type=int, default=2, help="rounds of each code")
    ap.add_argument("--batch-runs", type=int, default=200, help="runs of the batch")
    ap.add_argument("--base", type=Path, default=None, help="checkout to compare with")
    ap.add_argument(
        "--caches",
        type=Path,
        default=None,
        help="directory of the codes' kernel caches (DIR/base, DIR/this), kept between runs",
    )
    ap.add_argument("--skip-service", action="store_true")
    ap.add_argument("--skip-monte-carlo", action="store_true")
    ap.add_argument(
        "--worker-niceness",
        type=int,
        default=10,
        help="niceness of the service's workers (the setting's default is 10)",
    )
    args = ap.parse_args()
    codes = {"this": REPO} if args.base is None else {"base": args.base.resolve(), "this": REPO}
    load_before = os.getloadavg()
    out: dict[str, Any] = {"worker_niceness": args.worker_niceness, "codes": {}}
    with tempfile.TemporaryDirectory() as tmp_caches:
        caches = args.caches or Path(tmp_caches)
        cache = {name: caches / name for name in codes}
        for name, code in codes.items():
            warm_cache(code, cache[name])
        results: dict[str, dict[str, Any]] = {name: {"service": []} for name in codes}
        if not args.skip_service:
            for k in range(args.rounds):
                order = list(codes) if k % 2 == 0 else list(reversed(codes))
                for name in order:
                    row = service_round(
                        codes[name],
                        cache[name],
                        args.reps if k == 0 else max(1, args.reps // 3),
                        args.batch_runs,
                        1000 * (k + 1),
                        args.worker_niceness,
                    )
                    results[name]["service"].append(row)
                    print(
                        f"round {k + 1} {name}: {row['batch_runs_per_s']:.1f} runs/s",
                        file=sys.stderr,
                        flush=True,
                    )
        if not args.skip_monte_carlo:
            for name, mc in monte_carlo(codes, cache, args.rounds).items():
                results[name]["monte_carlo"] = mc
                print(f"monte carlo {name}: {mc}", file=sys.stderr)
            results["machine_control"] = {"control": control(REPO, cache["this"], args.rounds)}
    for name, res in results.items():
        rows = res.get("service") or []
        if rows:
            posts = [w for r in rows for w in r["post_to_end_ms"]]
            res["summary"] = {
                "post_to_end_ms": quartiles(posts),
                "worker_wall_ms": quartiles([w for r in rows for w in r["worker_wall_ms"]]),
                "batch_runs_per_s": [r["batch_runs_per_s"] for r in rows],
                "batch_runs_per_s_median": statistics.median(r["batch_runs_per_s"] for r in rows),
                "batch_cpu_ms_per_run_median": {
                    k: statistics.median(r["batch_cpu_ms_per_run"][k] for r in rows)
                    for k in rows[0]["batch_cpu_ms_per_run"]
                },
            }
        out["codes"][name] = res
    out["machine"] = {
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "load_average_before": [round(x, 2) for x in load_before],
        "load_average_after": [round(x, 2) for x in os.getloadavg()],
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
