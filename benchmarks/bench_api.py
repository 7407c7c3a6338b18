"""API latency under load and the wall time of one run, against a real ``progvalve serve``.

Starts the service on a free loopback port with a temporary data dir (two worker processes),
starts two long simulations, and while both run sends a bounded number of requests from 20
concurrent clients (asyncio + httpx, one connection each), half ``GET /api/runs/{id}`` (a
running run) and half ``GET /api/flowmaps``. Before that it measures the wall time from
``POST /api/runs`` to ``done`` for the 12 s reference run alone, and the same request load with
idle workers for comparison. Prints one JSON object.

    python benchmarks/bench_api.py [--clients 20] [--requests 100]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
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


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    k = min(len(ordered) - 1, max(0, round(q / 100.0 * (len(ordered) - 1))))
    return ordered[k]


def wait_status(
    http: httpx.Client, run_id: str, wanted: set[str], timeout_s: float
) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        run: dict[str, Any] = http.get(f"/api/runs/{run_id}").json()
        if run["status"] in wanted:
            return run
        if time.monotonic() > deadline:
            raise TimeoutError(f"run {run_id} still {run['status']}")
        time.sleep(0.01)


async def load(url: str, run_id: str, clients: int, requests: int) -> dict[str, list[float]]:
    """``clients`` concurrent clients, ``requests`` requests each; latencies in ms by path."""
    out: dict[str, list[float]] = {"run": [], "flowmaps": []}

    async def client(k: int) -> None:
        async with httpx.AsyncClient(base_url=url, timeout=30.0) as http:
            for i in range(requests):
                key, path = (
                    ("run", f"/api/runs/{run_id}")
                    if (i + k) % 2 == 0
                    else ("flowmaps", "/api/flowmaps")
                )
                t0 = time.perf_counter()
                r = await http.get(path)
                out[key].append((time.perf_counter() - t0) * 1e3)
                r.raise_for_status()

    await asyncio.wait_for(asyncio.gather(*(client(k) for k in range(clients))), timeout=300)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clients", type=int, default=20)
    ap.add_argument("--requests", type=int, default=100, help="requests per client")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "server.log"
        proc = ServerProcess(Path(tmp) / "store", log, env=server_env(PROGVALVE_WORKERS="2"))
        url = proc.url
        try:
            proc.wait_healthy()
            http = httpx.Client(base_url=url, timeout=30.0)
            time.sleep(2.0)  # let the pre-started workers finish importing

            # the 12 s reference run, alone: POST → done
            t0 = time.perf_counter()
            rid = http.post("/api/runs", json={}).json()["id"]
            done = wait_status(http, rid, {"done", "failed", "cancelled"}, 120)
            post_to_done_s = time.perf_counter() - t0
            assert done["status"] == "done", done

            # the same load with idle workers, for comparison
            idle = asyncio.run(load(url, rid, args.clients, args.requests))

            # two long simulations keep both workers busy during the load
            busy = [http.post("/api/runs", json={"duration_s": 600}).json()["id"] for _ in range(2)]
            for b in busy:
                wait_status(http, b, {"running"}, 60)
            t_load = time.perf_counter()
            lat = asyncio.run(load(url, busy[0], args.clients, args.requests))
            load_s = time.perf_counter() - t_load
            still = [http.get(f"/api/runs/{b}").json()["status"] for b in busy]
            for b in busy:
                http.post(f"/api/runs/{b}/cancel")
            http.close()
        finally:
            proc.stop()
    n = sum(len(v) for v in lat.values())
    result = {
        "clients": args.clients,
        "requests": n,
        "load_wall_s": round(load_s, 2),
        "throughput_rps": round(n / load_s, 1),
        "simulations_running_during_load": still,
        "get_run_ms": {
            "p50": round(statistics.median(lat["run"]), 2),
            "p99": round(percentile(lat["run"], 99), 2),
        },
        "get_flowmaps_ms": {
            "p50": round(statistics.median(lat["flowmaps"]), 2),
            "p99": round(percentile(lat["flowmaps"], 99), 2),
        },
        "idle_workers": {
            "get_run_ms": {
                "p50": round(statistics.median(idle["run"]), 2),
                "p99": round(percentile(idle["run"], 99), 2),
            },
            "get_flowmaps_ms": {
                "p50": round(statistics.median(idle["flowmaps"]), 2),
                "p99": round(percentile(idle["flowmaps"], 99), 2),
            },
        },
        "run_12s_post_to_done_s": round(post_to_done_s, 3),
        "run_12s_worker_wall_s": round(done["wall_s"], 3),
        "cpu_count": os.cpu_count(),
    }
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
