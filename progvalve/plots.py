"""Figures for the CLI and reports (matplotlib, imported lazily so the core stays light).

Engineer units on the axes: mrad for tracking errors, bar, L/min, %.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from progvalve.units import PA_PER_BAR, m3_s_to_lpm

if TYPE_CHECKING:
    from progvalve.experiments import Fig3Run
    from progvalve.flowmap import FlowMap


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_flowmap(fm: FlowMap, path: str | Path) -> None:
    """Family of curves: Q (L/min) against command (%) at each ΔP, cracking points marked."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for i, dp in enumerate(fm.dp_pa):
        ax.plot(
            fm.command_pct, m3_s_to_lpm(fm.q_m3_s[i]), marker=".", label=f"{dp / PA_PER_BAR:g} bar"
        )
    ax.plot(fm.cracking_pct, np.zeros_like(fm.cracking_pct), "kx", label="cracking")
    ax.set_xlabel("command (%)")
    ax.set_ylabel("flow (L/min)")
    ax.set_title(fm.name)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_fig3(runs: Sequence[Fig3Run], path: str | Path) -> None:
    """Tracking errors of ARC and DRC at 0 and 25 kg, as in the paper's Fig. 3."""
    plt = _pyplot()
    sel = [r for r in runs if r.controller in ("arc", "drc") and r.modes == "auto"]
    payloads = sorted({r.payload_kg for r in sel})
    fig, axes = plt.subplots(
        len(payloads) + 1, 1, figsize=(8, 2.6 * (len(payloads) + 1)), sharex=True
    )
    ref = sel[0].result.series
    axes[0].plot(ref["t_s"], ref["qd_rad"], "k", lw=1.2, label="q_d")
    axes[0].set_ylabel("q (rad)")
    axes[0].set_title("Desired trajectory and tracking errors (fig3 valve errors)")
    axes[0].grid(True, alpha=0.3)
    for ax, m in zip(axes[1:], payloads):
        for r in sel:
            if r.payload_kg == m:
                s = r.result.series
                ax.plot(s["t_s"], 1e3 * s["e_rad"], lw=1.0, label=r.controller.upper())
        ax.set_ylabel("e (mrad)")
        ax.set_title(f"payload {m:g} kg", fontsize=9)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
    axes[-1].set_xlabel("t (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_estimates(runs: Sequence[Fig3Run], path: str | Path) -> None:
    """θ̂1..θ̂4 and θ̂_Q of the ARC runs over time, with their bounds and each true θ the run
    defines (``metrics["theta_true"]``, docs/model/rig.md, §True parameters)."""
    plt = _pyplot()
    sel = [r for r in runs if r.controller == "arc" and r.modes == "auto"]
    names = [
        ("theta1_hat", "θ̂1 (payload)", 1.0),
        ("theta2_hat", "θ̂2 (rad/s²)", 1.0),
        ("theta3_hat", "θ̂3 = Q̃1n (L/min)", 6e4),
        ("theta4_hat", "θ̂4 = Q̃2n (L/min)", 6e4),
        ("thetaq_hat", "θ̂_Q (L/min)", 6e4),
    ]
    fig, axes = plt.subplots(len(names), 1, figsize=(8, 2.0 * len(names)), sharex=True)
    for r in sel:
        s = r.result.series
        b = r.result.metrics["theta_bounds"]
        truth = r.result.metrics.get("theta_true") or {}
        for j, (ax, (key, label, scale)) in enumerate(zip(axes, names)):
            (line,) = ax.plot(s["t_s"], scale * s[key], lw=1.0, label=f"{r.payload_kg:g} kg")
            true = truth.get(key.removesuffix("_hat"))
            if true is not None:
                ax.axhline(scale * true, color=line.get_color(), ls=":", lw=1)
            lo, hi = b["q"] if key == "thetaq_hat" else (b["lo"][min(j, 3)], b["hi"][min(j, 3)])
            ax.axhline(scale * lo, color="grey", ls="--", lw=0.8)
            ax.axhline(scale * hi, color="grey", ls="--", lw=0.8)
            ax.set_ylabel(label, fontsize=8)
            ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=8, loc="right")
    axes[0].set_title("ARC estimates (dashed: projection bounds, dotted: true θ)")
    axes[-1].set_xlabel("t (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
