"""Peak memory of the API process while it takes a ~50 MB measured log.

Writes a realistic measured log with the project's own writer
(:func:`progvalve.measured_log.write_measured_log`): a synthetic rig recording at 500 Hz
(slow boom swings with sensor noise, chamber and supply pressures in psi, the angle in
degrees, the five commands in mA of an 800 mA coil, the working mode), about 600k rows ×
11 columns (10 numbers and the mode), sized to just under 50 MB. Then ``--servers`` times:
starts ``progvalve serve`` on a fresh data dir (:mod:`tests.server.serverproc`) and uploads
``--uploads`` such files one after the other, each as follows:

1. one small request, 1 s of rest, the server's resident set size (``VmRSS``) as baseline;
2. ``echo 5 > /proc/<pid>/clear_refs``, which resets the peak (``VmHWM``) to the current RSS;
3. ``POST /api/measurements`` streaming the file from disk (httpx reads it in chunks);
4. ``VmHWM`` after the answer is the peak; ``VmRSS`` is also sampled every 5 ms as a check;
5. the stored log is deleted again.

Each upload is a file of its own (a comment line differs, so its SHA-256 differs and the
store's duplicate check does not answer 409). Only the API process is measured: an upload
runs in it; the worker processes are not started. Two figures per server, both against the
file's size: the growth of the first upload (its peak − the fresh server's baseline), and the
highest peak of all its uploads above that same first baseline (memory freed by one upload
but kept by the allocator shows here, not in a later upload's own growth, which starts from a
higher baseline). Prints one JSON object: their medians over the servers, and every upload.

    python benchmarks/bench_upload_memory.py [--servers 3] [--uploads 3] [--mb 49.9] [--code DIR]
        [--format csv|mat5|mat73|hdf5|parquet|tdms|mdf]

``--format`` uploads the same samples as a binary log instead (:mod:`tests.logfiles`: the
logger's own channel names, sent with their ``channels`` map; TDMS and MDF without a time
channel), fewer rows where the file would be over ``--mb``. The figures are then also
given against the bytes of the channels used (rows × 11 float64), the measure of a binary
log's reading (docs/calibration.md, §Formats).

``--code DIR`` serves with the code of another checkout (e.g. ``git archive`` of an older
commit), to measure before and after side by side.

Figures (2 shared cores; a 49.9 MB log of 599,323 rows; medians of 3 servers × 3 uploads),
in ``benchmarks/RESULTS.md``, §Peak API memory of a 50 MB measured-log upload: before, the
first upload grew the process by 841 MB (16.9× the file) and repeated uploads peaked 906 MB
above the fresh baseline (18.2×); after, 94 MB (1.89×) and 102 MB (2.05×).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a script: the tests' server helper is importable
    sys.path.insert(0, str(REPO))
from progvalve.boom import BoomParams  # noqa: E402
from progvalve.measured_log import write_measured_log  # noqa: E402
from progvalve.modes import Mode  # noqa: E402
from tests.logfiles import FORMATS, SUFFIX, channel_map, log_columns  # noqa: E402
from tests.logfiles import write_log as write_binary_log  # noqa: E402
from tests.server.serverproc import running_server  # noqa: E402

RATE_HZ = 500.0
MAX_CURRENT_MA = 800.0
UNITS = {"time": "s", "angle": "deg", "pressure": "psi", "command": "ma"}
MB = 1_000_000


def rig_series(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    """``n`` samples at 500 Hz of a boom swinging up and down, as a rig's sensors see it."""
    rng = np.random.default_rng(seed)
    boom = BoomParams()
    t = np.arange(n) / RATE_HZ
    mid = 0.5 * (boom.q_min_rad + boom.q_max_rad)
    amp = 0.4 * (boom.q_max_rad - boom.q_min_rad)
    q = mid + amp * np.sin(2 * np.pi * t / 17.0) * np.cos(2 * np.pi * t / 61.0)
    qd = np.gradient(q, t)
    up = qd > 0
    noise = rng.normal(size=(10, n))
    p1 = 60e5 + 40e5 * np.abs(np.sin(2 * np.pi * t / 9.0)) + 0.3e5 * noise[0]
    p2 = 15e5 + 10e5 * np.abs(np.cos(2 * np.pi * t / 7.0)) + 0.3e5 * noise[1]
    ps = 190e5 + 2e5 * np.sin(2 * np.pi * t / 3.0) + 0.2e5 * noise[2]
    speed = np.abs(qd) / np.abs(qd).max() * 85.0

    def cmd(on: np.ndarray, k: int) -> np.ndarray:
        out: np.ndarray = np.clip(np.where(on, speed, 0.0) + 0.2 * noise[k], 0.0, 100.0)
        return out

    return {
        "t_s": t,
        "q_meas_rad": q + 2e-4 * noise[4],
        "p1_meas_pa": p1,
        "p2_meas_pa": p2,
        "ps_pa": ps,
        "u1_pct": cmd(up, 5),
        "u2_pct": cmd(~up, 6),
        "u3_pct": cmd(up & (speed > 50), 7),
        "u4_pct": cmd(~up & (speed > 50), 8),
        "u5_pct": np.clip(5.0 + 0.5 * noise[9], 0.0, 100.0),
        "mode": np.where(
            speed < 2.0, Mode.HOLD.value, np.where(up, Mode.SE.value, Mode.SR.value)
        ).astype(np.float64),
    }


