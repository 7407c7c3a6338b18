"""Monte Carlo over valve errors: how ARC copes with a whole batch of real valves.

Every cartridge valve that leaves the factory differs from the catalogue curves. Model each
true valve as Q = (1 + g) · f_m(ΔP, u − s)
(docs/model/valves.md, §Gain error and deadband shift)
and draw, for each run, every valve's gain error g uniformly in ±15 % and its deadband
shift s uniformly in ±5 %, and the payload uniformly in 0 … 45 kg
(``progvalve.batch.monte_carlo_configs``). The controller sees none of this: it has the
catalogue map only, and adapts the lumped chamber flow errors θ3, θ4 and the payload θ1.
The runs are on the ideal model (``profile="ideal"``), so the spread is the valves' alone;
drop it for the default rig profile (docs/model/rig.md).

``progvalve.batch.run_batch`` runs the configs on a local process pool (or on a Dask cluster
when ``PROGVALVE_DASK_SCHEDULER`` names a scheduler) and returns one result per config, in
order, with the metrics of every run. The spread of the rms tracking error over the batch says
how robust the design is to the valves it will meet.

Run:  python examples/monte_carlo_valves.py [--runs 200] [--workers 2] [--out DIR]
Prints the distribution of e_rms_rad and writes DIR/monte_carlo_valves.png (a histogram).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # write files, no window
import matplotlib.pyplot as plt
import numpy as np

from progvalve import RunConfig
from progvalve.batch import monte_carlo_configs, run_batch

QUICK = os.environ.get("PROGVALVE_EXAMPLE_QUICK") == "1"  # a small, short batch for the tests


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=6 if QUICK else 200, help="batch size")
    ap.add_argument("--workers", type=int, default=2, help="local worker processes")
    ap.add_argument("--seed", type=int, default=1, help="seed of the random valve errors")
    ap.add_argument("--out", type=Path, default=Path("out/examples"), help="output directory")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)

    base = RunConfig.from_dict(
        {"controller": "arc", "profile": "ideal", "duration_s": 3.0 if QUICK else 12.0}
    )
    configs = monte_carlo_configs(args.runs, seed=args.seed, base=base)
    results = run_batch(configs, workers=args.workers)

    done = [r for r in results if r.status == "done"]
    print(f"runs: {len(results)}, done: {len(done)}, failed: {len(results) - len(done)}")
    e_rms = np.array([r.metrics["e_rms_rad"] for r in done])
    payload = np.array([r.config.payload_kg for r in done])
    print(f"e_rms_rad median: {np.median(e_rms):.4g}")
    print(f"e_rms_rad 95th percentile: {np.percentile(e_rms, 95):.4g}")
    print(f"e_rms_rad max: {e_rms.max():.4g} (payload {payload[e_rms.argmax()]:.1f} kg)")

    fig, ax = plt.subplots(figsize=(7, 4))
    ax.hist(1e3 * e_rms, bins=max(5, len(done) // 10))
    ax.set_xlabel("rms tracking error (mrad)")
    ax.set_ylabel("runs")
    ax.set_title(f"ARC over {len(done)} random valve sets and payloads")
    fig.tight_layout()
    png = args.out / "monte_carlo_valves.png"
    fig.savefig(png, dpi=100)
    print(f"wrote {png}")


if __name__ == "__main__":
    main()
