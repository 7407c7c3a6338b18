"""Figures for the CLI and reports (matplotlib, imported lazily so the core stays light).

Engineer units on the axes: mrad for tracking errors, bar, L/min, %.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from progvalve.units import PA_PER_BAR, m3_s_to_lpm

if TYPE_CHECKING:
    from progvalve.experiments import Fig3Run, RobustnessResult
    from progvalve.flowmap import FlowMap


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _profile(runs: Sequence[Fig3Run]) -> str:
    """The profile of the runs ("rig", "ideal", or both names when they differ)."""
    return "/".join(sorted({r.profile for r in runs}))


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
    axes[0].set_title(
        f"Desired trajectory and tracking errors (fig3 valve errors, {_profile(sel)} profile)"
    )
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
    axes[0].set_title(
        f"ARC estimates, {_profile(sel)} profile (dashed: projection bounds, dotted: true θ)"
    )
    axes[-1].set_xlabel("t (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_robustness(res: RobustnessResult, path: str | Path) -> None:
    """Heat maps of the robustness map, one column of panels per payload, lag × rate factor.

    Top row: ARC/DRC ratio of ``e_final`` (log colour scale, < 1 where ARC ends closer);
    bottom row: θ̂1 error at the end of the run (θ̂1 − θ1). Each cell is annotated with its
    value, ``b`` marking a θ̂1 at a projection bound and ``fail`` a run that failed.
    """
    from matplotlib.colors import LogNorm, Normalize, TwoSlopeNorm

    from progvalve.experiments import THETA1_TOLERANCE

    plt = _pyplot()
    lags, factors, payloads = res.lags_ms, res.rate_factors, res.payloads_kg
    cell = {(r["lag_ms"], r["rate_factor"], r["payload_kg"]): r for r in res.rows}

    def grid(m: float, key: str) -> np.ndarray:
        return np.array([[float(cell[(lag, f, m)][key]) for lag in lags] for f in factors])

    ratios = np.array([grid(m, "e_final_ratio") for m in payloads])
    errors = np.array([grid(m, "theta1_error") for m in payloads])
    finite = ratios[np.isfinite(ratios) & (ratios > 0)]
    lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.1, 10.0)
    span = max(abs(np.log10(lo)), abs(np.log10(hi)), 0.1)
    ratio_norm = LogNorm(vmin=10.0**-span, vmax=10.0**span)
    emax = float(np.nanmax(np.abs(errors[np.isfinite(errors)]))) if np.isfinite(errors).any() else 1
    error_norm = TwoSlopeNorm(vcenter=0.0, vmin=-max(emax, 1e-3), vmax=max(emax, 1e-3))
    ripple = np.array([grid(m, "arc_p_ripple_mpa") for m in payloads])
    rmax = float(np.nanmax(ripple)) if np.isfinite(ripple).any() else 0.1
    ripple_norm = Normalize(vmin=0.0, vmax=max(rmax, 0.1))
    n = len(payloads)
    fig, axes = plt.subplots(
        3, n, figsize=(3.6 * n + 1.2, 9.4), squeeze=False, layout="constrained"
    )
    rows = (
        (ratios, ratio_norm, "RdYlGn_r", "e_final ARC/DRC", "{:.2g}"),
        (errors, error_norm, "coolwarm", "θ̂1 − θ1 at the end", "{:+.2f}"),
        (ripple, ripple_norm, "magma_r", "ARC pressure ripple (MPa)", "{:.3f}"),
    )
    for i, (data, norm, cmap, label, fmt) in enumerate(rows):
        image = None
        for j, m in enumerate(payloads):
            ax = axes[i][j]
            shown = np.where(np.isfinite(data[j]), data[j], np.nan)
            image = ax.imshow(shown, cmap=cmap, norm=norm, aspect="auto", origin="lower")
            for a, f in enumerate(factors):
                for b, lag in enumerate(lags):
                    r = cell[(lag, f, m)]
                    v = data[j][a][b]
                    text = fmt.format(v) if np.isfinite(v) else "inf"
                    if r["status"] != "done":
                        text = "fail"
                    elif i == 1 and r["theta1_at_bound"]:
                        text += " b"
                    dark = cmap == "magma_r" and np.isfinite(v) and norm(v) > 0.6
                    colour = "white" if dark else "black"
                    ax.text(b, a, text, ha="center", va="center", fontsize=7, color=colour)
            ax.set_xticks(range(len(lags)), [f"{v:g}" for v in lags])
            ax.set_yticks(range(len(factors)), [f"{v:g}" for v in factors])
            ax.set_xlabel("valve lag (ms)", fontsize=8)
            if j == 0:
                ax.set_ylabel("adaptation-rate factor", fontsize=8)
            ax.set_title(f"{label}, {m:g} kg", fontsize=9)
        fig.colorbar(image, ax=list(axes[i]), shrink=0.9)
    s = res.summary
    fig.suptitle(
        f"ARC robustness, {res.profile} profile, fig3 valve errors: ARC e_final ≤ DRC in "
        f"{s['arc_not_worse_fraction']:.0%} of cells "
        f"(e_rms: {s['arc_rms_not_worse_fraction']:.0%}), "
        f"|θ̂1 error| ≤ {THETA1_TOLERANCE:g} in {s['theta1_converged_fraction']:.0%}, "
        f"ripple ≤ {s['arc_ripple_max_mpa']:.3f} MPa",
        fontsize=10,
    )
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_valve_calibration(
    catalogue: FlowMap,
    calibrated: FlowMap | None,
    estimate: dict[str, Any],
    path: str | Path,
) -> None:
    """One valve's calibration: Q (L/min) against command (%) at the catalogue's ΔP curves,
    catalogue dashed and calibrated solid, the commands and ΔP the data covered shaded, the
    estimate with its standard errors in the title (``estimate`` as the service stores it)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5))

    def pair(key: str) -> tuple[float, float]:
        r = estimate.get(key) or (None, None)
        return tuple(np.nan if v is None else float(v) for v in r)  # type: ignore[return-value]

    lo_dp, hi_dp = pair("dp_range_bar")
    lo_u, hi_u = pair("command_range_pct")
    if np.isfinite(lo_u) and np.isfinite(hi_u):
        ax.axvspan(lo_u, hi_u, color="0.92", zorder=0, label="commands in the data")
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, dp in enumerate(catalogue.dp_pa):
        c = colours[i % len(colours)]
        bar = dp / PA_PER_BAR
        covered = np.isfinite(lo_dp) and lo_dp * 0.8 <= bar <= hi_dp * 1.25
        ax.plot(
            catalogue.command_pct,
            m3_s_to_lpm(catalogue.q_m3_s[i]),
            ls="--",
            lw=1.0,
            color=c,
            alpha=1.0 if covered else 0.35,
            label=f"{bar:g} bar" if calibrated is None else None,
        )
        if calibrated is not None:
            j = int(np.argmin(np.abs(calibrated.dp_pa - dp)))
            ax.plot(
                calibrated.command_pct,
                m3_s_to_lpm(calibrated.q_m3_s[j]),
                lw=1.6,
                color=c,
                alpha=1.0 if covered else 0.35,
                label=f"{bar:g} bar",
            )
    valve = int(estimate["valve"])
    if estimate.get("identified"):

        def std(key: str, scale: float = 1.0) -> str:
            # a standard error the fit could not bound is stored as null (JSON has no inf)
            v = estimate.get(key)
            return "?" if v is None or not math.isfinite(float(v)) else f"{scale * float(v):.2f}"

        title = (
            f"valve {valve}: gain error {100 * estimate['gain_error']:+.2f} ± "
            f"{std('gain_error_std', 100.0)} %, shift "
            f"{estimate['deadband_shift_pct']:+.2f} ± {std('deadband_shift_std_pct')} %"
        )
    else:
        title = f"valve {valve}: not identified"
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("command (%)")
    ax.set_ylabel("flow (L/min)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, title="dashed: catalogue, solid: calibrated", title_fontsize=7)
    if not estimate.get("identified") and estimate.get("reason"):
        ax.text(0.02, 0.95, str(estimate["reason"]), transform=ax.transAxes, fontsize=8, va="top")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_validation(
    series: dict[str, Any], fits: dict[str, Any], path: str | Path, title: str = ""
) -> None:
    """Predicted against measured chamber pressures (bar) of a model validation, with the
    fit of each chamber; ``series`` has ``t_s``, ``p1_meas_pa``, ``p1_pred_pa``,
    ``p2_meas_pa``, ``p2_pred_pa``."""
    plt = _pyplot()
    fig, axes = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
    t = np.asarray(series["t_s"], dtype=float)
    for ax, side, name in zip(axes, ("p1", "p2"), ("P1 (head)", "P2 (rod)")):
        meas = np.asarray(series[f"{side}_meas_pa"], dtype=float) / PA_PER_BAR
        pred = np.asarray(series[f"{side}_pred_pa"], dtype=float) / PA_PER_BAR
        ax.plot(t, meas, lw=1.0, color="k", label="measured")
        ax.plot(t, pred, lw=1.2, ls="--", color="tab:red", label="predicted")
        fit = fits.get(f"fit_{side}_pct")
        shown = "–" if fit is None or not np.isfinite(fit) else f"{fit:.1f} %"
        ax.set_ylabel(f"{name} (bar)")
        ax.set_title(f"{name}: fit {shown}", fontsize=9)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
    axes[-1].set_xlabel("t (s)")
    fig.suptitle(
        title
        or "chamber pressures: measured and predicted "
        "(fit = 100·(1 − ‖y − ŷ‖/‖y − ȳ‖); negative: worse than the mean)",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_tuning(history: Sequence[dict[str, float]], default_cost: float, path: str | Path) -> None:
    """The cost of every evaluation of a gain search and the best so far, against the cost
    of the default gains."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    costs = np.array([h["cost"] for h in history], dtype=float)
    k = np.arange(1, costs.size + 1)
    ax.plot(k, costs, "o", ms=3, color="0.5", label="evaluation")
    if costs.size:
        ax.plot(
            k,
            np.minimum.accumulate(np.minimum(costs, default_cost)),
            color="tab:blue",
            label="best so far",
        )
    ax.axhline(default_cost, color="k", ls="--", lw=0.8, label="default gains")
    ax.set_xlabel("evaluation")
    ax.set_ylabel("cost (1 = default gains per term)")
    ax.set_yscale("log")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
