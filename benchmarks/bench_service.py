"""Service benchmarks: one run's POST → ``end`` event, a 1000-run batch through the REST
API, and a 1000-run Monte Carlo on ``progvalve.batch`` with 1 and 2 workers.

1. **POST → end** of the 12 s reference run (all defaults: the rig profile) through a real
   ``progvalve serve``
   with two warm workers: the clock starts before ``POST /api/runs`` and stops when the
   run's ``end`` event arrives on ``GET /api/runs/{id}/events`` (read from the stream, not by
   polling). Median and quartiles over ``--reps`` runs, after warm-up runs.
2. **1000-run batch** through the REST API on the same server (2 workers, series stored):
   ``POST /api/batches`` of 1000 12 s runs (payload × seed sweep), until the batch is done
   (``GET /api/batches`` polled every 50 ms). Runs/s = 1000 / that wall time, per round.
3. **1000-run Monte Carlo** with :func:`progvalve.batch.run_batch` (metrics only) on warm
   local pools of 1 and 2 workers, rounds alternating; the ratio of the medians.

The load average of the machine is printed before and after: it is shared with other work,
so compare medians and ratios.

    python benchmarks/bench_service.py [--reps 21] [--rounds 3]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a script: the tests' server helper is importable
    sys.path.insert(0, str(REPO))
from tests.server.serverproc import ServerProcess, server_env  # noqa: E402

N_BATCH = 1000
PAYLOADS_KG = [0.0, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 40.0, 45.0]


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


def batch_wall_s(http: httpx.Client, seed0: int) -> tuple[float, dict[str, int]]:
    """Seconds from ``POST /api/batches`` of 1000 runs until the batch is done."""
    seeds = list(range(seed0, seed0 + N_BATCH // len(PAYLOADS_KG)))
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


def service(reps: int, rounds: int, niceness: int) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "server.log"
        env = server_env(
            PROGVALVE_WORKERS="2",
            PROGVALVE_MAX_QUEUED="100000",
            PROGVALVE_WORKER_NICENESS=str(niceness),
        )
        proc = ServerProcess(Path(tmp) / "store", log, env=env)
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
                    run = http.get(f"/api/runs/{end['id']}").json()
                    worker_s.append(float(run["wall_s"]))
                batches = []
                cpu0 = cpu_s(proc.proc.pid)
                for k in range(rounds):
                    wall, counts = batch_wall_s(http, 1000 * (k + 1))
                    assert counts["done"] == N_BATCH, counts
                    batches.append(wall)
                cpu1 = cpu_s(proc.proc.pid)
        finally:
            proc.stop()
    n_runs = rounds * N_BATCH
    cpu_ms = {k: (cpu1[k] - cpu0[k]) / n_runs * 1e3 for k in cpu0}
    return {
        "post_to_end_ms": {k: v * 1e3 if k != "n" else v for k, v in quartiles(walls).items()},
        "worker_wall_ms": {k: v * 1e3 if k != "n" else v for k, v in quartiles(worker_s).items()},
        "batch_wall_s": batches,
        "batch_runs_per_s": [N_BATCH / w for w in batches],
        "batch_cpu_ms_per_run": cpu_ms,
        # what two idle cores would allow: API and workers share them, two workers at most
        "batch_cpu_bound_runs_per_s": (
            min(2e3 / (cpu_ms["api"] + cpu_ms["workers"]), 2e3 / cpu_ms["workers"])
            if cpu_ms
            else None
        ),
    }


def monte_carlo(rounds: int) -> dict[str, Any]:
    from benchmarks.pools import alternate_pools
    from progvalve.batch import LocalExecutor, monte_carlo_configs, run_batch

    cfgs = monte_carlo_configs(N_BATCH, seed=0)

    def warm(w: int, ex: LocalExecutor) -> None:  # start and warm every worker
        list(ex.map(_noop, list(range(4 * w))))
        run_batch(cfgs[: 2 * w], executor=ex)

    walls, last = alternate_pools(cfgs, rounds, warm)
    metrics = {w: [r.metrics for r in res] for w, res in last.items()}
    med = {w: statistics.median(v) for w, v in walls.items()}
    return {
        "wall_s": walls,
        "runs_per_s_median": {w: N_BATCH / m for w, m in med.items()},
        "scaling_1_to_2": med[1] / med[2],
        "metrics_identical": metrics[1] == metrics[2],
    }


def _noop(x: int) -> int:
    return x


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=21, help="POST → end repetitions")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of each 1000-run batch")
    ap.add_argument("--skip-monte-carlo", action="store_true")
    ap.add_argument(
        "--worker-niceness",
        type=int,
        default=10,
        help="niceness of the service's workers (the setting's default is 10)",
    )
    args = ap.parse_args()
    load_before = os.getloadavg()
    out: dict[str, Any] = {
        "worker_niceness": args.worker_niceness,
        "service": service(args.reps, args.rounds, args.worker_niceness),
    }
    if not args.skip_monte_carlo:
        out["monte_carlo"] = monte_carlo(args.rounds)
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
