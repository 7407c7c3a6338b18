"""Valve calibration from run data: each real valve's deviation from its catalogue map.

The paper adapts only the lumped chamber flow errors and names per-valve flow-map estimation
as future work; this module does it offline from logged runs. The chamber flow balances of
docs/model/boom.md, §The reference boom (paper eq. 2) give the flows that actually entered the
chambers over each controller
sample,

    Q1 = V1/β_e · ΔP1/Δt + A1 · Δx/Δt,        Q2 = A2 · Δx/Δt − V2/β_e · ΔP2/Δt,

and eq. (3) splits them over the valves the working mode had open:
Q1 = Qv2 − Qv1 − Qv3, Q2 = −Qv3 − Qv4 + Qv5. Each valve is modelled as its true-valve form
(docs/model/flowmaps.md, §Flow maps) Qvi = (1 + g_i) f_m(ΔP_i, u_i − s_i), and (g_i, s_i) of all
valves the data
exercised are fitted jointly by robust (soft-L1) nonlinear least squares. A valve with too few
open samples, or too narrow a command range to tell gain from deadband, is reported as not
identified instead of being given a number.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from progvalve.boom import BoomParams, kinematics, valve_pressure_drops
from progvalve.flowmap import FlowMap
from progvalve.units import M3_S_PER_LPM, PA_PER_BAR
from progvalve.valves import N_VALVES

FloatArray = NDArray[np.float64]

GAIN_BOUNDS = (-0.6, 1.0)
SHIFT_BOUNDS_PCT = (-20.0, 20.0)


@dataclass(frozen=True)
class ValveEstimate:
    """Estimated deviation of one valve (1-based ``valve``) and how well the data showed it."""

    valve: int
    identified: bool
    gain_error: float
    deadband_shift_pct: float
    gain_error_std: float
    deadband_shift_std_pct: float
    n_open_samples: int
    dp_range_bar: tuple[float, float]
    command_range_pct: tuple[float, float]
    reason: str | None = None
    """Why the valve could not be identified (None when it was)."""


@dataclass(frozen=True)
class CalibrationResult:
    """Per-valve estimates plus the fit's overall quality."""

    valves: tuple[ValveEstimate, ...]
    n_samples: int
    rms_residual_lpm: float
    """RMS of the chamber-flow residuals at the solution (L/min)."""


@dataclass(frozen=True)
class FlowSamples:
    """Per-interval measured chamber flows and valve inputs, shape (n,) or (5, n)."""

    q1_m3_s: FloatArray
    q2_m3_s: FloatArray
    dp_pa: FloatArray
    u_pct: FloatArray


def flow_samples(series: Mapping[str, FloatArray], boom: BoomParams) -> FlowSamples:
    """Chamber flows over each logged interval from the balances of eq. (2).

    The series must be logged at every controller sample (``log_every = 1``): the commands
    ``u*_pct`` at t_k act over [t_k, t_k+1]. Intervals with a pressure at the cavitation
    clamp or the piston at an end stop are dropped (the balance does not hold there).
    """
    t = np.asarray(series["t_s"], dtype=float)
    if t.size < 3:
        return FlowSamples(
            np.empty(0), np.empty(0), np.empty((N_VALVES, 0)), np.empty((N_VALVES, 0))
        )
    q = np.asarray(series["q_rad"], dtype=float)
    p1 = np.asarray(series["p1_pa"], dtype=float)
    p2 = np.asarray(series["p2_pa"], dtype=float)
    dt = np.diff(t)
    kin = [kinematics(boom, float(v)) for v in q]
    x = np.array([k.x_m for k in kin])
    v1 = np.array([k.v1_m3 for k in kin])
    v2 = np.array([k.v2_m3 for k in kin])
    s = x - boom.x_min_m
    v1m, v2m = 0.5 * (v1[1:] + v1[:-1]), 0.5 * (v2[1:] + v2[:-1])
    xdot = np.diff(x) / dt
    q1 = v1m / boom.beta_e_pa * np.diff(p1) / dt + boom.a1_m2 * xdot
    q2 = boom.a2_m2 * xdot - v2m / boom.beta_e_pa * np.diff(p2) / dt
    p1m, p2m = 0.5 * (p1[1:] + p1[:-1]), 0.5 * (p2[1:] + p2[:-1])
    dp = np.array(valve_pressure_drops(boom, p1m, p2m))
    u = np.array([np.asarray(series[f"u{i + 1}_pct"], dtype=float)[:-1] for i in range(N_VALVES)])
    ok = (
        (np.minimum(p1[1:], p1[:-1]) > 1.0e4)
        & (np.minimum(p2[1:], p2[:-1]) > 1.0e4)
        & (np.minimum(s[1:], s[:-1]) > 1.0e-4)
        & (np.maximum(s[1:], s[:-1]) < boom.stroke_m - 1.0e-4)
        & (u.max(axis=0) > 0.0)
    )
    return FlowSamples(q1[ok], q2[ok], dp[:, ok], u[:, ok])


