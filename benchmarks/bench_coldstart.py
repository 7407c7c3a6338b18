"""Cold start: the first run on a fresh install, and the first ``simulate()`` in a fresh process.

Both on an empty kernel cache (``PROGVALVE_CACHE_DIR`` in a new temporary directory), so that
nothing compiled before is found, for the code of this checkout and, side by side, of another
checkout (``--base DIR``, e.g. ``git archive main | tar -x -C DIR``), served from the same
virtualenv. Each round runs every code once, in turns (the order alternates from round to
round), so that other work on the shared machine biases neither.

1. **Service.** A real ``progvalve serve`` (2 workers, the defaults) on a fresh data dir and
   cache. ``up_s``: from the start of the process until ``GET /api/health`` answers. Then
   ``POST /api/runs`` of a 6 s run (the rig profile, every default), and ``first_run_s``:
   from that POST until ``GET /api/runs/{id}`` says it finished, polled every 0.1 s. While
   it waits, the health's ``engine`` (where the code has it) is sampled. A second 6 s run
   after it gives the warm figure. Where the code builds the compiled engine in the
   background, ``engine_ready_s`` is when the health first said so (from the POST).
2. **Library.** ``python -c`` importing progvalve and calling ``progvalve.simulate()`` once
   (the 12 s reference run, the rig profile), from process start to exit. A compiled
   engine still building behind it is ended after the measurement (its pid is in the
   cache's ``build.json``).

    python benchmarks/bench_coldstart.py [--rounds 2] [--base DIR] [--skip-service]
                                         [--skip-library]

Prints one JSON object: per code the figures of each round and their medians, and the load
average before and after.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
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
from benchmarks.codes import code_env  # noqa: E402
from tests.server.serverproc import ServerProcess  # noqa: E402

FIRST_RUN = {"duration_s": 6.0}
"""The first run of a new user: 6 s of the reference scenario on the default (rig) profile."""
TIMEOUT_S = 1200.0

LIBRARY_SCRIPT = """\
import json, sys, time
t0 = time.perf_counter()
import progvalve
t_import = time.perf_counter() - t0
r = progvalve.simulate()
t_run = time.perf_counter() - t0
print(json.dumps({"import_s": t_import, "first_simulate_s": t_run - t_import,
                  "status": r.status, "engine": r.info.get("engine"),
                  "e_rms_rad": r.metrics["e_rms_rad"]}))
"""


def end_builders(cache_root: Path) -> list[int]:
    """End the background builds of compiled engines under ``cache_root`` (pids ended)."""
    ended = []
    for state in cache_root.glob("*/build.json"):
        with contextlib.suppress(OSError, ValueError, KeyError):
            pid = int(json.loads(state.read_text())["pid"])
            if pid != os.getpid():
                os.kill(pid, signal.SIGTERM)
                ended.append(pid)
    return ended


def first_run(code: Path) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        env = code_env(code, root / "cache", PROGVALVE_WORKERS="2")
        t0 = time.perf_counter()
        proc = ServerProcess(root / "store", root / "server.log", env=env, cwd=code)
        try:
            proc.wait_healthy(timeout_s=300.0)
            up_s = time.perf_counter() - t0
            with httpx.Client(base_url=proc.url, timeout=30.0) as http:
                out: dict[str, Any] = {"up_s": up_s}
                for key in ("first_run_s", "second_run_s"):
                    out.update(_timed_run(http, key))
        finally:
            proc.stop()
            end_builders(root / "cache")
        log = (root / "server.log").read_text(errors="replace")
        out["engine_log_lines"] = [ln for ln in log.splitlines() if "engine" in ln][:40]
        return out


def _timed_run(http: httpx.Client, key: str) -> dict[str, Any]:
    t_post = time.perf_counter()
    rid = http.post("/api/runs", json=FIRST_RUN).raise_for_status().json()["id"]
    engine_seen: list[dict[str, Any]] = []
    ready_s = None
    while True:
        run = http.get(f"/api/runs/{rid}").json()
        if run["status"] not in ("queued", "running"):
            break
        if time.perf_counter() - t_post > TIMEOUT_S:
            raise TimeoutError(f"run {rid} still {run['status']} after {TIMEOUT_S} s")
        engine = http.get("/api/health").json().get("engine")
        if engine is not None:
            if not engine_seen or engine != engine_seen[-1]:
                engine_seen.append(engine)
            if ready_s is None and engine.get("ready_for_runs"):
                ready_s = time.perf_counter() - t_post
        time.sleep(0.1)
    wall = time.perf_counter() - t_post
    out: dict[str, Any] = {key: wall, f"{key[:-2]}_status": run["status"]}
    if key == "first_run_s":
        out["engine_ready_s"] = ready_s
        out["engine_states_seen"] = len(engine_seen)
        out["engine_first_last"] = [engine_seen[0], engine_seen[-1]] if engine_seen else None
        out["first_run_wall_s_in_worker"] = run.get("wall_s")
        out["first_run_engine_note"] = run.get("note")
    return out


def first_simulate(code: Path) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "cache"
        t0 = time.perf_counter()
        proc = subprocess.run(
            [sys.executable, "-c", LIBRARY_SCRIPT],
            env=code_env(code, root),
            cwd=code,
            capture_output=True,
            text=True,
            timeout=TIMEOUT_S,
        )
        wall = time.perf_counter() - t0
        ended = end_builders(root)
        if proc.returncode != 0:
            raise RuntimeError(proc.stderr)
        out: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
        out["process_wall_s"] = wall
        out["background_build_ended"] = bool(ended)
        return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--base", type=Path, default=None, help="checkout to compare with")
    ap.add_argument("--skip-service", action="store_true")
    ap.add_argument("--skip-library", action="store_true")
    args = ap.parse_args()
    codes = {"this": REPO}
    if args.base is not None:
        codes = {"base": args.base.resolve(), "this": REPO}
    load_before = os.getloadavg()
    rounds: dict[str, list[dict[str, Any]]] = {name: [] for name in codes}
    for k in range(args.rounds):
        order = list(codes.items()) if k % 2 == 0 else list(reversed(codes.items()))
        for name, code in order:
            row: dict[str, Any] = {}
            if not args.skip_service:
                row["service"] = first_run(code)
            if not args.skip_library:
                row["library"] = first_simulate(code)
            rounds[name].append(row)
            print(f"round {k + 1} {name}: {json.dumps(row)[:400]}", file=sys.stderr, flush=True)
    medians: dict[str, dict[str, float]] = {}
    for name, rows in rounds.items():
        med: dict[str, float] = {}
        for part, keys in (
            ("service", ("up_s", "first_run_s", "second_run_s", "engine_ready_s")),
            ("library", ("first_simulate_s", "process_wall_s")),
        ):
            for key in keys:
                values = [r[part][key] for r in rows if part in r and r[part].get(key) is not None]
                if values:
                    med[f"{part}.{key}"] = statistics.median(values)
        medians[name] = med
    out = {
        "rounds": rounds,
        "medians": medians,
        "machine": {
            "cpu_count": os.cpu_count(),
            "load_average_before": [round(x, 2) for x in load_before],
            "load_average_after": [round(x, 2) for x in os.getloadavg()],
        },
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
