"""Peak memory of the API process while it sends the largest series of a 600 s run.

Simulates one 600 s run (the longest the API accepts; the compiled core when it is installed),
stores it as a finished run in a fresh data dir, starts ``progvalve serve`` on it and sends
``--clients`` concurrent ``GET /api/runs/{id}/series?every=4`` (all 25 series, 3.75 M values:
the largest response under the 5 M limit), each read to the end. A client refused with 503
waits ``Retry-After`` and asks again, so every client gets the whole series. The server's
resident set size (RSS, with its worker processes left out) is sampled every 10 ms. Prints
one JSON object: baseline RSS (after one small request), peak RSS during the GETs, RSS 3 s
after the last response, bytes and wall time per response, and the 503s.

    python benchmarks/bench_series_memory.py [--clients 4] [--code DIR] [--reps 3]

``--code DIR`` serves with the code of another checkout (e.g. a ``git worktree`` of an older
commit), to measure before and after side by side; the store is then written by that
checkout's code too, so its schema matches.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import psutil

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a script: the tests' server helper is importable
    sys.path.insert(0, str(REPO))
from tests.server.serverproc import running_server  # noqa: E402

DURATION_S = 600.0
EVERY = 4
RUN_ID = "run-bench600s"


PREPARE = r"""
import sys, numpy as np, progvalve
from progvalve_server.storage import SqliteRepository, RunRecord, RunOutcome, SeriesBlob, utc_now
from progvalve_server.worker import compress_series
url, npz = sys.argv[1], sys.argv[2]
with np.load(npz) as z:
    series = {k: z[k] for k in z.files}
n = len(series["t_s"])
repo = SqliteRepository(url)
rec = RunRecord(id=sys.argv[3], status="running", progress=0.0, config={"duration_s": 600.0},
                created_at=utc_now(), flowmap_id=None, flowmap_sha256="-",
                progvalve_version=progvalve.__version__, seed=0)
repo.add_runs([rec])
blob = SeriesBlob("npz", n, compress_series(series))
assert repo.finish_run(rec.id, RunOutcome("done", {}, None, 1.0, blob), only_if="running")
repo.close()
print(n, len(blob.data))
"""


def simulate_series(path: Path) -> None:
    """The 600 s run's series, saved (uncompressed) to ``path``."""
    import numpy as np

    import progvalve

    try:
        res = progvalve.simulate({"duration_s": DURATION_S}, engine="compiled")
    except progvalve.errors.ProgvalveError:
        res = progvalve.simulate({"duration_s": DURATION_S})
    assert res.status == "done", res.error
    np.savez(path, **res.series)


def code_env(code: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("PROGVALVE_")}
    env["PYTHONPATH"] = os.pathsep.join([str(code), os.environ.get("PYTHONPATH", "")])
    env["PROGVALVE_SCENE"] = "false"
    env["PROGVALVE_WORKERS"] = "1"
    env["PROGVALVE_PRESTART_WORKERS"] = "false"
    return env


@contextlib.contextmanager
def serve(code: Path, data_dir: Path) -> Iterator[tuple[str, psutil.Process]]:
    log = data_dir.parent / "server.log"
    with running_server(data_dir, log, env=code_env(code), cwd=code) as server:
        yield server.url, psutil.Process(server.proc.pid)


def one_round(url: str, proc: psutil.Process, clients: int) -> dict[str, Any]:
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
                size = 0
                path = f"/api/runs/{RUN_ID}/series"
                with http.stream("GET", path, params={"every": EVERY}) as r:
                    if r.status_code == 503:
                        refused += 1
                        r.read()
                        time.sleep(float(r.headers.get("retry-after", "1")))
                        continue
                    for chunk in r.iter_bytes():
                        size += len(chunk)
                    status = r.status_code
                break
        with lock:
            results.append(
                {
                    "status": status,
                    "bytes": size,
                    "refused_503": refused,
                    "wall_s": time.perf_counter() - t0,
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
        "after_rss_mb": round(after / mb, 1),
        "wall_s": round(wall, 2),
        "statuses": sorted(r["status"] for r in results),
        "bytes_per_response": sorted({r["bytes"] for r in results}),
        "refused_503": sum(r["refused_503"] for r in results),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clients", type=int, default=4)
    ap.add_argument("--reps", type=int, default=3, help="rounds on one server (median)")
    ap.add_argument("--code", type=Path, default=REPO, help="checkout whose code serves")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        npz = Path(tmp) / "series600.npz"
        simulate_series(npz)
        data_dir = Path(tmp) / "store"
        url_db = f"sqlite:///{data_dir / 'progvalve.sqlite3'}"
        data_dir.mkdir()
        prep = subprocess.run(
            [sys.executable, "-c", PREPARE, url_db, str(npz), RUN_ID],
            cwd=args.code,
            env=code_env(args.code),
            capture_output=True,
            text=True,
            check=True,
        )
        n_rows, blob_bytes = (int(v) for v in prep.stdout.split())
        with serve(args.code.resolve(), data_dir) as (url, proc):
            rounds = [one_round(url, proc, args.clients) for _ in range(args.reps)]
    out = {
        "code": str(args.code),
        "clients": args.clients,
        "series_rows": n_rows,
        "stored_blob_mb": round(blob_bytes / 1024 / 1024, 1),
        "every": EVERY,
        "median_peak_rss_mb": statistics.median(r["peak_rss_mb"] for r in rounds),
        "median_after_rss_mb": statistics.median(r["after_rss_mb"] for r in rounds),
        "median_baseline_rss_mb": statistics.median(r["baseline_rss_mb"] for r in rounds),
        "median_wall_s": statistics.median(r["wall_s"] for r in rounds),
        "rounds": rounds,
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
