"""The plant integrators' cost in a run: RK4 and ROS2 side by side, on both profiles.

Run from the repository root::

    python benchmarks/bench_integrator.py [--reps 21]

Wall time of the 12 s fig3 run (compiled engine, the whole ``simulate`` call) with ARC and
PID at 25 kg, for each (profile, integrator:steps), all interleaved in one process so that
the shared machine's load falls on every variant alike: medians. The plant's share of a run
follows from the RK4 rows: one RK4 step per sample costs (t(rk4:4) − t(rk4:1)) / 3, so the
rest of the run (controller, log, loop) is t(rk4:1) minus that, and each variant's plant
share is its time minus the rest (docs/performance.md, §Goals and figures).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from progvalve.experiments import fig3_config
from progvalve.sim import simulate, warm_up

VARIANTS = (("rk4", 4), ("rk4", 1), ("ros2", 1), ("ros2", 2))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=21)
    args = ap.parse_args()
    warm_up()
    cfgs = {
        (profile, ctrl, m, n): fig3_config(
            ctrl, 25.0, profile=profile, plant_integrator=m, plant_substeps=n
        )
        for profile in ("rig", "ideal")
        for ctrl in ("arc", "pid")
        for m, n in VARIANTS
    }
    for c in cfgs.values():
        simulate(c)
    walls: dict[tuple[str, str, str, int], list[float]] = {k: [] for k in cfgs}
    load0 = " ".join(f"{v:.2f}" for v in os.getloadavg())
    for _ in range(args.reps):
        for key, c in cfgs.items():
            t0 = time.perf_counter()
            simulate(c)
            walls[key].append(time.perf_counter() - t0)
    load1 = " ".join(f"{v:.2f}" for v in os.getloadavg())
    print(f"load average before / after: {load0} / {load1}; {args.reps} reps each\n")
    print("| profile | controller | integrator | median wall | real-time factor | plant's share |")
    print("|---|---|---|---|---|---|")
    for profile in ("rig", "ideal"):
        for ctrl in ("arc", "pid"):
            med = {v: statistics.median(walls[(profile, ctrl, *v)]) for v in VARIANTS}
            per_rk4_step = (med[("rk4", 4)] - med[("rk4", 1)]) / 3.0
            rest = med[("rk4", 1)] - per_rk4_step
            for v in VARIANTS:
                print(
                    f"| {profile} | {ctrl.upper()} | {v[0]} × {v[1]} | {med[v] * 1e3:.2f} ms "
                    f"| {12.0 / med[v]:.0f}× | {(med[v] - rest) * 1e3:.1f} ms |"
                )


if __name__ == "__main__":
    main()
