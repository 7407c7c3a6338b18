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

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from progvalve.boom import BoomParams, chamber_flows, kinematics, valve_pressure_drops
from progvalve.flowmap import FlowMap
from progvalve.jit import python_version
from progvalve.units import M3_S_PER_LPM, PA_PER_BAR
from progvalve.valves import (
    N_VALVES,
    catalogue_command,
    deviation_record,
    true_flows,
    true_gain,
)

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


def _chamber_flows(qv: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Q1, Q2 of eq. (3) from the valve flows ``qv`` (5, n): the kernel
    :func:`~progvalve.boom.chamber_flows` run uncompiled on the arrays."""
    q1, q2 = python_version(chamber_flows)(qv)
    return np.asarray(q1, dtype=np.float64), np.asarray(q2, dtype=np.float64)


def _model(
    params: FloatArray, samples: FlowSamples, maps: Sequence[FlowMap], free: Sequence[int]
) -> tuple[FloatArray, FloatArray]:
    """Chamber flows of eq. (3) through the true valves of parameters ``params`` (the (g, s)
    pairs of the ``free`` valves, the catalogue for the others)."""
    g = np.zeros(N_VALVES)
    sh = np.zeros(N_VALVES)
    for j, i in enumerate(free):
        g[i], sh[i] = params[2 * j], params[2 * j + 1]
    qv = true_flows(tuple(maps), deviation_record(g, sh), samples.dp_pa, samples.u_pct)
    return _chamber_flows(qv)


def _fit_spread(jac: FloatArray, r: FloatArray) -> tuple[float, FloatArray]:
    """(rms residual, standard errors) of a least-squares fit from its Jacobian and residuals:
    σ² = rᵀr/(m − n), std = √diag((JᵀJ)⁻¹ σ²), inf where JᵀJ is singular."""
    rms = float(np.sqrt(np.mean(r * r)))
    sigma2 = float(r @ r) / max(r.size - jac.shape[1], 1)
    try:
        std = np.sqrt(np.abs(np.diag(np.linalg.inv(jac.T @ jac))) * sigma2)
    except np.linalg.LinAlgError:
        std = np.full(jac.shape[1], math.inf)
    return rms, std


@dataclass(frozen=True)
class ValveCoverage:
    """How well data exercised one valve (1-based ``valve``): its open samples, their ΔP
    (bar) and command (%) ranges, and why it cannot be identified (None when it can)."""

    valve: int
    n_open_samples: int
    dp_range_bar: tuple[float, float]
    command_range_pct: tuple[float, float]
    reason: str | None

    @property
    def identifiable(self) -> bool:
        return self.reason is None


def valve_coverage(
    u_pct: FloatArray,
    dp_pa: FloatArray,
    used: NDArray[np.bool_] | None = None,
    *,
    min_open_samples: int = 200,
    min_command_span_pct: float = 5.0,
) -> tuple[ValveCoverage, ...]:
    """Per valve, its coverage over the samples ``used`` (all when None) of commands ``u_pct``
    and pressure drops ``dp_pa``, both of shape (5, n).

    A valve is identifiable with at least ``min_open_samples`` open samples (u > 0) and a
    command span of at least ``min_command_span_pct`` over them: below that its gain and
    deadband cannot be told apart.
    """
    out = []
    for i in range(N_VALVES):
        u = u_pct[i]
        open_ = u > 0.0 if used is None else (u > 0.0) & used
        n_open = int(open_.sum())
        if n_open:
            dp_b = dp_pa[i, open_] / PA_PER_BAR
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
        out.append(ValveCoverage(i + 1, n_open, dpr, ur, reason))
    return tuple(out)


@dataclass(frozen=True)
class Fit:
    """A robust least-squares fit: the parameters, their standard errors (NaN when nothing
    was fitted) and the RMS residual (NaN without data)."""

    x: FloatArray
    std: FloatArray
    rms: float


def fit_soft_l1(
    residuals: Callable[[FloatArray], FloatArray],
    x0: FloatArray,
    bounds: tuple[FloatArray, FloatArray],
    x_scale: FloatArray,
    *,
    have_data: bool,
) -> Fit:
    """Minimise the soft-L1 loss of ``residuals`` (L/min, scale 0.3) from ``x0`` within
    ``bounds``, with its spread from the Jacobian (:func:`_fit_spread`); with no parameter
    to fit only the RMS residual at ``x0`` is given."""
    std = np.full(x0.size, math.nan)
    if have_data and x0.size:
        sol = least_squares(
            residuals,
            x0,
            bounds=bounds,
            loss="soft_l1",
            f_scale=0.3,
            x_scale=x_scale,
            diff_step=1e-4,
        )
        rms, std = _fit_spread(sol.jac, residuals(sol.x))
        return Fit(sol.x, std, rms)
    if have_data:
        r = residuals(x0)
        return Fit(x0, std, float(np.sqrt(np.mean(r * r))))
    return Fit(x0, std, math.nan)


def _valve_estimates(
    coverage: Sequence[ValveCoverage], free: Sequence[int], x: FloatArray, std: FloatArray
) -> list[ValveEstimate]:
    """One :class:`ValveEstimate` per valve: the fitted (g, s) pairs of the ``free`` valves
    (0-based), stored in ``x`` in their order, and "not identified" with its reason for the
    others."""
    ests = []
    for i, c in enumerate(coverage):
        n_open, dpr, ur = c.n_open_samples, c.dp_range_bar, c.command_range_pct
        if i in free:
            j = free.index(i)
            ests.append(
                ValveEstimate(
                    i + 1,
                    True,
                    float(x[2 * j]),
                    float(x[2 * j + 1]),
                    float(std[2 * j]),
                    float(std[2 * j + 1]),
                    n_open,
                    dpr,
                    ur,
                )
            )
        else:
            ests.append(
                ValveEstimate(i + 1, False, 0.0, 0.0, math.nan, math.nan, n_open, dpr, ur, c.reason)
            )
    return ests


def _valve_bounds(n_free: int) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(lower, upper bounds, scales) of the (g, s) pairs of ``n_free`` valves."""
    return (
        np.tile([GAIN_BOUNDS[0], SHIFT_BOUNDS_PCT[0]], n_free),
        np.tile([GAIN_BOUNDS[1], SHIFT_BOUNDS_PCT[1]], n_free),
        np.tile([0.1, 2.0], n_free),
    )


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
    coverage = valve_coverage(
        samples.u_pct,
        samples.dp_pa,
        min_open_samples=min_open_samples,
        min_command_span_pct=min_command_span_pct,
    )
    free = [i for i, c in enumerate(coverage) if c.identifiable]
    scale = 1.0 / M3_S_PER_LPM  # residuals in L/min

    def residuals(p: FloatArray) -> FloatArray:
        q1, q2 = _model(p, samples, fmaps, free)
        return np.concatenate([(q1 - samples.q1_m3_s) * scale, (q2 - samples.q2_m3_s) * scale])

    lo, hi, xs = _valve_bounds(len(free))
    fit = fit_soft_l1(
        residuals, np.zeros(2 * len(free)), (lo, hi), xs, have_data=samples.q1_m3_s.size > 0
    )
    ests = _valve_estimates(coverage, free, fit.x, fit.std)
    return CalibrationResult(tuple(ests), int(samples.q1_m3_s.size), fit.rms)


def calibrated_map(catalogue: FlowMap, est: ValveEstimate, name: str | None = None) -> FlowMap:
    """The catalogue map corrected by one valve's estimate: Q = (1 + g) f_m(ΔP, u − s).

    The grid keeps the catalogue's ΔP curves; its commands are the catalogue's commands shifted
    by s (so the corrected cracking point is a grid point) together with 0 and 100 %.
    """
    s = est.deadband_shift_pct if est.identified else 0.0
    g = est.gain_error if est.identified else 0.0
    shifted = catalogue.command_pct + s
    cmds = np.unique(np.clip(np.concatenate([[0.0, 100.0], shifted]), 0.0, 100.0))
    dev = deviation_record([g], [s])
    gain_of, command_of = python_version(true_gain), python_version(catalogue_command)
    q = np.array(
        [
            gain_of(dev, 0, catalogue.flow(np.full(cmds.size, dp), command_of(dev, 0, cmds)))
            for dp in catalogue.dp_pa
        ]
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


# -- calibration from a measured log ------------------------------------------------------------

MODE_VALVES = {"SE": (2, 5), "HSRE": (2, 3), "SR": (4, 1), "LSRR": (3, 1), "HOLD": ()}
"""The valves (1-based) each working mode opens (docs/model/modes.md, §Working modes)."""


def infer_modes(u_pct: FloatArray) -> NDArray[np.int64]:
    """The working mode of each sample from which valves are open (docs/calibration.md,
    §Calibration from a measured log), as :class:`~progvalve.modes.Mode` values.

    ``u_pct`` has shape (5, n). Valve 3 open: HSRE with valve 2, else LSRR; otherwise valve 5
    or 2 open (extending side): SE; valve 4 or 1 open: SR; none open: HOLD. Within a mode a
    chamber flow of the opposite sign uses that chamber's other valve, so SE may open 4 for 5
    and SR may open 2 for 1; the rod side decides in those cases.
    """
    from progvalve.modes import Mode

    o = np.asarray(u_pct) > 0.0
    out = np.full(o.shape[1], int(Mode.HOLD), dtype=np.int64)
    out[o[0] | o[3]] = int(Mode.SR)
    out[o[4] | (o[1] & ~o[3])] = int(Mode.SE)
    out[o[2] & ~o[1]] = int(Mode.LSRR)
    out[o[2] & o[1]] = int(Mode.HSRE)
    return out


def effective_commands(
    t_s: FloatArray, u_pct: FloatArray, lag_s: float, hysteresis_pct: float
) -> FloatArray:
    """The valves' openings after their play and lag (docs/model/valves.md), from the logged
    commands held between samples: the same play and lag kernels the plant uses."""
    from progvalve.valves import valve_lag, valve_play

    u = np.asarray(u_pct, dtype=np.float64)
    out = np.empty_like(u)
    dt = np.diff(np.asarray(t_s, dtype=np.float64))
    half = 0.5 * hysteresis_pct
    for i in range(u.shape[0]):
        play = eff = float(u[i, 0])
        out[i, 0] = eff
        ui = u[i].tolist()
        for k in range(1, u.shape[1]):
            # the command of sample k−1 acted over [t_{k−1}, t_k]
            play = float(valve_play(ui[k - 1], play, half))
            eff = float(valve_lag(play, eff, lag_s, float(dt[k - 1])))
            out[i, k] = eff
    return out


@dataclass(frozen=True)
class LogCoverage:
    """What one log of a calibration contributed: its kept windows, its working modes and
    per valve the coverage of that log alone (``identifiable``: it alone would identify the
    valve)."""

    n_samples: int
    n_windows: int
    mode_source: str
    mode_samples: dict[str, int]
    valves: tuple[ValveCoverage, ...]


@dataclass(frozen=True)
class LogCalibration:
    """A calibration from one or several measured logs: the valves plus the plant parameters
    fitted with them, and how the working modes were known."""

    result: CalibrationResult
    beta_e_pa: float
    """Effective bulk modulus (the nominal one when not fitted)."""
    beta_e_std_pa: float
    leakage_m3_s_pa: float
    """Internal leakage coefficient across the piston (0 when not fitted)."""
    leakage_std_m3_s_pa: float
    air_fraction: float
    """Entrained-air fraction at atmospheric pressure (docs/model/rig.md, §Entrained air)."""
    air_fraction_std: float
    sensor_delay_s: float
    """Delay of the logged sensor series behind the commands (filters and sampling)."""
    sensor_delay_std_s: float
    lag_s: float
    hysteresis_pct: float
    window_s: float
    n_windows: int
    mode_source: str
    """``"logged"`` (the logs' mode column), ``"inferred"`` (from the commands) or, for logs
    of both kinds, ``"mixed"``."""
    mode_samples: dict[str, int]
    mode_mismatch_samples: int = 0
    """Samples where the logged mode and the open valves disagree (0 when inferred)."""
    logs: tuple[LogCoverage, ...] = ()
    """Per log fitted, in order: its windows, modes and what it alone shows of each valve
    (which log identified which valve)."""

    def plant_parameters(self) -> dict[str, float]:
        """The plant parameters the fit identified or assumed, SI, with standard errors (0
        for one not fitted): what a model of this machine needs beside the valves' maps
        (docs/calibration.md, §Model validation)."""
        return {
            "beta_e_pa": self.beta_e_pa,
            "beta_e_std_pa": self.beta_e_std_pa,
            "air_fraction": self.air_fraction,
            "air_fraction_std": self.air_fraction_std,
            "leakage_m3_s_pa": self.leakage_m3_s_pa,
            "leakage_std_m3_s_pa": self.leakage_std_m3_s_pa,
            "sensor_delay_s": self.sensor_delay_s,
            "sensor_delay_std_s": self.sensor_delay_std_s,
            "lag_s": self.lag_s,
            "hysteresis_pct": self.hysteresis_pct,
        }


@dataclass(frozen=True, eq=False)
class LogSeries:
    """A log's SI series as the calibration reads them, and its working modes.

    ``u_pct`` has shape (5, n), the other series (n,). ``modes`` are
    :class:`~progvalve.modes.Mode` values: the log's own column (``mode_source ==
    "logged"``) or inferred from the open valves (:func:`infer_modes`, ``"inferred"``).
    """

    t_s: FloatArray
    q_rad: FloatArray
    p1_pa: FloatArray
    p2_pa: FloatArray
    ps_pa: FloatArray
    pr_pa: FloatArray
    u_pct: FloatArray
    modes: NDArray[np.int64]
    mode_source: str
    mode_mismatch_samples: int

    @property
    def n(self) -> int:
        return int(self.t_s.size)

    def mode_samples(self) -> dict[str, int]:
        """Samples per working mode, by name."""
        from progvalve.modes import Mode

        return {m.name: int(np.sum(self.modes == int(m))) for m in Mode}


def log_series(log: Any, boom: BoomParams) -> LogSeries:
    """The SI series of ``log`` (a :class:`~progvalve.measured_log.MeasuredLog` or a mapping of
    its series) with the boom's P_s and P_r where it has no ``ps_pa`` / ``pr_pa``, and its
    working modes: the logged ``mode`` when present, else :func:`infer_modes`; with a logged
    column, the samples where it disagrees with the open valves are counted."""
    s = log.series if hasattr(log, "series") else log
    t = np.asarray(s["t_s"], dtype=float)
    n = t.size
    ps = np.asarray(s["ps_pa"], dtype=float) if "ps_pa" in s else np.full(n, boom.p_supply_pa)
    pr = np.asarray(s["pr_pa"], dtype=float) if "pr_pa" in s else np.full(n, boom.p_tank_pa)
    u = np.array([np.asarray(s[f"u{i + 1}_pct"], dtype=float) for i in range(N_VALVES)])
    inferred = infer_modes(u)
    logged = s.get("mode")
    if logged is not None:
        modes = np.asarray(logged).astype(np.int64)
        mismatch, source = int(np.sum(modes != inferred)), "logged"
    else:
        modes, mismatch, source = inferred, 0, "inferred"
    return LogSeries(
        t,
        np.asarray(s["q_rad"], dtype=float),
        np.asarray(s["p1_pa"], dtype=float),
        np.asarray(s["p2_pa"], dtype=float),
        ps,
        pr,
        u,
        modes,
        source,
        mismatch,
    )


BALANCE_MIN_PA = 2.0e5
"""Windows with a chamber below this pressure are left out (cavitation, air release)."""
BALANCE_MAX_PA = 0.95 * 21.0e6
"""... or above this one (near the line relief, docs/model/rig.md, §Line reliefs)."""
BALANCE_END_STOP_M = 1.0e-3
"""... or with the piston this close to an end stop."""


class BalanceWindows:
    """Windows of samples over which the chamber balances of eq. (2) are integrated, and the
    kinematics (docs/model/boom.md, §Kinematics) of every sample.

    Window k spans the samples ``starts[k] … ends[k]``; ``x_m``, ``v1_m3``, ``v2_m3`` have
    shape (n,), ``dt_s`` (n − 1,), ``duration_s`` one value per window.
    """

    def __init__(
        self,
        starts: NDArray[np.int64],
        ends: NDArray[np.int64],
        t_s: FloatArray,
        x_m: FloatArray,
        v1_m3: FloatArray,
        v2_m3: FloatArray,
    ) -> None:
        self.starts, self.ends = starts, ends
        self.x_m, self.v1_m3, self.v2_m3 = x_m, v1_m3, v2_m3
        self.dt_s: FloatArray = np.diff(t_s)
        self.duration_s: FloatArray = t_s[ends] - t_s[starts]

    @property
    def n_windows(self) -> int:
        return int(self.starts.size)

    def sum(self, per_interval: FloatArray) -> FloatArray:
        """Per window, the sum of ``per_interval`` (one value per sampling interval)."""
        c: FloatArray = np.concatenate([[0.0], np.cumsum(per_interval)])
        out: FloatArray = c[self.ends] - c[self.starts]
        return out

    def trapezoid(self, per_sample: FloatArray) -> FloatArray:
        """Per window, the trapezoidal integral over time of ``per_sample``."""
        return self.sum(0.5 * (per_sample[1:] + per_sample[:-1]) * self.dt_s)

    def used_samples(self) -> NDArray[np.bool_]:
        """True for the samples that start an interval of a window (shape (n,))."""
        in_win = np.zeros(self.x_m.size, dtype=bool)
        for a, e in zip(self.starts.tolist(), self.ends.tolist(), strict=True):
            in_win[a:e] = True
        return in_win


def balance_windows(series: LogSeries, boom: BoomParams, window_s: float) -> BalanceWindows:
    """Consecutive windows of ``window_s`` (a whole number of median intervals, at least one)
    over the log, less those with a sample where the balance does not hold: a chamber below
    :data:`BALANCE_MIN_PA` or above :data:`BALANCE_MAX_PA`, the piston within
    :data:`BALANCE_END_STOP_M` of an end stop."""
    kin = [kinematics(boom, float(v)) for v in series.q_rad]
    x = np.array([k.x_m for k in kin])
    v1 = np.array([k.v1_m3 for k in kin])
    v2 = np.array([k.v2_m3 for k in kin])
    n = series.n
    dt = np.diff(series.t_s)
    med = float(np.median(dt)) if dt.size else 1.0
    w = max(round(window_s / med), 1)
    starts = np.arange(0, n - w, w)
    ends = starts + w
    stroke = x - boom.x_min_m
    p1, p2 = series.p1_pa, series.p2_pa
    ok = (p1 > BALANCE_MIN_PA) & (p2 > BALANCE_MIN_PA)
    ok &= (stroke > BALANCE_END_STOP_M) & (stroke < boom.stroke_m - BALANCE_END_STOP_M)
    ok &= (p1 < BALANCE_MAX_PA) & (p2 < BALANCE_MAX_PA)
    cum_bad = np.concatenate([[0], np.cumsum(~ok)])
    good = (cum_bad[ends + 1] - cum_bad[starts]) == 0
    return BalanceWindows(starts[good], ends[good], series.t_s, x, v1, v2)


@dataclass(frozen=True, eq=False)
class MeasuredSide:
    """The measured side of the balances, the sensors read ``delay_s`` after the commands.

    ``dp_pa`` (5, n): the valves' pressure drops at the logged supply and tank pressures;
    per window ``dx_m`` (Δx) and ``leak_pa_s`` (∫(P1 − P2) dt); per sample the delayed
    ``p1_pa``, ``p2_pa`` and the chamber volumes ``v1_m3``, ``v2_m3``.
    """

    dp_pa: FloatArray
    dx_m: FloatArray
    leak_pa_s: FloatArray
    p1_pa: FloatArray
    p2_pa: FloatArray
    v1_m3: FloatArray
    v2_m3: FloatArray


def measured_side(
    series: LogSeries, windows: BalanceWindows, boom: BoomParams, delay_s: float
) -> MeasuredSide:
    """The sensors' series interpolated at t + ``delay_s`` (held at the last sample) and what
    the balances take from them (:class:`MeasuredSide`)."""
    from progvalve.boom import valve_pressure_drops_at_

    t = series.t_s
    ts = np.minimum(t + delay_s, t[-1])
    p1s, p2s, pss, prs = (
        np.interp(ts, t, y) for y in (series.p1_pa, series.p2_pa, series.ps_pa, series.pr_pa)
    )
    xs_, v1s, v2s = (np.interp(ts, t, y) for y in (windows.x_m, windows.v1_m3, windows.v2_m3))
    d = np.array(python_version(valve_pressure_drops_at_)(boom.record, pss, p1s, p2s))
    d[0] = p1s - prs  # the logged tank pressure
    d[4] = p2s - prs
    dpl = p1s - p2s
    return MeasuredSide(
        d,
        xs_[windows.ends] - xs_[windows.starts],
        windows.trapezoid(dpl),
        p1s,
        p2s,
        v1s,
        v2s,
    )


class OilCompliance:
    """The compliance V/β(P) of the air-laden oil (docs/model/rig.md, §Entrained air): the
    plant's own bulk-modulus kernel tabulated over ``p_grid_pa`` and interpolated at the
    samples."""

    def __init__(self, p_grid_pa: FloatArray) -> None:
        self.p_grid_pa = p_grid_pa

    @classmethod
    def for_log(cls, series: LogSeries) -> OilCompliance:
        """A table from 0 to 1 % above the log's highest chamber pressure (at least 1 MPa)."""
        top = max(float(series.p1_pa.max()), float(series.p2_pa.max()), 1.0e6) * 1.01
        return cls(np.linspace(0.0, top, 512))

    def window_volumes(
        self,
        side: MeasuredSide,
        windows: BalanceWindows,
        beta_liquid_pa: float,
        air_fraction: float,
    ) -> tuple[FloatArray, FloatArray]:
        """Per window, the volume the oil's compression stores in each chamber,
        Σ V_i/β(P_i)·ΔP_i (trapezoidal in the compliance)."""
        from progvalve.plant import air_bulk_modulus_pa

        inv = np.array(
            [
                1.0 / air_bulk_modulus_pa(beta_liquid_pa, float(p), air_fraction)
                for p in self.p_grid_pa
            ]
        )
        f1 = side.v1_m3 * np.interp(side.p1_pa, self.p_grid_pa, inv)
        f2 = side.v2_m3 * np.interp(side.p2_pa, self.p_grid_pa, inv)
        return (
            windows.sum(0.5 * (f1[1:] + f1[:-1]) * np.diff(side.p1_pa)),
            windows.sum(0.5 * (f2[1:] + f2[:-1]) * np.diff(side.p2_pa)),
        )


@dataclass(frozen=True)
class PlantTerms:
    """Which plant parameters are fitted with the valves, and the values of those stated
    (docs/calibration.md, §Calibration from a measured log)."""

    fit_beta: bool = True
    fit_air: bool = True
    air_fraction: float = 0.0
    fit_leakage: bool = True
    fit_delay: bool = True
    sensor_delay_s: float = 0.0

    def start(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """(start, lower, upper bounds, scales) of the fitted plant parameters, in the
        order β_e factor, air fraction (per mille), leakage (1e-13 m³/(s·Pa)), delay (ms)."""
        terms = [
            (self.fit_beta, 1.0, 0.2, 5.0, 0.2),
            (self.fit_air, 1.0, 0.0, 100.0, 1.0),
            (self.fit_leakage, 1.0, 0.0, 1.0e3, 1.0),
            (self.fit_delay, 1.0, 0.0, 20.0, 0.5),
        ]
        on = [e for e in terms if e[0]]
        return tuple(np.array([e[k] for e in on], dtype=float) for k in (1, 2, 3, 4))  # type: ignore[return-value]


@dataclass(frozen=True)
class ModelParameters:
    """One point of the log residual model: per valve (shape (5,)) the gain error and the
    deadband shift (0 for a valve not fitted), and the plant's β_e factor on the nominal
    β_e, air fraction, leakage coefficient and sensor delay."""

    gain_error: FloatArray
    shift_pct: FloatArray
    beta_factor: float
    air_fraction: float
    leakage_m3_s_pa: float
    sensor_delay_s: float


class LogResidualModel:
    """The residuals of the windowed chamber balances (docs/calibration.md, §Calibration from
    a measured log): per window, the volume eq. (3) lets through the valves,
    (1 + g_i)·f_m(ΔP_i, u_eff,i − s_i) integrated, less the volume the measured side says
    entered (head) or left (rod) the chamber; as window-mean flows in L/min, head windows
    then rod windows.

    The parameter vector is the (g, s) pair of each ``free`` valve (0-based, in order), then
    the plant terms that ``plant`` fits (:meth:`PlantTerms.start`).
    """

    def __init__(
        self,
        series: LogSeries,
        windows: BalanceWindows,
        u_eff_pct: FloatArray,
        maps: Sequence[FlowMap],
        boom: BoomParams,
        free: Sequence[int],
        plant: PlantTerms,
    ) -> None:
        self.series, self.windows, self.u_eff_pct = series, windows, u_eff_pct
        self.maps, self.boom, self.free, self.plant = tuple(maps), boom, tuple(free), plant
        self.compliance = OilCompliance.for_log(series)
        self.scale = 1.0 / M3_S_PER_LPM / np.maximum(windows.duration_s, 1e-9)
        self._cache: dict[float, MeasuredSide] = {}

    @property
    def n_valve_params(self) -> int:
        return 2 * len(self.free)

    def start(self) -> tuple[FloatArray, tuple[FloatArray, FloatArray], FloatArray]:
        """(start, bounds, scales) of the parameter vector: the catalogue valves and the
        nominal plant."""
        lo_v, hi_v, xs_v = _valve_bounds(len(self.free))
        x0_p, lo_p, hi_p, xs_p = self.plant.start()
        x0 = np.concatenate([np.zeros(self.n_valve_params), x0_p])
        return (
            x0,
            (np.concatenate([lo_v, lo_p]), np.concatenate([hi_v, hi_p])),
            np.concatenate([xs_v, xs_p]),
        )

    def unpack(self, p: FloatArray) -> ModelParameters:
        """The :class:`ModelParameters` of parameter vector ``p``."""
        g = np.zeros(N_VALVES)
        sh = np.zeros(N_VALVES)
        for j, i in enumerate(self.free):
            g[i], sh[i] = p[2 * j], p[2 * j + 1]
        pt = self.plant
        k = self.n_valve_params
        k_beta = p[k] if pt.fit_beta else 1.0
        k += int(pt.fit_beta)
        air = p[k] * 1.0e-3 if pt.fit_air else pt.air_fraction
        k += int(pt.fit_air)
        c_l = p[k] * 1.0e-13 if pt.fit_leakage else 0.0
        k += int(pt.fit_leakage)
        delay = p[k] * 1.0e-3 if pt.fit_delay else pt.sensor_delay_s
        return ModelParameters(g, sh, float(k_beta), float(air), float(c_l), float(delay))

    def plant_std(self, std: FloatArray) -> tuple[float, float, float, float]:
        """Standard errors of (β_e factor, air fraction, leakage, delay) in their units from
        those of the parameter vector (0 for a term not fitted)."""
        pt = self.plant
        k = self.n_valve_params
        k_std = float(std[k]) if pt.fit_beta else 0.0
        k += int(pt.fit_beta)
        air_std = float(std[k]) * 1.0e-3 if pt.fit_air else 0.0
        k += int(pt.fit_air)
        c_std = float(std[k]) * 1.0e-13 if pt.fit_leakage else 0.0
        k += int(pt.fit_leakage)
        delay_std = float(std[k]) * 1.0e-3 if pt.fit_delay else 0.0
        return k_std, air_std, c_std, delay_std

    def measured(self, delay_s: float) -> MeasuredSide:
        """:func:`measured_side` at ``delay_s``, kept for the few delays a fit visits."""
        hit = self._cache.get(delay_s)
        if hit is not None:
            return hit
        out = measured_side(self.series, self.windows, self.boom, delay_s)
        if len(self._cache) > 8:
            self._cache.clear()
        self._cache[delay_s] = out
        return out

    def __call__(self, p: FloatArray) -> FloatArray:
        m = self.unpack(p)
        side = self.measured(m.sensor_delay_s)
        b, w = self.boom, self.windows
        c1, c2 = self.compliance.window_volumes(
            side, w, m.beta_factor * b.beta_e_pa, m.air_fraction
        )
        dev = deviation_record(m.gain_error, m.shift_pct)
        qv = true_flows(self.maps, dev, side.dp_pa, self.u_eff_pct)
        q1, q2 = _chamber_flows(qv)
        v1m = w.trapezoid(q1)
        v2m = w.trapezoid(q2)
        leak = m.leakage_m3_s_pa * side.leak_pa_s
        r1 = v1m - (b.a1_m2 * side.dx_m + c1 + leak)
        r2 = v2m - (b.a2_m2 * side.dx_m - c2 + leak)
        return np.concatenate([r1 * self.scale, r2 * self.scale])


class JointResiduals:
    """The residuals of several logs' models (:class:`LogResidualModel`, one per log, all
    with the same free valves and plant terms) at one parameter vector, log after log: one
    set of valves and plant parameters for the machine, each log with its own windows,
    initial state and sensor samples."""

    def __init__(self, models: Sequence[LogResidualModel]) -> None:
        self.models = tuple(models)

    def __call__(self, p: FloatArray) -> FloatArray:
        return np.concatenate([m(p) for m in self.models])


def log_result(
    models: Sequence[LogResidualModel],
    fit: Fit,
    coverage: Sequence[ValveCoverage],
    per_log: Sequence[tuple[ValveCoverage, ...]],
    *,
    lag_s: float,
    hysteresis_pct: float,
    window_s: float,
) -> LogCalibration:
    """The :class:`LogCalibration` of a fit of the logs' ``models``: the valves with their
    joint ``coverage`` and each log's own (``per_log``), the plant parameters in SI with
    their standard errors, the windows and the modes."""
    model = models[0]
    ests = _valve_estimates(coverage, model.free, fit.x, fit.std)
    m = model.unpack(fit.x)
    k_std, air_std, c_std, delay_std = model.plant_std(fit.std)
    b = model.boom
    n_windows = sum(x.windows.n_windows for x in models)
    sources = {x.series.mode_source for x in models}
    mode_samples: dict[str, int] = {}
    for x in models:
        for k, v in x.series.mode_samples().items():
            mode_samples[k] = mode_samples.get(k, 0) + v
    logs = tuple(
        LogCoverage(
            x.series.n, x.windows.n_windows, x.series.mode_source, x.series.mode_samples(), c
        )
        for x, c in zip(models, per_log, strict=True)
    )
    return LogCalibration(
        CalibrationResult(tuple(ests), int(2 * n_windows), fit.rms),
        float(b.beta_e_pa * m.beta_factor),
        float(b.beta_e_pa * k_std),
        m.leakage_m3_s_pa,
        c_std,
        m.air_fraction,
        air_std,
        m.sensor_delay_s,
        delay_std,
        float(lag_s),
        float(hysteresis_pct),
        float(window_s),
        n_windows,
        sources.pop() if len(sources) == 1 else "mixed",
        mode_samples,
        sum(x.series.mode_mismatch_samples for x in models),
        logs,
    )


def _check_log_settings(lag_s: float, hysteresis_pct: float, window_s: float) -> None:
    for name, value, least, most in (
        ("lag_s", lag_s, 0.0, 1.0),
        ("hysteresis_pct", hysteresis_pct, 0.0, 50.0),
        ("window_s", window_s, 1.0e-3, 1.0),
    ):
        if not (isinstance(value, int | float) and least <= value <= most):
            from progvalve.errors import ConfigError

            raise ConfigError(name, f"must be within {least:g} … {most:g}, got {value!r}")


def calibrate_log(
    log: Any,
    maps: FlowMap | Sequence[FlowMap],
    boom: BoomParams | None = None,
    **settings: Any,
) -> LogCalibration:
    """Each valve's gain error and deadband shift from one measured log: :func:`calibrate_logs`
    of ``[log]`` (the same settings)."""
    return calibrate_logs([log], maps, boom, **settings)


def calibrate_logs(
    logs: Sequence[Any],
    maps: FlowMap | Sequence[FlowMap],
    boom: BoomParams | None = None,
    *,
    lag_s: float = 0.0,
    hysteresis_pct: float = 0.0,
    window_s: float = 0.02,
    fit_beta: bool = True,
    fit_leakage: bool = True,
    fit_air: bool = True,
    air_fraction: float = 0.0,
    fit_delay: bool = True,
    sensor_delay_s: float = 0.0,
    min_open_samples: int = 200,
    min_command_span_pct: float = 5.0,
) -> LogCalibration:
    """Each valve's gain error and deadband shift from measured logs of one machine, fitted
    together (docs/calibration.md, §Calibration from a measured log, §Several logs).

    ``logs`` are :class:`~progvalve.measured_log.MeasuredLog` objects or mappings of their SI
    series. The chamber balances of eq. (2) are integrated over windows of ``window_s``
    (flow volumes, not differences of noisy samples): into the head
    ``∫Q1 dt = A1·Δx + Σ V1/β_e·ΔP1 + C_l·∫(P1 − P2) dt``, out of the rod
    ``∫Q2 dt = A2·Δx − Σ V2/β_e·ΔP2 + C_l·∫(P1 − P2) dt``, and compared with the integrals of
    eq. (3) over the valve flows (1 + g_i)·f_m(ΔP_i, u_eff,i − s_i) at the logged supply
    pressure, where u_eff is the command after the valve's play (``hysteresis_pct``) and lag
    (``lag_s``, the data sheet's values). β_e, the air fraction, C_l and the sensor delay are
    fitted with the valves unless ``fit_beta`` / ``fit_air`` / ``fit_leakage`` /
    ``fit_delay`` is off. Every log keeps its own windows and its valves' initial state; one
    set of valves and plant parameters serves them all, so a valve that no log alone opens
    far enough, but the logs together do, is identified.

    The steps: :func:`log_series`, :func:`effective_commands`, :func:`balance_windows`,
    :func:`measured_side` (in the model, per sensor delay), :class:`OilCompliance`,
    :func:`valve_coverage`, :class:`LogResidualModel` (one per log, joined by
    :class:`JointResiduals`), :func:`fit_soft_l1` and :func:`log_result`.
    """
    _check_log_settings(lag_s, hysteresis_pct, window_s)
    if not logs:
        from progvalve.errors import ConfigError

        raise ConfigError("logs", "give at least one measured log")
    b = boom or BoomParams()
    fmaps = tuple(maps) if not isinstance(maps, FlowMap) else (maps,) * N_VALVES

    def cover(u: FloatArray, dp: FloatArray) -> tuple[ValveCoverage, ...]:
        return valve_coverage(
            u, dp, min_open_samples=min_open_samples, min_command_span_pct=min_command_span_pct
        )

    parts = []
    for log in logs:
        series = log_series(log, b)
        u_eff = effective_commands(series.t_s, series.u_pct, lag_s, hysteresis_pct)
        windows = balance_windows(series, b, window_s)
        used = windows.used_samples()
        dp = measured_side(series, windows, b, 0.0).dp_pa
        parts.append((series, u_eff, windows, series.u_pct[:, used], dp[:, used]))
    per_log = [cover(u, dp) for _, _, _, u, dp in parts]
    coverage = cover(
        np.concatenate([p[3] for p in parts], axis=1), np.concatenate([p[4] for p in parts], axis=1)
    )
    free = [i for i, c in enumerate(coverage) if c.identifiable]
    plant = PlantTerms(fit_beta, fit_air, air_fraction, fit_leakage, fit_delay, sensor_delay_s)
    models = [LogResidualModel(s_, w_, u_, fmaps, b, free, plant) for s_, u_, w_, _, _ in parts]
    x0, bounds, x_scale = models[0].start()
    have_data = any(m.windows.n_windows > 0 for m in models)
    fit = fit_soft_l1(JointResiduals(models), x0, bounds, x_scale, have_data=have_data)
    return log_result(
        models,
        fit,
        coverage,
        per_log,
        lag_s=lag_s,
        hysteresis_pct=hysteresis_pct,
        window_s=window_s,
    )


# -- what a calibration hands over -------------------------------------------------------------


def calibration_provenance(
    sources: Sequence[str], kind: str, catalogue_label: str, calibration_id: str | None = None
) -> str:
    """The provenance comment of a calibration's maps: which calibration, from which
    ``sources`` (run ids, measurement ids or log files) of ``kind`` (``"runs"``,
    ``"measurement"`` or ``"measurements"``, ``"log"`` or ``"logs"``), on which catalogue map."""
    which = f"calibration {calibration_id}" if calibration_id else "calibration"
    return (
        f" Provenance: {which} from {kind} {', '.join(sources)}; catalogue map {catalogue_label}."
    )


@dataclass(frozen=True)
class CalibratedSet:
    """What a calibration gives the machine, per valve (1 … 5): the calibrated map of an
    identified valve (None for one not identified, which keeps its catalogue map) and the
    amplifier settings of the map it runs on."""

    maps: tuple[FlowMap | None, ...]
    amplifier: tuple[AmplifierSettings, ...]

    @property
    def amplifier_csv(self) -> str:
        return amplifier_settings_csv(self.amplifier)

    def valve_maps(self, catalogue: FlowMap) -> tuple[FlowMap, ...]:
        """The map each valve runs on: its calibrated one, else ``catalogue``."""
        return tuple(catalogue if fm is None else fm for fm in self.maps)


def calibrated_set(
    result: CalibrationResult,
    catalogue: FlowMap,
    *,
    provenance: str | None = None,
    max_current_ma: float | None = None,
) -> CalibratedSet:
    """The calibrated maps (:func:`calibrated_map`, named ``<catalogue> cal <valve>``, with the
    ``provenance`` comment first) and the amplifier settings (:func:`amplifier_settings`) of a
    calibration's ``result``: the one derivation of the service and the command line."""
    maps: list[FlowMap | None] = []
    amps = []
    for est in result.valves:
        fm = catalogue
        if est.identified:
            cal = calibrated_map(catalogue, est, name=f"{catalogue.name} cal {est.valve}")
            comments = cal.comments if provenance is None else (provenance, *cal.comments)
            fm = dataclasses.replace(cal, comments=comments)
            maps.append(fm)
        else:
            maps.append(None)
        amps.append(amplifier_settings(fm, est.valve, max_current_ma=max_current_ma))
    return CalibratedSet(tuple(maps), tuple(amps))


def estimate_dict(est: ValveEstimate) -> dict[str, Any]:
    """A valve's estimate as JSON-ready values (its ranges as lists)."""
    d = dataclasses.asdict(est)
    d["dp_range_bar"] = list(est.dp_range_bar)
    d["command_range_pct"] = list(est.command_range_pct)
    return d


def log_coverage_dict(c: LogCoverage) -> dict[str, Any]:
    """What one log of a calibration showed of each valve, as JSON-ready values."""
    return {
        "n_samples": c.n_samples,
        "n_windows": c.n_windows,
        "mode_source": c.mode_source,
        "mode_samples": dict(c.mode_samples),
        "valves": [
            {
                "valve": v.valve,
                "identifiable": v.identifiable,
                "n_open_samples": v.n_open_samples,
                "dp_range_bar": list(v.dp_range_bar),
                "command_range_pct": list(v.command_range_pct),
                "reason": v.reason,
            }
            for v in c.valves
        ],
    }