def write_log(path: Path, n: int, comment: str) -> None:
    run = SimpleNamespace(series=rig_series(n))
    write_measured_log(
        run,
        path,
        units=UNITS,
        mode=True,
        max_current_ma=MAX_CURRENT_MA,
        comments=[comment, "synthetic rig recording, 500 Hz"],
    )


def rows_for(target_bytes: int, tmp: Path) -> int:
    """Rows of a log of about ``target_bytes`` (the rows get longer as the time grows: one
    guess from a 20k-row sample, corrected once from the size of the whole file)."""
    sample = tmp / "sample.csv"
    n = 20_000
    for _ in range(2):
        write_log(sample, n, "rig A, recording 1")
        n = int(n * target_bytes / sample.stat().st_size)
    sample.unlink()
    return n


def code_env(code: Path) -> dict[str, str]:
    env = {
        k: v
        for k, v in os.environ.items()
        if not k.startswith("PROGVALVE_") or k == "PROGVALVE_CACHE_DIR"
    }
    env["PYTHONPATH"] = os.pathsep.join([str(code), os.environ.get("PYTHONPATH", "")])
    env["PROGVALVE_SCENE"] = "false"
    env["PROGVALVE_WORKERS"] = "1"
    env["PROGVALVE_PRESTART_WORKERS"] = "false"
    return env


def status_kb(pid: int, key: str) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1])
    raise KeyError(key)


def reset_peak(pid: int) -> None:
    """Reset ``VmHWM`` to the current RSS (Linux ``clear_refs`` 5)."""
    with open(f"/proc/{pid}/clear_refs", "w") as f:
        f.write("5")


@contextlib.contextmanager
def serve(code: Path, data_dir: Path) -> Iterator[tuple[str, int]]:
    log = data_dir.parent / "server.log"
    with running_server(data_dir, log, env=code_env(code), cwd=code) as server:
        yield server.url, server.proc.pid


