"""Bounded load test of a real ``progvalve serve`` on loopback while two runs simulate.

Starts the service on a free loopback port with a temporary data dir and two worker
processes, stores two finished runs, times a short run, then queues as many long runs as keep
both workers busy through the load. While they run, ``--clients`` concurrent clients (asyncio
+ httpx, one keep-alive connection each) cycle through ``GET /api/health``, ``GET /api/runs``
(the list) and ``GET /api/runs/{id}`` (a run and a finished run) for ``--seconds`` seconds.
The test stops by itself: each client stops at the deadline or after ``--max-requests``
requests, and the whole load is cut by a hard timeout. Prints one JSON object: latency
percentiles (ms) overall and per endpoint, the request and error counts, the throughput, and
how many of the long runs were still running (two: both workers were busy to the end).

    python benchmarks/bench_load.py [--clients 50] [--seconds 30] [--rate 0] [--scene]
                                    [--code DIR]

``--code DIR`` serves with another checkout's code (e.g. an older commit), side by side
(:mod:`benchmarks.codes`); either code's kernels are compiled into a fresh cache first.

An error is any response other than 200 or any transport error (refused, reset, timeout).
The clients share one Python process with the measurement, so on a small machine their own
scheduling is part of the figures.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import gc
import json
import math
import os
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a script: the tests' server helper is importable
    sys.path.insert(0, str(REPO))
from benchmarks.codes import code_env, warm_cache  # noqa: E402
from tests.server.serverproc import ServerProcess  # noqa: E402

LONG_RUN = {"duration_s": 600.0, "log_every": 100}
"""The longest run the API takes: about 2 min of wall time on the uncompiled engine, about a
second on the compiled one. As many are queued as keep both workers busy through the load
(:func:`long_runs_needed`, from the wall time of one); the rest are cancelled at the end.
They log every 100th sample, so that tens of them fit in the store's quota (each simulates
all 600,000 samples all the same)."""
MIN_LONG = 6
PROBE_S = 12.0
"""Duration of the run timed to size the long runs' queue."""


def percentile(values: list[float], q: float) -> float:
    """Nearest-rank percentile ``q`` (0-100) of ``values``."""
    if not values:
        return float("nan")
    ordered = sorted(values)
    k = min(len(ordered) - 1, max(0, round(q / 100.0 * (len(ordered) - 1))))
    return ordered[k]


@dataclass
class LoadResult:
    """Latencies (ms) by endpoint, errors, and the wall time of the load."""

    latency_ms: dict[str, list[float]] = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)
    wall_s: float = 0.0

    @property
    def n_requests(self) -> int:
        return sum(len(v) for v in self.latency_ms.values()) + len(self.errors)

    def summary(self) -> dict[str, Any]:
        every = [v for values in self.latency_ms.values() for v in values]

        def stats(values: list[float]) -> dict[str, Any]:
            return {
                "n": len(values),
                "p50_ms": round(percentile(values, 50), 2),
                "p90_ms": round(percentile(values, 90), 2),
                "p99_ms": round(percentile(values, 99), 2),
                "max_ms": round(max(values), 2) if values else None,
            }

        return {
            "requests": self.n_requests,
            "errors": len(self.errors),
            "error_examples": self.errors[:5],
            "wall_s": round(self.wall_s, 2),
            "throughput_rps": round(self.n_requests / self.wall_s, 1) if self.wall_s else None,
            "all": stats(every),
            "by_endpoint": {k: stats(v) for k, v in sorted(self.latency_ms.items())},
        }


