"""Accuracy of calibrations from ordinary measured logs, through a real ``progvalve serve``.

For each machine (a seed: gain errors within ±0.15, shifts within ±3 %), four ordinary 20 s
logs of a rig at 10 kg (the reference moves at 0.4 and 1.0 rad/s, in auto and standard
modes), written ``;``-separated in psi, degrees and mA of an 800 mA coil at 500 Hz with the
project's writer, are uploaded to a fresh server (real SQLite, the calibration in its
worker) and calibrated: each alone, then the first 2, 3 and 4 together. Then the 1 rad/s
auto-mode log of the first machine is uploaded in every binary format with a logger's own
names and a channel map (:mod:`tests.logfiles`) and calibrated, against its CSV. Prints one
JSON object: per machine and set of logs the valves identified and the largest gain and
shift errors; per format the largest differences of the stored series and of the estimates
from the CSV's.

    python benchmarks/calibration_logs.py [--seeds 1 2 3]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a script: the tests' helpers are importable
    sys.path.insert(0, str(REPO))
from tests.logfiles import FORMATS, SUFFIX, channel_map, log_bytes, log_columns  # noqa: E402
from tests.server.serverproc import running_server, server_env  # noqa: E402
from tests.server.test_measured_logs_formats import (  # noqa: E402
    ORDINARY,
    machine_valves,
    ordinary_log,
)


def log_text(seed: int, k: int) -> str:
    return ordinary_log(*ORDINARY[k], k, seed=seed)


def upload(c: httpx.Client, data: bytes, name: str, channels: dict[str, str] | None) -> str:
    form = {"max_current_ma": "800", "allow_duplicate": "true"}
    if channels:
        form["channels"] = json.dumps(channels)
    r = c.post("/api/measurements", files={"file": (name, data)}, data=form)
    r.raise_for_status()
    mid: str = r.json()["id"]
    return mid


def calibrate(c: httpx.Client, mids: list[str]) -> dict[str, Any]:
    r = c.post("/api/calibrations", json={"measurement_ids": mids})
    r.raise_for_status()
    url = f"/api/calibrations/{r.json()['id']}"
    t0 = time.perf_counter()
    while (job := c.get(url).json())["status"] not in ("done", "failed", "cancelled"):
        time.sleep(0.1)
    assert job["status"] == "done", job.get("error")
    job["wall_s"] = round(time.perf_counter() - t0, 1)
    return job


def accuracy(job: dict[str, Any], seed: int) -> dict[str, Any]:
    g, sh, _ = machine_valves(seed)
    ok = [v for v in job["valves"] if v["identified"]]
    return {
        "identified": [v["valve"] for v in ok],
        "max_gain_error": max((abs(v["gain_error"] - g[v["valve"] - 1]) for v in ok), default=None),
        "max_shift_error_pct": max(
            (abs(v["deadband_shift_pct"] - sh[v["valve"] - 1]) for v in ok), default=None
        ),
        "wall_s": job["wall_s"],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    args = ap.parse_args()
    out: dict[str, Any] = {"machines": {}, "formats": {}}
    env = server_env(PROGVALVE_WORKERS="1", PROGVALVE_PRESTART_WORKERS="false")
    with tempfile.TemporaryDirectory() as tmp:
        data_dir = Path(tmp) / "store"
        data_dir.mkdir()
        with (
            running_server(data_dir, Path(tmp) / "server.log", env=env) as srv,
            httpx.Client(base_url=srv.url, timeout=600.0) as c,
        ):
            first_csv = ""
            for seed in args.seeds:
                texts = [log_text(seed, k) for k in range(len(ORDINARY))]
                first_csv = first_csv or texts[1]
                mids = [upload(c, t.encode(), f"log{k}.csv", None) for k, t in enumerate(texts)]
                rows = {}
                for k, mid in enumerate(mids):
                    rows[f"{ORDINARY[k][0]} {ORDINARY[k][1]} alone"] = accuracy(
                        calibrate(c, [mid]), seed
                    )
                for n in (2, 3, 4):
                    rows[f"first {n} together"] = accuracy(calibrate(c, mids[:n]), seed)
                out["machines"][seed] = rows
            cols = log_columns(first_csv)
            ref_id = upload(c, first_csv.encode(), "ref.csv", None)
            ref = c.get(f"/api/measurements/{ref_id}/series").json()["columns"]
            ref_cal = calibrate(c, [ref_id])
            for fmt in FORMATS:
                data = log_bytes(fmt, cols, own_names=True)
                mid = upload(c, data, f"log{SUFFIX[fmt]}", channel_map(cols, fmt))
                got = c.get(f"/api/measurements/{mid}/series").json()["columns"]
                cal = calibrate(c, [mid])

                def worst(key: str, got: dict[str, Any] = got) -> float:
                    return float(np.max(np.abs(np.asarray(got[key]) - np.asarray(ref[key]))))

                out["formats"][fmt] = {
                    "file_bytes": len(data),
                    "max_dq_rad": worst("q_rad"),
                    "max_dp_pa": max(worst("p1_pa"), worst("p2_pa"), worst("ps_pa")),
                    "max_dt_s": worst("t_s"),
                    "max_d_gain_vs_csv": max(
                        abs(a["gain_error"] - b["gain_error"])
                        for a, b in zip(cal["valves"], ref_cal["valves"], strict=True)
                    ),
                    "max_d_shift_vs_csv_pct": max(
                        abs(a["deadband_shift_pct"] - b["deadband_shift_pct"])
                        for a, b in zip(cal["valves"], ref_cal["valves"], strict=True)
                    ),
                    **accuracy(cal, args.seeds[0]),
                }
            out["formats"]["csv"] = {
                "file_bytes": len(first_csv.encode()),
                **accuracy(ref_cal, args.seeds[0]),
            }
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