def one_upload(
    url: str, pid: int, path: Path, channels: dict[str, str] | None = None
) -> dict[str, Any]:
    size = path.stat().st_size
    with httpx.Client(base_url=url, timeout=900) as http:
        assert http.get("/api/measurements").status_code == 200
        time.sleep(1.0)
        baseline_kb = status_kb(pid, "VmRSS")
        reset_peak(pid)
        polled_kb = status_kb(pid, "VmHWM")
        stop = threading.Event()

        def sample() -> None:
            nonlocal polled_kb
            while not stop.is_set():
                polled_kb = max(polled_kb, status_kb(pid, "VmRSS"))
                time.sleep(0.005)

        sampler = threading.Thread(target=sample)
        sampler.start()
        t0 = time.perf_counter()
        with path.open("rb") as f:
            form = {"max_current_ma": str(MAX_CURRENT_MA), "allow_duplicate": "true"}
            if channels:
                form["channels"] = json.dumps(channels)
            r = http.post(
                "/api/measurements",
                files={"file": (path.name, f, "application/octet-stream")},
                data=form,
            )
        wall = time.perf_counter() - t0
        stop.set()
        sampler.join()
        peak_kb = status_kb(pid, "VmHWM")
        assert r.status_code == 201, r.text[:2000]
        meta = r.json()
        time.sleep(1.0)
        after_kb = status_kb(pid, "VmRSS")
        assert http.delete(f"/api/measurements/{meta['id']}").status_code == 204
    growth = (peak_kb - baseline_kb) * 1024
    return {
        "file_mb": round(size / MB, 2),
        "rows": meta["n_rows"],
        "baseline_rss_mb": round(baseline_kb * 1024 / MB, 1),
        "peak_rss_mb": round(peak_kb * 1024 / MB, 1),
        "polled_peak_rss_mb": round(polled_kb * 1024 / MB, 1),
        "peak_growth_mb": round(growth / MB, 1),
        "ratio": round(growth / size, 2),
        "ratio_to_channels": round(growth / (meta["n_rows"] * 11 * 8), 2),
        "rss_1s_after_mb": round(after_kb * 1024 / MB, 1),
        "wall_s": round(wall, 2),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--servers", type=int, default=3, help="fresh servers (median)")
    ap.add_argument("--uploads", type=int, default=3, help="uploads on each server")
    ap.add_argument("--mb", type=float, default=49.9, help="size of the log, MB (10^6 bytes)")
    ap.add_argument("--code", type=Path, default=REPO, help="checkout whose code serves")
    ap.add_argument("--format", default="csv", choices=("csv", *FORMATS), help="log format")
    args = ap.parse_args()
    servers = []
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        n = rows_for(int(args.mb * MB), tmp)
        files = []
        channels = None
        for k in range(args.uploads):
            path = tmp / f"rig-log-{k}.csv"
            write_log(path, n, f"rig A, recording {k + 1}")
            if args.format != "csv":
                cols = log_columns(path.read_text())
                path.unlink()
                path = tmp / f"rig-log-{k}{SUFFIX[args.format]}"
                write_binary_log(args.format, cols, path, own_names=True)
                if path.stat().st_size > args.mb * MB:  # the same limit as the CSV's
                    keep = int(n * args.mb * MB / path.stat().st_size * 0.99)
                    cols = {c: v[:keep] for c, v in cols.items()}
                    write_binary_log(args.format, cols, path, own_names=True)
                channels = channel_map(cols, args.format)
                del cols
            files.append(path)
        for s in range(args.servers):
            data_dir = tmp / f"store-{s}"
            data_dir.mkdir()
            with serve(args.code.resolve(), data_dir) as (url, pid):
                uploads = [one_upload(url, pid, p, channels) for p in files]
            first = uploads[0]
            size_mb = first["file_mb"]
            above = max(u["peak_rss_mb"] for u in uploads) - first["baseline_rss_mb"]
            servers.append(
                {
                    "first_baseline_rss_mb": first["baseline_rss_mb"],
                    "first_growth_mb": first["peak_growth_mb"],
                    "first_ratio": first["ratio"],
                    "first_ratio_to_channels": first["ratio_to_channels"],
                    "max_peak_above_first_baseline_mb": round(above, 1),
                    "max_ratio": round(above / size_mb, 2),
                    "uploads": uploads,
                }
            )
    keys = (
        "first_baseline_rss_mb",
        "first_growth_mb",
        "first_ratio",
        "first_ratio_to_channels",
        "max_peak_above_first_baseline_mb",
        "max_ratio",
    )
    out = {
        "code": str(args.code),
        "format": args.format,
        "file_mb": servers[0]["uploads"][0]["file_mb"],
        "rows": servers[0]["uploads"][0]["rows"],
        "columns": 11,
        **{f"median_{k}": statistics.median(s[k] for s in servers) for k in keys},
        "median_wall_s": statistics.median(u["wall_s"] for s in servers for u in s["uploads"]),
        "servers": servers,
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
