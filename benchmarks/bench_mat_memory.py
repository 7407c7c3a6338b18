"""Peak memory of the API process while two clients export a 600 s run as a MAT-file, and the
cost bound of a run config.

Simulates one 600 s run (the longest the API accepts), stores it as a finished run in a fresh
data dir, starts ``progvalve serve`` on it and sends ``--clients`` concurrent
``GET /api/runs/{id}/series.mat`` (every series, every sample), each read to the end; a
client refused with 503 waits ``Retry-After`` and asks again. The server's resident set size
(its worker processes left out) is sampled every 10 ms. Each MAT-file is checked with
``scipy.io.loadmat`` against the stored series. Then it posts the config of
``{"duration_s": 600, "dt_control_s": 1e-4, "log_every": 1}`` (210 M logged values) and
reports the answer and its time: the bound refuses it before 202, where the code before it
accepted it (its run then took GBs; it is cancelled at once here). Prints one JSON object.

    python benchmarks/bench_mat_memory.py [--clients 2] [--reps 3] [--code DIR]

``--code DIR`` serves with the code of another checkout (e.g. ``git worktree add --detach
DIR main``), to measure before and after side by side.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import psutil
import scipy.io

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a script: the other benchmark's helpers are importable
    sys.path.insert(0, str(REPO))
from benchmarks.bench_series_memory import (  # noqa: E402
    PREPARE,
    RUN_ID,
    code_env,
    serve,
    simulate_series,
)

HEAVY = {"duration_s": 600, "dt_control_s": 1e-4, "log_every": 1}


def one_round(
    url: str, proc: psutil.Process, clients: int, stored: dict[str, np.ndarray]
) -> dict[str, Any]:
    with httpx.Client(base_url=url, timeout=600) as http:
        assert http.get("/api/runs", params={"limit": 1}).status_code == 200
    time.sleep(1.0)
    baseline = proc.memory_info().rss
    peak = baseline
    stop = threading.Event()

    def sample() -> None:
        nonlocal peak
        while not stop.is_set():
            with contextlib.suppress(psutil.Error):
                peak = max(peak, proc.memory_info().rss)
            time.sleep(0.01)

    results: list[dict[str, Any]] = []
    lock = threading.Lock()

    def client() -> None:
        refused = 0
        t0 = time.perf_counter()
        with httpx.Client(base_url=url, timeout=600) as http:
            while True:
                body = bytearray()
                with http.stream("GET", f"/api/runs/{RUN_ID}/series.mat") as r:
                    if r.status_code == 503:
                        refused += 1
                        r.read()
                        time.sleep(float(r.headers.get("retry-after", "1")))
                        continue
                    for chunk in r.iter_bytes():
                        body += chunk
                    status = r.status_code
                break
        wall = time.perf_counter() - t0
        equal = False
        if status == 200:
            mat = scipy.io.loadmat(io.BytesIO(bytes(body)))
            equal = all(np.array_equal(mat[k][:, 0], v) for k, v in stored.items())
        with lock:
            results.append(
                {
                    "status": status,
                    "bytes": len(body),
                    "equal": equal,
                    "refused": refused,
                    "wall_s": wall,
                }
            )

    sampler = threading.Thread(target=sample)
    sampler.start()
    threads = [threading.Thread(target=client) for _ in range(clients)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    time.sleep(3.0)
    after = proc.memory_info().rss
    stop.set()
    sampler.join()
    mb = 1024 * 1024
    return {
        "baseline_rss_mb": round(baseline / mb, 1),
        "peak_rss_mb": round(peak / mb, 1),
        "rise_mb": round((peak - baseline) / mb, 1),
        "after_rss_mb": round(after / mb, 1),
        "wall_s": round(wall, 2),
        "statuses": sorted(r["status"] for r in results),
        "equal_to_stored": all(r["equal"] for r in results),
        "mat_mb": sorted({round(r["bytes"] / mb, 1) for r in results}),
        "refused_503": sum(r["refused"] for r in results),
    }


def cost_bound(url: str) -> dict[str, Any]:
    with httpx.Client(base_url=url, timeout=120) as http:
        t0 = time.perf_counter()
        r = http.post("/api/runs", json=HEAVY)
        answer_s = time.perf_counter() - t0
        out: dict[str, Any] = {"status": r.status_code, "answer_ms": round(answer_s * 1e3, 1)}
        if r.status_code == 202:  # the old code: stop the run before it takes GBs
            http.post(f"/api/runs/{r.json()['id']}/cancel")
        else:
            out["detail"] = r.json()["detail"][0]["msg"]
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clients", type=int, default=2)
    ap.add_argument("--reps", type=int, default=3, help="rounds on one server (median)")
    ap.add_argument("--code", type=Path, default=REPO, help="checkout whose code serves")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        npz = Path(tmp) / "series600.npz"
        simulate_series(npz)
        with np.load(npz) as z:
            stored = {k: z[k] for k in z.files}
        data_dir = Path(tmp) / "store"
        data_dir.mkdir()
        prep = subprocess.run(
            [
                sys.executable,
                "-c",
                PREPARE,
                f"sqlite:///{data_dir / 'progvalve.sqlite3'}",
                str(npz),
                RUN_ID,
            ],
            cwd=args.code,
            env=code_env(args.code),
            capture_output=True,
            text=True,
            check=True,
        )
        n_rows, blob_bytes = (int(v) for v in prep.stdout.split())
        with serve(args.code.resolve(), data_dir) as (url, proc):
            rounds = [one_round(url, proc, args.clients, stored) for _ in range(args.reps)]
            bound = cost_bound(url)
    out = {
        "code": str(args.code),
        "clients": args.clients,
        "series": len(stored),
        "series_rows": n_rows,
        "stored_blob_mb": round(blob_bytes / 1024 / 1024, 1),
        "median_rise_mb": statistics.median(r["rise_mb"] for r in rounds),
        "median_peak_rss_mb": statistics.median(r["peak_rss_mb"] for r in rounds),
        "median_baseline_rss_mb": statistics.median(r["baseline_rss_mb"] for r in rounds),
        "median_wall_s": statistics.median(r["wall_s"] for r in rounds),
        "rounds": rounds,
        "cost_bound": bound,
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