async def run_load(
    url: str,
    run_ids: list[str],
    *,
    clients: int,
    seconds: float,
    max_requests: int = 100_000,
    rate_hz: float = 0.0,
    timeout_s: float = 10.0,
) -> LoadResult:
    """``clients`` concurrent clients for ``seconds`` against health, list and get.

    ``rate_hz`` > 0 paces each client to that many requests per second (a dashboard polling);
    0 sends the next request as soon as the last one is answered (a closed loop, which
    measures the saturated server: its latency is then mostly queueing, clients/throughput).
    The clock starts once every client has connected and had one answer.
    """
    paths = [
        ("health", "/api/health"),
        ("list", "/api/runs?limit=20"),
        *(("get", f"/api/runs/{rid}") for rid in run_ids),
    ]
    result = LoadResult(latency_ms={name: [] for name, _ in paths})
    ready = 0
    go = asyncio.Event()
    t_start = deadline = 0.0

    async def client(k: int) -> None:
        nonlocal ready, t_start, deadline
        limits = httpx.Limits(max_connections=1, max_keepalive_connections=1)
        async with httpx.AsyncClient(base_url=url, timeout=timeout_s, limits=limits) as http:
            # connected and answered once before the clock starts: setting up 50 clients
            # takes the load generator itself about a second, which is not the server's
            with contextlib.suppress(httpx.HTTPError):
                await http.get(paths[0][1])
            ready += 1
            if ready == clients:
                t_start = time.monotonic()
                deadline = t_start + seconds
                go.set()
            await go.wait()
            t_next = time.monotonic() + (k / clients / rate_hz if rate_hz > 0 else 0.0)
            for i in range(max_requests):
                if rate_hz > 0:
                    await asyncio.sleep(max(0.0, t_next - time.monotonic()))
                    t_next += 1.0 / rate_hz
                if time.monotonic() >= deadline:
                    return
                name, path = paths[(i + k) % len(paths)]
                t0 = time.perf_counter()
                try:
                    r = await http.get(path)
                except httpx.HTTPError as exc:
                    result.errors.append(f"{path}: {type(exc).__name__}: {exc}")
                    continue
                ms = (time.perf_counter() - t0) * 1e3
                if r.status_code != 200:
                    result.errors.append(f"{path}: HTTP {r.status_code} {r.text[:200]}")
                else:
                    result.latency_ms[name].append(ms)

    hard_limit = seconds + timeout_s + 30.0
    # The clients' own garbage collection is off while they run: 50 httpx clients make
    # enough objects for collections of about 100 ms in this process, which every request in
    # flight would count as the server's latency (the server collects as it always does).
    gc.disable()
    try:
        await asyncio.wait_for(asyncio.gather(*(client(k) for k in range(clients))), hard_limit)
    finally:
        gc.enable()
    result.wall_s = time.monotonic() - t_start
    return result


def wait_status(http: httpx.Client, run_id: str, wanted: set[str], timeout_s: float) -> str:
    deadline = time.monotonic() + timeout_s
    while True:
        status = str(http.get(f"/api/runs/{run_id}").json()["status"])
        if status in wanted:
            return status
        if time.monotonic() > deadline:
            raise TimeoutError(f"run {run_id} still {status}")
        time.sleep(0.02)


@contextlib.contextmanager
def server(
    data_dir: Path, *, scene: bool, workers: int = 2, code: Path = REPO, cache: Path | None = None
) -> Iterator[str]:
    """A ``progvalve serve`` subprocess (of the checkout ``code``, its kernels compiled in
    ``cache`` first, so that the load meets a warm service) on a free loopback port; yields
    its URL."""
    cache = cache or data_dir.parent / "kernel-cache"
    warm_cache(code, cache)
    env = code_env(
        code,
        cache,
        PROGVALVE_WORKERS=str(workers),
        PROGVALVE_SCENE="true" if scene else "false",
    )
    proc = ServerProcess(data_dir, data_dir.parent / "server.log", env=env, cwd=code)
    try:
        proc.wait_healthy()
        yield proc.url
    finally:
        proc.stop()


