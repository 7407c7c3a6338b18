"""What each controller and each profile costs: a 12 s fig3 run, this checkout beside another.

Run from the repository root::

    python benchmarks/bench_controllers.py --base DIR              # 6 rounds of 7 runs each
    python benchmarks/bench_controllers.py --base DIR --rounds 10 --reps 9

The fig3 run at 25 kg (12 s simulated, compiled engine, the whole ``simulate()`` call) for
ARC, DRC and PID on ``profile: "rig"`` and ``profile: "ideal"``, each at 1 and at 4
substeps per sample of the profile's integrator (ROS2 on the rig, RK4 on the ideal profile,
in a checkout that has the setting): the difference between the two substep counts is the
plant's share, the difference between ARC/DRC and PID at one substep the controller's. Every
config is run in turn within a process (so the shared machine's load falls on all alike), and
the processes of the two checkouts take turns, every round in the other order. Prints a
Markdown table of the medians, their ratio and the minima. Both checkouts' kernel caches live under
``PROGVALVE_CACHE_DIR`` (default the user's cache: the directory is keyed by a hash of the
kernel sources, so sharing the root is safe).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script: the benchmarks' shared helpers are importable
    sys.path.insert(0, str(ROOT))
from benchmarks.codes import TIME_RUNS, run_in_code  # noqa: E402

RUN = r"""
import json, sys, time
from progvalve.experiments import fig3_config
from progvalve.sim import simulate
reps = int(sys.argv[1])
cfgs = {}
for prof in ("rig", "ideal"):
    for ctl in ("arc", "drc", "pid"):
        for sub in (1, 4):
            cfgs[f"{prof} {ctl} {sub}"] = fig3_config(ctl, 25.0, profile=prof, plant_substeps=sub)
"""
RUN += TIME_RUNS


def walls(path: Path, reps: int) -> dict[str, list[float]]:
    """Wall times (s) of every config, ``reps`` each, in one process running ``path``'s code."""
    result: dict[str, list[float]] = run_in_code(
        path, RUN, str(reps), cache_root=Path.home() / ".cache" / "progvalve" / "numba"
    )
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", type=Path, required=True, help="the checkout to compare with")
    ap.add_argument("--rounds", type=int, default=6, help="processes of each code, in turns")
    ap.add_argument("--reps", type=int, default=7, help="runs of each config per process")
    args = ap.parse_args()
    codes = {"base": args.base.resolve(), "this": ROOT}
    acc: dict[str, dict[str, list[float]]] = {name: {} for name in codes}
    load0 = " / ".join(f"{v:.1f}" for v in os.getloadavg())
    for r in range(args.rounds):
        for name in list(codes) if r % 2 == 0 else list(codes)[::-1]:
            for key, w in walls(codes[name], args.reps).items():
                acc[name].setdefault(key, []).extend(w)
    load1 = " / ".join(f"{v:.1f}" for v in os.getloadavg())
    n = args.rounds * args.reps
    print(f"load average {load0} before, {load1} after; {n} runs of each config per code\n")
    print(
        "| fig3 25 kg, 12 s | substeps | base median | this median | this/base | min base / this |"
    )
    print("|---|---|---|---|---|---|")
    for key in acc["base"]:
        prof, ctl, sub = key.split()
        a, b = statistics.median(acc["base"][key]), statistics.median(acc["this"][key])
        lo_a, lo_b = min(acc["base"][key]), min(acc["this"][key])
        print(
            f"| {prof} {ctl.upper()} | {sub} | {a * 1e3:.2f} ms | {b * 1e3:.2f} ms | {b / a:.3f} "
            f"| {lo_a * 1e3:.2f} / {lo_b * 1e3:.2f} ms |"
        )


if __name__ == "__main__":
    main()
