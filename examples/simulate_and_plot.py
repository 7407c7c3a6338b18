"""One simulation of the paper's experiment and its plot.

The boom carries an unknown 25 kg payload and its five valves deviate from the catalogue map
by the paper's errors (gains −15 … +15 %, deadband shifts −3 … +4 %). The adaptive robust
controller (ARC) knows only the catalogue map. It adapts four parameters
θ = [θ1, θ2, θ3, θ4] (docs/model/controller.md, §Parameters and adaptation):

    θ1 = J_c / (J_c + m_L l_e²)       the payload's share of the inertia (1 without payload)
    θ2 = T_n / (J_c + m_L l_e²)       a slow disturbance torque
    θ3, θ4 = Q̃1n, Q̃2n                 the slow flow-map errors of the two chambers

so with J_c = 45 kg·m², l_e = 1.6 m and m_L = 25 kg the estimate θ̂1 should move from its
nominal 1 towards 45 / (45 + 25·1.6²) = 0.413 while the tracking error e = q − q_d shrinks.

The run is on the ideal model (``profile="ideal"``, the paper's equations exactly), where the
controller knows the machine; the default rig profile adds real hardware's imperfections and a
plant whose parameters differ from the controller's (docs/model/rig.md, §True parameters gives
the true θ there). ``metrics["theta_true"]`` holds the true values of either.

Run:  python examples/simulate_and_plot.py [--out DIR]
Prints the run's metrics and writes DIR/simulate_and_plot.png.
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

QUICK = os.environ.get("PROGVALVE_EXAMPLE_QUICK") == "1"  # short run for the test suite


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/examples"), help="output directory")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)

    # The default run is 12 s: two up/down cycles of the jerk-limited reference trajectory.
    cfg = fig3_config("arc", payload_kg=25.0, duration_s=4.0 if QUICK else 12.0, profile="ideal")
    res = progvalve.simulate(cfg)
    print(f"status: {res.status}")
    for name in ("e_max_rad", "e_final_rad", "e_rms_rad", "energy_j"):
        print(f"{name}: {res.metrics[name]:.6g}")

    theta1_true = res.metrics["theta_true"]["theta1"]  # J_c / (J_c + m_L l_e²) here
    s = res.series
    print(f"theta1_hat final: {s['theta1_hat'][-1]:.4f} (true {theta1_true:.4f})")

    fig, ax = plt.subplots(3, 1, sharex=True, figsize=(8, 7))
    ax[0].plot(s["t_s"], s["qd_rad"], "k--", label="q_d")
    ax[0].plot(s["t_s"], s["q_rad"], label="q")
    ax[0].set_ylabel("angle (rad)")
    ax[0].legend()
    ax[1].plot(s["t_s"], 1e3 * s["e_rad"], "r")
    ax[1].set_ylabel("e = q − q_d (mrad)")
    ax[2].plot(s["t_s"], s["theta1_hat"], label="θ̂1")
    ax[2].axhline(theta1_true, color="k", ls=":", label="θ1 true")
    ax[2].set_ylabel("θ̂1")
    ax[2].set_xlabel("t (s)")
    ax[2].legend()
    fig.suptitle("ARC, 25 kg, valve errors of the paper's experiment (ideal model)")
    fig.tight_layout()
    png = args.out / "simulate_and_plot.png"
    fig.savefig(png, dpi=100)
    print(f"wrote {png}")


if __name__ == "__main__":
    main()