def _model(
    params: FloatArray, samples: FlowSamples, maps: Sequence[FlowMap], free: Sequence[int]
) -> tuple[FloatArray, FloatArray]:
    g = np.zeros(N_VALVES)
    sh = np.zeros(N_VALVES)
    for j, i in enumerate(free):
        g[i], sh[i] = params[2 * j], params[2 * j + 1]
    qv = np.zeros_like(samples.u_pct)
    for i in range(N_VALVES):
        u = samples.u_pct[i]
        open_ = u > 0.0
        if open_.any():
            qv[i, open_] = (1.0 + g[i]) * maps[i].flow(samples.dp_pa[i, open_], u[open_] - sh[i])
    q1 = qv[1] - qv[0] - qv[2]
    q2 = -qv[2] - qv[3] + qv[4]
    return q1, q2


def calibrate(
    runs: Sequence[Mapping[str, FloatArray]],
    maps: FlowMap | Sequence[FlowMap],
    boom: BoomParams | None = None,
    *,
    min_open_samples: int = 200,
    min_command_span_pct: float = 5.0,
) -> CalibrationResult:
    """Estimate each valve's gain error and deadband shift from logged runs.

    Parameters
    ----------
    runs:
        Logged series of one or more runs (``SimResult.series``, logged at every sample).
    maps:
        The catalogue map of every valve (one map for all five, or five maps).
    min_open_samples, min_command_span_pct:
        A valve needs this many open samples and this command range above its cracking point
        to be identified; otherwise it is reported with ``identified=False`` and a reason.
    """
    b = boom or BoomParams()
    fmaps = tuple(maps) if not isinstance(maps, FlowMap) else (maps,) * N_VALVES
    parts = [flow_samples(r, b) for r in runs]
    samples = FlowSamples(
        np.concatenate([p.q1_m3_s for p in parts]),
        np.concatenate([p.q2_m3_s for p in parts]),
        np.concatenate([p.dp_pa for p in parts], axis=1),
        np.concatenate([p.u_pct for p in parts], axis=1),
    )
    coverage = []
    free: list[int] = []
    for i in range(N_VALVES):
        u = samples.u_pct[i]
        open_ = u > 0.0
        n_open = int(open_.sum())
        if n_open:
            dp_b = samples.dp_pa[i, open_] / PA_PER_BAR
            dpr = (float(dp_b.min()), float(dp_b.max()))
            ur = (float(u[open_].min()), float(u[open_].max()))
        else:
            dpr, ur = (math.nan, math.nan), (math.nan, math.nan)
        reason = None
        if n_open < min_open_samples:
            reason = f"valve {i + 1} was open in only {n_open} samples (need {min_open_samples})"
        elif ur[1] - ur[0] < min_command_span_pct:
            reason = (
                f"valve {i + 1} was commanded only within {ur[0]:.1f}–{ur[1]:.1f} %: "
                "gain and deadband cannot be told apart"
            )
        else:
            free.append(i)
        coverage.append((n_open, dpr, ur, reason))
    scale = 1.0 / M3_S_PER_LPM  # residuals in L/min

    def residuals(p: FloatArray) -> FloatArray:
        q1, q2 = _model(p, samples, fmaps, free)
        return np.concatenate([(q1 - samples.q1_m3_s) * scale, (q2 - samples.q2_m3_s) * scale])

    x0 = np.zeros(2 * len(free))
    std = np.full(2 * len(free), math.nan)
    rms = math.nan
    if free:
        lo = np.tile([GAIN_BOUNDS[0], SHIFT_BOUNDS_PCT[0]], len(free))
        hi = np.tile([GAIN_BOUNDS[1], SHIFT_BOUNDS_PCT[1]], len(free))
        sol = least_squares(
            residuals,
            x0,
            bounds=(lo, hi),
            loss="soft_l1",
            f_scale=0.3,
            x_scale=np.tile([0.1, 2.0], len(free)),
            diff_step=1e-4,
        )
        x0 = sol.x
        r = residuals(sol.x)
        rms = float(np.sqrt(np.mean(r * r)))
        m, n = r.size, sol.x.size
        jtj = sol.jac.T @ sol.jac
        sigma2 = float(r @ r) / max(m - n, 1)
        try:
            std = np.sqrt(np.diag(np.linalg.inv(jtj)) * sigma2)
        except np.linalg.LinAlgError:
            std = np.full(n, math.inf)
    elif samples.q1_m3_s.size:
        r = residuals(x0)
        rms = float(np.sqrt(np.mean(r * r)))
    ests = []
    for i, (n_open, dpr, ur, reason) in enumerate(coverage):
        if i in free:
            j = free.index(i)
            ests.append(
                ValveEstimate(
                    i + 1,
                    True,
                    float(x0[2 * j]),
                    float(x0[2 * j + 1]),
                    float(std[2 * j]),
                    float(std[2 * j + 1]),
                    n_open,
                    dpr,
                    ur,
                )
            )
        else:
            ests.append(
                ValveEstimate(i + 1, False, 0.0, 0.0, math.nan, math.nan, n_open, dpr, ur, reason)
            )
    return CalibrationResult(tuple(ests), int(samples.q1_m3_s.size), rms)


