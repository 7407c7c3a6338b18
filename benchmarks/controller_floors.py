"""What a machine would feel: the controller's figures on the rig, with their spread over seeds.

Run from the repository root::

    python benchmarks/controller_floors.py [--seeds 5] [--workers 2] [--json out.json]

For each case (the fig3 scenario on the rig profile: ARC, DRC and PID at 0 and 25 kg, and ARC,
DRC and PID at 0 kg with every valve's lag at 12 ms) it runs the seeds 0 … n − 1 (the sensor
noise; everything else is the same) and prints mean ± sd of the pressure ripple, the busiest
valve's travel, the pump energy (all of it and at rest), and the tracking errors.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from progvalve.batch import run_batch
from progvalve.experiments import fig3_config, fig3_valves

KEYS = (
    ("p_ripple_pa", 1e-6, "ripple MPa"),
    ("valve_travel_per_s", 1.0, "travel 1/s"),
    ("energy_j", 1e-3, "energy kJ"),
    ("energy_rest_j", 1e-3, "rest kJ"),
    ("e_rms_rad", 1e3, "e_rms mrad"),
    ("e_final_rad", 1e3, "e_final mrad"),
    ("e_max_rad", 1e3, "e_max mrad"),
)


def cases() -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for ctrl in ("arc", "drc", "pid"):
        for m in (0.0, 25.0):
            out[f"{ctrl} {m:g} kg"] = fig3_config(ctrl, m).to_dict()
    lag12 = [{**v, "lag_s": 0.012} for v in (fig3_config("arc", 0.0).to_dict()["valves"])]
    for ctrl in ("arc", "drc", "pid"):
        d = fig3_config(ctrl, 0.0).to_dict()
        d["valves"] = lag12
        out[f"{ctrl} 0 kg lag 12 ms"] = d
    assert len(fig3_valves()) == 5
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--only", default=None, help="run only cases whose name contains this")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument(
        "--set", default="{}", help="run-config fields (JSON) merged into every ARC/DRC case"
    )
    args = ap.parse_args()
    extra = json.loads(args.set)
    table = {k: v for k, v in cases().items() if args.only is None or args.only in k}
    configs, names = [], []
    for name, base in table.items():
        cfg = dict(base)
        if base["controller"] != "pid":
            for k, v in extra.items():
                nested = isinstance(v, dict) and isinstance(cfg.get(k), dict)
                cfg[k] = {**cfg[k], **v} if nested else v
        for seed in range(args.seeds):
            configs.append({**cfg, "seed": seed})
            names.append(name)
    res = run_batch(configs, workers=args.workers)
    summary: dict[str, dict[str, list[float]]] = {}
    for name, r in zip(names, res, strict=True):
        row = summary.setdefault(name, {k: [] for k, _, _ in KEYS})
        for k, _, _ in KEYS:
            row[k].append(float(r.metrics.get(k, float("nan"))) if r.status == "done" else np.nan)
    head = f"{'case':24s}" + "".join(f"{label:>20s}" for _, _, label in KEYS)
    print(head)
    for name, row in summary.items():
        cells = []
        for k, scale, _ in KEYS:
            v = np.array(row[k]) * scale
            cells.append(f"{np.mean(v):10.3g} ± {np.std(v, ddof=1) if v.size > 1 else 0:<7.2g}")
        print(f"{name:24s}" + "".join(f"{c:>20s}" for c in cells))
    if args.json is not None:
        args.json.write_text(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
