"""ARC against DRC: what the online adaptation buys (the paper's Fig. 3).

DRC is the same controller with the adaptation rates set to zero, so its estimates stay at
their nominal values θ̂ = [1, 0, 0, 0] (docs/model/controller.md, §DRC). Its robust feedback
keeps the error bounded, but a constant model error leaves a constant error behind: in a
dwell the working-side law needs a load force P_L that balances gravity, and with θ̂1 = 1
(no payload) and θ̂3 = θ̂4 = 0 (no flow-map error) the force it asks for, and the flows that
should produce it, are off by the payload's weight and the valves' errors. The feedback can
only push back in proportion to the error, so the error settles where the two balance.

ARC adapts θ̂ by θ̂̇ = Proj(Γτ) (paper eq. 7, τ of eq. 31): the steady error drives τ until the
estimates absorb the payload and the flow offsets, and the error falls towards zero (the
paper's Theorem 2B). The script runs both on the paper's scenario (25 kg payload, the valve
errors of the experiment) on the ideal model (``profile="ideal"``: the paper's equations, the
plant the controller's model describes) and compares the largest error over the final dwell,
e_final_rad.

Run:  python examples/arc_vs_drc.py [--out DIR] [--payload-kg 25]
Prints e_final and e_rms of both and their ratio, writes DIR/arc_vs_drc.png.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # write files, no window
import matplotlib.pyplot as plt

import progvalve
from progvalve.experiments import fig3_config

QUICK = os.environ.get("PROGVALVE_EXAMPLE_QUICK") == "1"  # short runs for the test suite


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/examples"), help="output directory")
    ap.add_argument("--payload-kg", type=float, default=25.0, help="payload, 0 … 45 kg")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)

    duration_s = 4.0 if QUICK else 12.0  # the default trajectory ends every run in a dwell
    results = {}
    for controller in ("arc", "drc"):
        cfg = fig3_config(
            controller, payload_kg=args.payload_kg, duration_s=duration_s, profile="ideal"
        )
        results[controller] = progvalve.simulate(cfg)

    fig, ax = plt.subplots(figsize=(8, 4))
    for controller, res in results.items():
        m = res.metrics
        print(
            f"{controller}: e_final_rad {m['e_final_rad']:.4g}, e_rms_rad {m['e_rms_rad']:.4g}, "
            f"theta1_hat final {res.series['theta1_hat'][-1]:.3f}"
        )
        ax.plot(res.series["t_s"], 1e3 * res.series["e_rad"], label=controller.upper())
    ratio = results["drc"].metrics["e_final_rad"] / results["arc"].metrics["e_final_rad"]
    print(f"DRC / ARC final error: {ratio:.1f}x")

    ax.set_xlabel("t (s)")
    ax.set_ylabel("e = q − q_d (mrad)")
    ax.set_title(f"tracking error, {args.payload_kg:g} kg, catalogue map only")
    ax.legend()
    fig.tight_layout()
    png = args.out / "arc_vs_drc.png"
    fig.savefig(png, dpi=100)
    print(f"wrote {png}")


if __name__ == "__main__":
    main()