def calibrated_map(catalogue: FlowMap, est: ValveEstimate, name: str | None = None) -> FlowMap:
    """The catalogue map corrected by one valve's estimate: Q = (1 + g) f_m(ΔP, u − s).

    The grid keeps the catalogue's ΔP curves; its commands are the catalogue's commands shifted
    by s (so the corrected cracking point is a grid point) together with 0 and 100 %.
    """
    s = est.deadband_shift_pct if est.identified else 0.0
    g = est.gain_error if est.identified else 0.0
    shifted = catalogue.command_pct + s
    cmds = np.unique(np.clip(np.concatenate([[0.0, 100.0], shifted]), 0.0, 100.0))
    q = np.array(
        [(1.0 + g) * catalogue.flow(np.full(cmds.size, dp), cmds - s) for dp in catalogue.dp_pa]
    )
    q = np.maximum.accumulate(np.maximum(q, 0.0), axis=1)
    label = name or f"{catalogue.name} calibrated valve {est.valve}"
    comments = (
        f" Calibrated from run data: valve {est.valve}, gain_error {g:+.4f}, "
        f"deadband_shift_pct {s:+.3f} on catalogue map '{catalogue.name}'.",
        *catalogue.comments,
    )
    return FlowMap(
        name=label, command_pct=cmds, dp_pa=catalogue.dp_pa.copy(), q_m3_s=q, comments=comments
    )


@dataclass(frozen=True)
class AmplifierSettings:
    """What an engineer types into a valve amplifier, derived from a (calibrated) map.

    ``threshold_pct`` is the command where the valve starts to pass flow (I_min), ``max_pct``
    the command of full opening (I_max), ``rated_command_pct`` the command that passes the
    rated flow at the rated pressure drop (100 % if the valve cannot reach it). With a coil's
    max current the same settings are given in mA.
    """

    valve: int
    threshold_pct: float
    max_pct: float
    rated_flow_lpm: float
    rated_dp_bar: float
    rated_command_pct: float
    threshold_ma: float | None = None
    max_ma: float | None = None
    rated_command_ma: float | None = None


def amplifier_settings(
    fm: FlowMap,
    valve: int,
    *,
    rated_dp_bar: float = 14.0,
    rated_flow_lpm: float | None = None,
    max_current_ma: float | None = None,
) -> AmplifierSettings:
    """Amplifier settings of one valve from its map
    (conventions of docs/model/flowmaps.md, §Flow maps).

    ``rated_flow_lpm`` defaults to the map's flow at 100 % and ``rated_dp_bar``; a calibrated
    valve weaker than its catalogue is then given the catalogue's rated flow to aim for.
    """
    dp = rated_dp_bar * PA_PER_BAR
    q_rated = (
        rated_flow_lpm
        if rated_flow_lpm is not None
        else float(fm.max_flow_scalar(dp)) / M3_S_PER_LPM
    )
    u_rated = fm.command_for_flow_scalar(q_rated * M3_S_PER_LPM, dp)
    threshold = float(np.interp(dp, fm.dp_pa, fm.cracking_pct))
    open_cmds = fm.command_pct[fm.q_m3_s.max(axis=0) > 0.0]
    u_max = float(fm.command_pct[-1])
    if open_cmds.size:
        # full opening: the first command at which every curve has reached its top flow
        top = np.all(fm.q_m3_s >= fm.q_m3_s[:, -1:] * (1.0 - 1e-9), axis=0)
        u_max = float(fm.command_pct[int(np.argmax(top))])
    if max_current_ma is None:
        return AmplifierSettings(valve, threshold, u_max, q_rated, rated_dp_bar, u_rated)
    k = max_current_ma / 100.0
    return AmplifierSettings(
        valve,
        threshold,
        u_max,
        q_rated,
        rated_dp_bar,
        u_rated,
        threshold * k,
        u_max * k,
        u_rated * k,
    )


def amplifier_settings_csv(settings: Sequence[AmplifierSettings]) -> str:
    """The settings of several valves as a CSV parameter set (one row per valve)."""
    cols = [
        "valve",
        "threshold_pct",
        "max_pct",
        "rated_flow_lpm",
        "rated_dp_bar",
        "rated_command_pct",
        "threshold_ma",
        "max_ma",
        "rated_command_ma",
    ]
    lines = [",".join(cols)]
    for s in settings:
        vals = [getattr(s, c) for c in cols]
        lines.append(
            ",".join(
                "" if v is None else (str(v) if isinstance(v, int) else f"{v:.4f}") for v in vals
            )
        )
    return "\n".join(lines) + "\n"
