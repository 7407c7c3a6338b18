"""The plant's eigenvalues at states of real runs: what makes the plant step stiff.

Run from the repository root::

    python benchmarks/plant_stiffness.py [--every 10] [--profile rig]

From the runs of :func:`progvalve.steperror.accuracy_cases` (the fig3 scenario on the rig:
ARC, DRC and PID at 0 and 25 kg, and ARC with random valves and lags), at every ``--every``-th
sample, the Jacobian ∂f/∂x of :func:`progvalve.plant.plant_derivative` by central
differences (all columns), its eigenvalues λ, and per working mode: the largest |λ| (and
|hλ| at the 1 ms sample), the state that dominates its eigenvector, and the largest |λ| left
when the columns of the chamber and supply pressures are taken out (what ROS2's J leaves to
its explicit part, docs/model/simulation.md, §Stiffness).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from progvalve.modes import MODE_LABELS
from progvalve.plant import JACOBIAN_COLUMNS, PLANT_STATE, plant_derivative
from progvalve.steperror import accuracy_cases, sample_states
from progvalve.valves import N_VALVES


def jacobian(plant, hold, t_s: float, x: np.ndarray) -> np.ndarray:  # type: ignore[no-untyped-def]
    n = x.shape[0]
    jac = np.zeros((n, n))
    fp, fm = np.zeros(n), np.zeros(n)
    qv, aux = np.zeros(N_VALVES), np.zeros(2)
    for c in range(n):
        d = 1e-6 * abs(x[c]) + (1.0 if c in (2, 3, 4) else 1e-7)
        xp, xm = x.copy(), x.copy()
        xp[c] += d
        xm[c] -= d
        plant_derivative(plant, hold, t_s, xp, fp, qv, aux, False)
        plant_derivative(plant, hold, t_s, xm, fm, qv, aux, False)
        jac[:, c] = (fp - fm) / (2.0 * d)
    return jac


def shares(labels: list[str]) -> str:
    counts: dict[str, int] = {}
    for d in labels:
        counts[d] = counts.get(d, 0) + 1
    top = sorted(counts.items(), key=lambda kv: -kv[1])[:3]
    return ", ".join(f"{k} {v / len(labels):.0%}" for k, v in top)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--every", type=int, default=10)
    ap.add_argument("--profile", default="rig")
    args = ap.parse_args()
    names = PLANT_STATE._fields
    rows: dict[int, list[tuple[float, str, float, float, str, str]]] = {}
    for case, cfg in accuracy_cases(args.profile).items():
        smp = sample_states(cfg, args.every)
        n_x = smp.x.shape[1]
        cols = [c for c in JACOBIAN_COLUMNS if c < n_x]
        for i in range(len(smp.t_s)):
            jac = jacobian(smp.plant, smp.holds[i], smp.t_s[i], smp.x[i])
            if not np.all(np.isfinite(jac)):
                continue
            lam, vec = np.linalg.eig(jac)
            j = int(np.argmax(np.abs(lam)))
            # the dominant state of the stiffest mode, by the eigenvector's scaled entries
            scale = np.array([1.0, 1.0, 1e-7, 1e-7, 1e-7, *[1e-2] * 5, 1e6, 1e6])[:n_x]
            dom = names[int(np.argmax(np.abs(vec[:, j]) * scale))]
            rest = jac.copy()
            rest[:, cols] = 0.0
            lam_rest, vec_rest = np.linalg.eig(rest)
            jr = int(np.argmax(np.abs(lam_rest)))
            dom_rest = names[int(np.argmax(np.abs(vec_rest[:, jr]) * scale))]
            jp = int(np.argmax(lam.real))
            dom_pos = names[int(np.argmax(np.abs(vec[:, jp]) * scale))]
            rows.setdefault(int(smp.mode[i]), []).append(
                (float(np.abs(lam[j])), dom, float(np.abs(lam_rest[jr])), float(lam.real[jp]),
                 dom_rest, dom_pos)
            )  # fmt: skip
        print(f"{case}: {len(smp.t_s)} states", file=sys.stderr)
    print(
        "| mode | states | max abs(λ) 1/s | p99 abs(λ) | max abs(hλ), h = 1 ms | stiffest mode's "
        "dominant states | max abs(λ) without the pressure columns (dominant) "
        "| max Re λ (dominant) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for mode in sorted(rows):
        r = rows[mode]
        mags = np.array([a[0] for a in r])
        rest = np.array([a[2] for a in r])
        pos = np.array([a[3] for a in r])
        print(
            f"| {MODE_LABELS[mode]} | {len(r)} | {mags.max():.3g} | {np.percentile(mags, 99):.3g} "
            f"| {mags.max() * 1e-3:.2f} | {shares([a[1] for a in r])} | {rest.max():.3g} "
            f"({shares([a[4] for a in r])}) | {pos.max():.3g} ({r[int(np.argmax(pos))][5]}) |"
        )


if __name__ == "__main__":
    main()
