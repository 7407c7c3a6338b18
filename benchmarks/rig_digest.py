"""Bit-for-bit comparison of the engine's results: this checkout against another one.

Run from the repository root::

    python benchmarks/rig_digest.py                 # prints the digests of this code (JSON)
    python benchmarks/rig_digest.py --base DIR      # compares every series with the code in DIR

A speed-up of the engine that is meant to leave its results alone is checked with this: for
each run below (the six fig3 runs on the rig, rig runs that switch the plant's and the
sensors' options on and off, a few runs on the ideal profile, and one run of each profile
uncompiled) it takes a SHA-256 of every logged series and every metric (as exact hex floats,
``metrics.theta_true`` included), here and in DIR, each in its own process, and lists every
series or metric that differs. Exit status 1 when anything differs.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script: the benchmarks' helpers are importable
    sys.path.insert(0, str(ROOT))
from benchmarks.codes import run_in_code  # noqa: E402

DIGESTS = r"""
import hashlib, json, math
import numpy as np
from progvalve.config import RunConfig
from progvalve.experiments import fig3_config
from progvalve.sim import simulate

def fig3(controller, payload, **changes):
    # the fig3 scenario with some settings changed (nested ones as JSON-like dicts)
    d = fig3_config(controller, payload).to_dict()
    for k, v in changes.items():
        d[k] = {**d[k], **v} if isinstance(v, dict) and isinstance(d.get(k), dict) else v
    return RunConfig.from_dict(d)

short = {"duration_s": 3.0}
runs = {}
for controller in ("arc", "drc", "pid"):
    for payload in (0.0, 25.0):
        cfg = fig3(controller, payload, profile="rig")
        runs[f"rig_{controller}_{payload:g}"] = (cfg, "compiled")
runs["ideal_arc_25"] = (fig3("arc", 25.0, profile="ideal"), "compiled")
runs["ideal_drc_0"] = (fig3("drc", 0.0, profile="ideal"), "compiled")
runs["ideal_pid_25"] = (fig3("pid", 25.0, profile="ideal"), "compiled")
runs["ideal_arc_lag_noise"] = (fig3("arc", 10.0, profile="ideal", sensor_noise_p_pa=2.0e4,
    valves=[{"gain_error": 0.1, "lag_s": 0.004, "hysteresis_pct": 1.0}] * 5), "compiled")
runs["rig_arc_per_valve"] = (fig3("arc", 25.0, profile="rig",
    adaptation={"flow_errors": "per_valve"}), "compiled")
runs["rig_arc_gradient"] = (fig3("arc", 10.0, profile="rig",
    adaptation={"estimator": "gradient"}), "compiled")
runs["rig_arc_no_lag_no_air"] = (fig3("arc", 25.0, profile="rig", duration_s=6.0,
    plant={"air_fraction": 0.0},
    valves=[{"gain_error": 0.05, "lag_s": 0.0, "hysteresis_pct": 0.0}] * 5), "compiled")
runs["rig_arc_plant_options"] = (fig3("arc", 25.0, profile="rig", duration_s=6.0,
    disturbance_nm=50.0, disturbance_amp_nm=20.0, disturbance_freq_hz=1.5,
    flow_offset_lpm=[0.3, -0.2],
    plant={"coulomb_friction_n": 300.0, "leakage_m3_s_pa": 2.0e-12, "relief_pa": 7.2e6,
           "line_relief_pa": 8.0e6, "supply_volume_m3": 2.0e-4},
    sensors={"delay_samples": 2, "velocity_filter_hz": 0.0, "p_filter_hz": 0.0}), "compiled")
runs["rig_drc_substeps_8"] = (fig3("drc", 25.0, profile="rig", duration_s=6.0,
    plant_substeps=8), "compiled")
runs["rig_arc_python"] = (fig3("arc", 25.0, profile="rig", **short), "python")
runs["ideal_arc_python"] = (fig3("arc", 25.0, profile="ideal", **short), "python")

def hexes(v):
    if isinstance(v, dict):
        return {k: hexes(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [hexes(x) for x in v]
    if isinstance(v, float):
        return float(v).hex()
    return v

out = {}
for name, (cfg, engine) in runs.items():
    res = simulate(cfg, engine=engine)
    series = {
        k: hashlib.sha256(np.ascontiguousarray(s, dtype=np.float64).tobytes()).hexdigest()[:20]
        for k, s in res.series.items()
    }
    out[name] = {"status": res.status, "error": res.error, "series": series,
                 "metrics": hexes(res.metrics)}
print(json.dumps(out))
"""


def digests(path: Path) -> dict[str, dict[str, object]]:
    got: dict[str, dict[str, object]] = run_in_code(path, DIGESTS)
    return got


def flat(d: object, prefix: str = "") -> dict[str, object]:
    if isinstance(d, dict):
        out: dict[str, object] = {}
        for k, v in d.items():
            out.update(flat(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    return {prefix: d}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", type=Path, default=None, help="the checkout to compare with")
    args = ap.parse_args()
    here = digests(ROOT)
    if args.base is None:
        print(json.dumps(here, indent=1))
        return
    there = digests(args.base.resolve())
    a, b = flat(here), flat(there)
    differ = sorted(k for k in a.keys() | b.keys() if a.get(k) != b.get(k))
    n_series = sum(1 for k in a if ".series." in k)
    for k in differ:
        print(f"differs: {k}: {b.get(k)} (base) -> {a.get(k)} (this)")
    print(
        f"{len(here)} runs, {n_series} series and {len(a) - n_series} other values compared: "
        f"{len(differ)} differ"
    )
    sys.exit(1 if differ else 0)


if __name__ == "__main__":
    main()
