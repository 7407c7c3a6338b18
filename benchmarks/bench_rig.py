"""The rig profile: wall time of a 12 s run against the ideal profile, and the fig3 scenario.

Run from the repository root::

    python benchmarks/bench_rig.py                       # prints the two Markdown tables
    python benchmarks/bench_rig.py --reps 21 --base DIR  # also times the checkout in DIR
                                                         # (e.g. an earlier commit: both
                                                         # profiles, or the ideal one where
                                                         # DIR has no rig profile)

1. Wall time of the fig3 ARC 25 kg run (12 s simulated, compiled engine, the whole
   ``simulate`` call) on ``profile: "ideal"`` and ``profile: "rig"``, the two interleaved
   (ideal, rig, ideal, rig, ...) so that the shared machine's load falls on both alike:
   median, minimum, real-time factor and the ratio of the medians. With ``--base DIR`` the
   same on the code in DIR (before/after), in processes that take turns with this code's
   (``--rounds`` of each, every round in the other order).
2. The fig3 scenario (docs/model/simulation.md, §The Fig. 3 experiment) on the rig: ARC, DRC
   and PID at 0 and 25 kg. θ1 is given twice: the nominal machine's J_c/(J_c + m_L l_e²),
   and J_c/(J_c,true + m_L l_e²) with the rig's true inertia (``metrics.theta_true``), which
   is what θ1 must be for the controller's nominal J_c to give the true plant's inertia
   (docs/model/rig.md, §True parameters).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script: the benchmarks' shared helpers are importable
    sys.path.insert(0, str(ROOT))
from benchmarks.codes import TIME_RUNS, run_in_code  # noqa: E402

TIMING = """
import dataclasses, json, statistics, sys, time
from progvalve.config import RunConfig
from progvalve.experiments import fig3_config
from progvalve.sim import simulate
profiles, reps = sys.argv[1].split(","), int(sys.argv[2])
# a checkout from before the profiles has the ideal model only, and no profile field
has_profile = "profile" in {f.name for f in dataclasses.fields(RunConfig)}
cfgs = {p: fig3_config("arc", 25.0, **({"profile": p} if has_profile else {}))
        for p in profiles}
"""
TIMING += TIME_RUNS


def timings(profiles: str, reps: int, path: Path) -> dict[str, list[float]]:
    # another checkout's kernels in a cache of their own, unless PROGVALVE_CACHE_DIR is set
    cache = None if path == ROOT else Path("/tmp") / "progvalve-bench-base-cache"
    walls: dict[str, list[float]] = run_in_code(path, TIMING, profiles, str(reps), cache_root=cache)
    return walls


def row(label: str, walls: list[float], ref: float) -> str:
    med = statistics.median(walls)
    return (
        f"| {label} | {len(walls)} | {med * 1e3:.2f} ms | {min(walls) * 1e3:.2f} ms "
        f"| {12.0 / med:.0f}× | {med / ref:.2f} |"
    )


def fig3_table() -> list[str]:
    sys.path.insert(0, str(ROOT))
    from progvalve.boom import BoomParams
    from progvalve.experiments import fig3_config
    from progvalve.sim import simulate

    b = BoomParams()
    lines = [
        "| controller | payload | e_max | e_final | e_rms | θ̂1 final | θ1 nominal | "
        "θ1 true inertia | energy |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for controller in ("arc", "drc", "pid"):
        for payload in (0.0, 25.0):
            cfg = fig3_config(controller, payload, profile="rig")
            res = simulate(cfg)
            m = res.metrics
            assert cfg.plant.true_boom is None  # the rig default factors
            j_nominal = b.j_c_kg_m2 + payload * b.l_e_m**2
            th_hat = float(res.series["theta1_hat"][-1])
            lines.append(
                f"| {controller.upper()} | {payload:g} kg | {m['e_max_rad'] * 1e3:.2f} mrad "
                f"| {m['e_final_rad'] * 1e3:.3f} mrad | {m['e_rms_rad'] * 1e3:.3f} mrad "
                f"| {th_hat:.3f} | {b.j_c_kg_m2 / j_nominal:.3f} "
                f"| {m['theta_true']['theta1']:.3f} | {m['energy_j']:.0f} J |"
            )
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=21, help="runs of each profile per process")
    ap.add_argument(
        "--rounds", type=int, default=1, help="processes of each code, taking turns with --base"
    )
    ap.add_argument(
        "--base", type=Path, default=None, help="another checkout, timed just after (before/after)"
    )
    args = ap.parse_args()
    load0 = " ".join(f"{v:.2f}" for v in os.getloadavg())
    walls: dict[str, list[float]] = {"ideal": [], "rig": []}
    base: dict[str, list[float]] | None = None
    base_profiles = "ideal,rig"
    for r in range(args.rounds):
        # this code and the base take turns, each round in the other order
        for path in (ROOT, args.base) if r % 2 == 0 else (args.base, ROOT):
            if path is None:
                continue
            if path == ROOT:
                got = timings("ideal,rig", args.reps, ROOT)
                for p, w in got.items():
                    walls[p] += w
                continue
            try:
                got = timings(base_profiles, args.reps, path.resolve())
            except subprocess.CalledProcessError:  # a checkout without the rig profile
                if base_profiles == "ideal":
                    raise
                base_profiles = "ideal"
                got = timings(base_profiles, args.reps, path.resolve())
            base = base or {}
            for p, w in got.items():
                base[p] = base.get(p, []) + w
    load1 = " ".join(f"{v:.2f}" for v in os.getloadavg())
    ref = statistics.median(walls["ideal"])
    print(f"load average before / after: {load0} / {load1}\n")
    print(
        "| run (fig3 ARC 25 kg, 12 s) | reps | median wall | min wall | real-time factor "
        "| × ideal |"
    )
    print("|---|---|---|---|---|---|")
    print(row("ideal profile", walls["ideal"], ref))
    print(row("rig profile", walls["rig"], ref))
    if base is not None:
        print(row(f"ideal profile, the code in {args.base}", base["ideal"], ref))
        if "rig" in base:
            print(row(f"rig profile, the code in {args.base}", base["rig"], ref))
    print()
    t0 = time.perf_counter()
    print("\n".join(fig3_table()))
    print(f"\n(fig3 table: {time.perf_counter() - t0:.1f} s)")


if __name__ == "__main__":
    main()
