"""Calibrate the five valves from logged runs: each valve's gain error and deadband shift.

The controller works with the catalogue map f_m only; a calibration tells how each real valve
deviates from it, modelled as Q_vi = (1 + g_i) · f_m(ΔP_i, u_i − s_i). A log holds the boom
angle, both chamber pressures and the five commands at every 1 ms sample. From it the chamber
flow balances of paper eq. (2) give the flow that actually entered each chamber,

    Q1 = V1/β_e · dP1/dt + A1 · dx/dt,        Q2 = A2 · dx/dt − V2/β_e · dP2/dt,

eq. (3) splits them over the valves the working mode had open (Q1 = Qv2 − Qv1 − Qv3,
Q2 = −Qv3 − Qv4 + Qv5), and a robust least-squares fit finds every (g_i, s_i)
(docs/calibration.md, §Per-valve calibration). A valve the log never opened, or opened at
one command only, is reported as not identified rather than given a number.

Where the logs come from: ``--log FILE.csv`` reads logs with the logged series' names and SI
units, one column each (``t_s, q_rad, p1_pa, p2_pa, u1_pct … u5_pct, mode, ...``, as written by
``progvalve run --series`` or ``GET /api/runs/{id}/series.csv``). Without ``--log`` the script
makes its own: four simulated DRC runs over most of the stroke, slow and fast, with and
without regeneration, on valves with the paper's errors, on the ideal model
(``profile="ideal"``: exact sensors, no lag or hysteresis) — so the estimates can be checked
against the truth. Then it runs DRC once with the catalogue map and once believing the
calibrated maps, and compares the final tracking error.

Run:  python examples/calibrate_from_log.py [--log FILE.csv ...] [--out DIR]
Prints the estimates, writes DIR/valve<i>_calibrated.csv and DIR/amplifier.csv.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

import progvalve
from progvalve.calibration import (
    amplifier_settings,
    amplifier_settings_csv,
    calibrate,
    calibrated_map,
)
from progvalve.experiments import FIG3_GAIN_ERRORS, FIG3_SHIFTS_PCT, fig3_config

QUICK = os.environ.get("PROGVALVE_EXAMPLE_QUICK") == "1"  # shorter runs for the test suite


def read_log(path: Path) -> dict[str, np.ndarray]:
    """A log CSV with one column per series (header = series names, SI units)."""
    table = np.genfromtxt(path, delimiter=",", names=True, comments="#")
    return {name: np.asarray(table[name], dtype=float) for name in table.dtype.names or ()}


def simulated_logs(duration_s: float) -> list[dict[str, np.ndarray]]:
    """Four DRC runs that open every valve over a wide range of commands and ΔP."""
    logs = []
    for modes in ("auto", "standard"):
        for v_max in (0.4, 1.0):
            traj = progvalve.TrajectoryParams(v_max_rad_s=v_max, q_start_rad=-0.4, q_end_rad=0.65)
            cfg = fig3_config(
                "drc", 25.0, modes=modes, trajectory=traj, duration_s=duration_s, profile="ideal"
            )
            logs.append(progvalve.simulate(cfg).series)
    return logs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", type=Path, action="append", help="a logged run (CSV); repeatable")
    ap.add_argument("--out", type=Path, default=Path("out/examples"), help="output directory")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)

    catalogue = progvalve.load_default_flowmap()
    logs = [read_log(p) for p in args.log] if args.log else simulated_logs(7.0 if QUICK else 12.0)
    result = calibrate(logs, catalogue)
    print(f"samples: {result.n_samples}, rms flow residual {result.rms_residual_lpm:.3g} L/min")

    # the calibrated map of each identified valve: catalogue grid, shifted and scaled
    maps = tuple(
        calibrated_map(catalogue, est) if est.identified else catalogue for est in result.valves
    )
    for est, fm in zip(result.valves, maps, strict=True):
        if not est.identified:
            print(f"valve {est.valve}: not identified ({est.reason})")
            continue
        line = (
            f"valve {est.valve}: gain_error {est.gain_error:+.4f} ± {est.gain_error_std:.4f}, "
            f"deadband_shift_pct {est.deadband_shift_pct:+.3f} ± {est.deadband_shift_std_pct:.3f}"
        )
        if not args.log:  # the simulated valves' truth
            i = est.valve - 1
            line += f"  (true {FIG3_GAIN_ERRORS[i]:+.2f}, {FIG3_SHIFTS_PCT[i]:+.1f})"
        print(line)
        (args.out / f"valve{est.valve}_calibrated.csv").write_text(fm.to_csv())

    # threshold, full-opening and rated-flow commands a technician enters in the amplifier
    settings = [amplifier_settings(fm, est.valve) for est, fm in zip(result.valves, maps)]
    (args.out / "amplifier.csv").write_text(amplifier_settings_csv(settings))
    print(f"wrote {args.out}/valve<i>_calibrated.csv and {args.out / 'amplifier.csv'}")

    if args.log:
        return
    # What the calibration is for: the controller believes the calibrated maps (the true
    # valves stay what they are). DRC cannot adapt, so it shows the map error most plainly.
    cfg = fig3_config("drc", 0.0, duration_s=4.0 if QUICK else 12.0, profile="ideal")
    before = progvalve.simulate(cfg).metrics["e_final_rad"]
    after = progvalve.simulate(cfg, controller_maps=maps).metrics["e_final_rad"]
    print(f"DRC 0 kg e_final_rad: catalogue map {before:.4g}, calibrated maps {after:.4g}")


if __name__ == "__main__":
    main()
