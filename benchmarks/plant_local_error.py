"""The plant step's one-sample local error against a 256-substep RK4 reference.

Run from the repository root::

    python benchmarks/plant_local_error.py [--every 10] [--profile rig]
        [--methods rk4:4,rk4:1,ros2:1,ros2:2]

From the runs of :func:`progvalve.steperror.accuracy_cases` (the fig3 scenario: ARC, DRC and
PID at 0 and 25 kg, and ARC with random valves and lags), the plant state and the valves'
hold at every ``--every``-th sample (every working mode the runs pass through), one sample
stepped with each method (``integrator:substeps``) and with 256 RK4 substeps from the same
state (:func:`progvalve.steperror.local_errors`): per state, the largest and the 99th
percentile error, and the largest error of the sample's supplied energy. The table is what
docs/model/simulation.md, §Accuracy of the plant step, states.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from progvalve.modes import MODE_LABELS
from progvalve.plant import PLANT_STATE
from progvalve.steperror import STATE_UNITS, accuracy_cases, local_errors, sample_states


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--every", type=int, default=10)
    ap.add_argument("--profile", default="rig")
    ap.add_argument("--methods", default="rk4:4,rk4:1,ros2:1,ros2:2")
    args = ap.parse_args()
    methods = [(m.split(":")[0], int(m.split(":")[1])) for m in args.methods.split(",")]
    errs: dict[tuple[str, int], list[np.ndarray]] = {m: [] for m in methods}
    tot: dict[tuple[str, int], list[np.ndarray]] = {m: [] for m in methods}
    modes: list[np.ndarray] = []
    t0 = time.perf_counter()
    for case, cfg in accuracy_cases(args.profile).items():
        smp = sample_states(cfg, args.every)
        modes.append(smp.mode)
        for m in methods:
            e, et = local_errors(smp, *m)
            errs[m].append(e)
            tot[m].append(et)
        print(f"{case}: {len(smp.t_s)} states", file=sys.stderr)
    mode = np.concatenate(modes)
    counts = ", ".join(f"{MODE_LABELS[k]} {int(np.sum(mode == k))}" for k in sorted(set(mode)))
    print(
        f"profile {args.profile}: {mode.size} states ({counts}); {time.perf_counter() - t0:.0f} s\n"
    )
    n_x = errs[methods[0]][0].shape[1]
    names = PLANT_STATE._fields[:n_x]
    head = " | ".join(f"{i}:{s} max | p99" for i, s in methods)
    print(f"| state | unit | {head} |")
    print("|---|---|" + "---|---|" * len(methods))
    for c, name in enumerate(names):
        cells = []
        for m in methods:
            e = np.concatenate(errs[m])[:, c]
            cells.append(f"{e.max():.2g} | {np.percentile(e, 99):.2g}")
        print(f"| {name} | {STATE_UNITS[name]} | " + " | ".join(cells) + " |")
    cells = []
    for m in methods:
        e = np.concatenate(tot[m])[:, 1]
        cells.append(f"{e.max():.2g} | {np.percentile(e, 99):.2g}")
    print("| energy of the sample | J | " + " | ".join(cells) + " |")
    print("\nlargest chamber-pressure error (Pa) per working mode:\n")
    print("| mode | states | " + " | ".join(f"{i}:{s}" for i, s in methods) + " |")
    print("|---|---|" + "---|" * len(methods))
    for k in sorted(set(mode)):
        sel = mode == k
        cells = [f"{np.concatenate(errs[m])[sel, 2:4].max():.3g}" for m in methods]
        print(f"| {MODE_LABELS[k]} | {int(sel.sum())} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