def long_runs_needed(run_wall_s: float, seconds: float, workers: int = 2) -> int:
    """Long runs to queue so that ``workers`` stay busy for the load's ``seconds`` (and some),
    at ``run_wall_s`` each, with half as many again for runs slowed by the load."""
    return max(MIN_LONG, math.ceil(1.5 * workers * (seconds + 10.0) / max(run_wall_s, 0.05)))


def measure(
    url: str,
    *,
    clients: int,
    seconds: float,
    max_requests: int = 100_000,
    rate_hz: float = 0.0,
) -> dict[str, Any]:
    """Seed two finished runs, queue as many long runs as keep the workers busy through the
    load (:func:`long_runs_needed`), load the API while they run."""
    with httpx.Client(base_url=url, timeout=30.0) as http:
        finished = [http.post("/api/runs", json={"duration_s": 1.0}).json()["id"] for _ in "ab"]
        for rid in finished:
            wait_status(http, rid, {"done"}, 120)
        # a run of a fiftieth of the long one's duration, timed, tells how long one takes
        probe = http.post("/api/runs", json={**LONG_RUN, "duration_s": PROBE_S}).json()["id"]
        wait_status(http, probe, {"done"}, 600)
        probe_wall_s = float(http.get(f"/api/runs/{probe}").json()["wall_s"])
        run_wall_s = probe_wall_s * float(LONG_RUN["duration_s"]) / PROBE_S
        n_long = long_runs_needed(run_wall_s, seconds)
        busy = []
        for _ in range(n_long):
            r = http.post("/api/runs", json=LONG_RUN)
            if r.status_code != 202:
                raise RuntimeError(f"long run {len(busy) + 1} of {n_long} refused: {r.text}")
            busy.append(r.json()["id"])
        for rid in busy[:2]:
            wait_status(http, rid, {"running"}, 60)
        try:
            result = asyncio.run(
                run_load(
                    url,
                    [busy[0], finished[0]],  # a run running at the start, a finished one
                    clients=clients,
                    seconds=seconds,
                    max_requests=max_requests,
                    rate_hz=rate_hz,
                )
            )
            states = [http.get(f"/api/runs/{rid}").json()["status"] for rid in busy]
        finally:
            for rid in busy:
                http.post(f"/api/runs/{rid}/cancel")
        queued = ", ".join(f"{k} {states.count(k)}" for k in ("done", "running", "queued"))
        print(
            f"{n_long} long runs of about {run_wall_s:.2f} s each queued; at the end: {queued}",
            file=sys.stderr,
        )
    return {
        "clients": clients,
        "seconds": seconds,
        "rate_hz_per_client": rate_hz or "closed loop",
        **result.summary(),
        "long_run_wall_s": round(run_wall_s, 2),
        "long_runs_queued": n_long,
        "runs_running_at_the_end": states.count("running"),
        "long_runs_done_during_the_load": states.count("done"),
        "cpu_count": os.cpu_count(),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clients", type=int, default=50)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--max-requests", type=int, default=100_000, help="per client")
    ap.add_argument(
        "--rate", type=float, default=0.0, help="requests/s per client (0: closed loop)"
    )
    ap.add_argument("--scene", action="store_true", help="with the 3D scene on (default off)")
    ap.add_argument(
        "--code", type=Path, default=REPO, help="checkout whose code serves (before/after)"
    )
    ap.add_argument(
        "--cache-dir",
        type=Path,
        default=None,
        help="kernel cache to compile into first and serve from (default: a fresh one)",
    )
    args = ap.parse_args()
    with (
        tempfile.TemporaryDirectory() as tmp,
        server(
            Path(tmp) / "store", scene=args.scene, code=args.code.resolve(), cache=args.cache_dir
        ) as url,
    ):
        time.sleep(2.0)  # let the pre-started workers finish importing
        out = measure(
            url,
            clients=args.clients,
            seconds=args.seconds,
            max_requests=args.max_requests,
            rate_hz=args.rate,
        )
    out["scene"] = args.scene
    print(json.dumps(out, indent=2))
    return 0 if out["errors"] == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
