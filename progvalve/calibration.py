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
from typing import Any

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


def _valve_estimates(
    coverage: Sequence[tuple[int, tuple[float, float], tuple[float, float], str | None]],
    free: Sequence[int],
    x: FloatArray,
    std: FloatArray,
) -> list[ValveEstimate]:
    """One :class:`ValveEstimate` per valve: the fitted (g, s) pairs of the ``free`` valves,
    stored in ``x`` in their order, and "not identified" with its reason for the others."""
    ests = []
    for i, (n_open, dpr, ur, reason) in enumerate(coverage):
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
                ValveEstimate(i + 1, False, 0.0, 0.0, math.nan, math.nan, n_open, dpr, ur, reason)
            )
    return ests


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
        rms, std = _fit_spread(sol.jac, residuals(sol.x))
    elif samples.q1_m3_s.size:
        r = residuals(x0)
        rms = float(np.sqrt(np.mean(r * r)))
    ests = _valve_estimates(coverage, free, x0, std)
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
class LogCalibration:
    """A calibration from a measured log: the valves plus the plant parameters fitted with
    them, and how the working modes were known."""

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
    """``"logged"`` (the log's mode column) or ``"inferred"`` (from the commands)."""
    mode_samples: dict[str, int]
    mode_mismatch_samples: int = 0
    """Samples where the logged mode and the open valves disagree (0 when inferred)."""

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


def calibrate_log(
    log: Any,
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
    """Each valve's gain error and deadband shift from a measured log
    (docs/calibration.md, §Calibration from a measured log).

    ``log`` is a :class:`~progvalve.measured_log.MeasuredLog` or a mapping of its SI series.
    The chamber balances of eq. (2) are integrated over windows of ``window_s``
    (flow volumes, not differences of noisy samples): into the head
    ``∫Q1 dt = A1·Δx + Σ V1/β_e·ΔP1 + C_l·∫(P1 − P2) dt``, out of the rod
    ``∫Q2 dt = A2·Δx − Σ V2/β_e·ΔP2 + C_l·∫(P1 − P2) dt``, and compared with the integrals of
    eq. (3) over the valve flows (1 + g_i)·f_m(ΔP_i, u_eff,i − s_i) at the logged supply
    pressure, where u_eff is the command after the valve's play (``hysteresis_pct``) and lag
    (``lag_s``, the data sheet's values). β_e and C_l are fitted with the valves unless
    ``fit_beta`` / ``fit_leakage`` is off.
    """
    from progvalve.boom import valve_pressure_drops_at_
    from progvalve.jit import python_version
    from progvalve.modes import Mode
    from progvalve.plant import air_bulk_modulus_pa

    for name, value, least, most in (
        ("lag_s", lag_s, 0.0, 1.0),
        ("hysteresis_pct", hysteresis_pct, 0.0, 50.0),
        ("window_s", window_s, 1.0e-3, 1.0),
    ):
        if not (isinstance(value, int | float) and least <= value <= most):
            from progvalve.errors import ConfigError

            raise ConfigError(name, f"must be within {least:g} … {most:g}, got {value!r}")
    b = boom or BoomParams()
    fmaps = tuple(maps) if not isinstance(maps, FlowMap) else (maps,) * N_VALVES
    s = log.series if hasattr(log, "series") else log
    t = np.asarray(s["t_s"], dtype=float)
    q = np.asarray(s["q_rad"], dtype=float)
    p1 = np.asarray(s["p1_pa"], dtype=float)
    p2 = np.asarray(s["p2_pa"], dtype=float)
    n = t.size
    ps = np.asarray(s["ps_pa"], dtype=float) if "ps_pa" in s else np.full(n, b.p_supply_pa)
    pr = np.asarray(s["pr_pa"], dtype=float) if "pr_pa" in s else np.full(n, b.p_tank_pa)
    u = np.array([np.asarray(s[f"u{i + 1}_pct"], dtype=float) for i in range(N_VALVES)])

    # modes: logged, or inferred from the open valves
    inferred = infer_modes(u)
    logged = s.get("mode")
    if logged is not None:
        modes = np.asarray(logged).astype(np.int64)
        mismatch = int(np.sum(modes != inferred))
        source = "logged"
    else:
        modes, mismatch, source = inferred, 0, "inferred"
    mode_samples = {m.name: int(np.sum(modes == int(m))) for m in Mode}

    u_eff = effective_commands(t, u, lag_s, hysteresis_pct)
    kin = [kinematics(b, float(v)) for v in q]
    x = np.array([k.x_m for k in kin])
    v1 = np.array([k.v1_m3 for k in kin])
    v2 = np.array([k.v2_m3 for k in kin])
    dt = np.diff(t)

    # windows of w samples: [a, a + w]
    med = float(np.median(dt)) if dt.size else 1.0
    w = max(round(window_s / med), 1)
    starts = np.arange(0, n - w, w)
    ends = starts + w
    stroke = x - b.x_min_m
    lo_p = 2.0e5
    ok_sample = (p1 > lo_p) & (p2 > lo_p) & (stroke > 1.0e-3) & (stroke < b.stroke_m - 1.0e-3)
    ok_sample &= (p1 < 0.95 * 21.0e6) & (p2 < 0.95 * 21.0e6)
    cum_bad = np.concatenate([[0], np.cumsum(~ok_sample)])
    good = (cum_bad[ends + 1] - cum_bad[starts]) == 0
    starts, ends = starts[good], ends[good]

    def window_sum(per_interval: FloatArray) -> FloatArray:
        c: FloatArray = np.concatenate([[0.0], np.cumsum(per_interval)])
        out: FloatArray = c[ends] - c[starts]
        return out

    # compliance V/β(P) of the air-laden oil (docs/model/rig.md, §Entrained air), from the
    # plant's own kernel tabulated over pressure and interpolated at the samples
    p_grid = np.linspace(0.0, max(float(p1.max()), float(p2.max()), 1.0e6) * 1.01, 512)
    cache: dict[float, tuple[FloatArray, ...]] = {}

    def measured(delay_s: float) -> tuple[FloatArray, ...]:
        """The sensors' series read ``delay_s`` later (their delay behind the commands): the
        valves' ΔP per sample and, per window, Δx and ∫(P1 − P2) dt."""
        hit = cache.get(delay_s)
        if hit is not None:
            return hit
        ts = np.minimum(t + delay_s, t[-1])
        p1s, p2s, pss, prs = (np.interp(ts, t, y) for y in (p1, p2, ps, pr))
        xs_, v1s, v2s = (np.interp(ts, t, y) for y in (x, v1, v2))
        d = np.array(python_version(valve_pressure_drops_at_)(b.record, pss, p1s, p2s))
        d[0] = p1s - prs  # the logged tank pressure
        d[4] = p2s - prs
        dpl = p1s - p2s
        out = (
            d,
            xs_[ends] - xs_[starts],
            window_sum(0.5 * (dpl[1:] + dpl[:-1]) * dt),
            p1s,
            p2s,
            v1s,
            v2s,
        )
        if len(cache) > 8:
            cache.clear()
        cache[delay_s] = out
        return out

    def compliance(
        k_beta: float,
        air: float,
        p1s: FloatArray,
        p2s: FloatArray,
        v1s: FloatArray,
        v2s: FloatArray,
    ) -> tuple[FloatArray, FloatArray]:
        inv = np.array(
            [1.0 / air_bulk_modulus_pa(k_beta * b.beta_e_pa, float(p), air) for p in p_grid]
        )
        f1 = v1s * np.interp(p1s, p_grid, inv)
        f2 = v2s * np.interp(p2s, p_grid, inv)
        return (
            window_sum(0.5 * (f1[1:] + f1[:-1]) * np.diff(p1s)),
            window_sum(0.5 * (f2[1:] + f2[:-1]) * np.diff(p2s)),
        )

    dur = t[ends] - t[starts]

    dp = measured(0.0)[0]
    # per-valve coverage over the samples of the kept windows
    in_win = np.zeros(n, dtype=bool)
    for a, e in zip(starts.tolist(), ends.tolist(), strict=True):
        in_win[a:e] = True
    coverage = []
    free: list[int] = []
    for i in range(N_VALVES):
        open_ = (u[i] > 0.0) & in_win
        n_open = int(open_.sum())
        if n_open:
            dp_b = dp[i, open_] / PA_PER_BAR
            dpr = (float(dp_b.min()), float(dp_b.max()))
            ur = (float(u[i, open_].min()), float(u[i, open_].max()))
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

    open_eff = u_eff > 0.0
    scale = 1.0 / M3_S_PER_LPM / np.maximum(dur, 1e-9)  # window-mean flows in L/min
    n_v = 2 * len(free)

    def unpack(p: FloatArray) -> tuple[FloatArray, FloatArray, float, float, float, float]:
        g = np.zeros(N_VALVES)
        sh = np.zeros(N_VALVES)
        for j, i in enumerate(free):
            g[i], sh[i] = p[2 * j], p[2 * j + 1]
        k = n_v
        k_beta = p[k] if fit_beta else 1.0
        k += int(fit_beta)
        air = p[k] * 1.0e-3 if fit_air else air_fraction
        k += int(fit_air)
        c_l = p[k] * 1.0e-13 if fit_leakage else 0.0
        k += int(fit_leakage)
        delay = p[k] * 1.0e-3 if fit_delay else sensor_delay_s
        return g, sh, float(k_beta), float(air), float(c_l), float(delay)

    def residuals(p: FloatArray) -> FloatArray:
        g, sh, k_beta, air, c_l, delay = unpack(p)
        dp, dx, leak, p1s, p2s, v1s, v2s = measured(delay)
        c1, c2 = compliance(k_beta, air, p1s, p2s, v1s, v2s)
        qv = np.zeros((N_VALVES, n))
        for i in range(N_VALVES):
            o = open_eff[i]
            if o.any():
                qv[i, o] = (1.0 + g[i]) * fmaps[i].flow(dp[i, o], u_eff[i, o] - sh[i])
        q1 = qv[1] - qv[0] - qv[2]
        q2 = -qv[2] - qv[3] + qv[4]
        v1m = window_sum(0.5 * (q1[1:] + q1[:-1]) * dt)
        v2m = window_sum(0.5 * (q2[1:] + q2[:-1]) * dt)
        r1 = v1m - (b.a1_m2 * dx + c1 + c_l * leak)
        r2 = v2m - (b.a2_m2 * dx - c2 + c_l * leak)
        return np.concatenate([r1 * scale, r2 * scale])

    extra = [(fit_beta, 1.0, 0.2, 5.0, 0.2), (fit_air, 1.0, 0.0, 100.0, 1.0)]
    extra.append((fit_leakage, 1.0, 0.0, 1.0e3, 1.0))
    extra.append((fit_delay, 1.0, 0.0, 20.0, 0.5))
    on = [e for e in extra if e[0]]
    x0 = np.concatenate([np.zeros(n_v), [e[1] for e in on]])
    lo = np.concatenate(
        [np.tile([GAIN_BOUNDS[0], SHIFT_BOUNDS_PCT[0]], len(free)), [e[2] for e in on]]
    )
    hi = np.concatenate(
        [np.tile([GAIN_BOUNDS[1], SHIFT_BOUNDS_PCT[1]], len(free)), [e[3] for e in on]]
    )
    xs = np.concatenate([np.tile([0.1, 2.0], len(free)), [e[4] for e in on]])
    std = np.full(x0.size, math.nan)
    rms = math.nan
    if starts.size and x0.size:
        sol = least_squares(
            residuals,
            x0,
            bounds=(lo, hi),
            loss="soft_l1",
            f_scale=0.3,
            x_scale=xs,
            diff_step=1e-4,
        )
        x0 = sol.x
        rms, std = _fit_spread(sol.jac, residuals(sol.x))
    elif starts.size:
        r = residuals(x0)
        rms = float(np.sqrt(np.mean(r * r)))
    ests = _valve_estimates(coverage, free, x0, std)
    _, _, k_beta, air, c_l, delay = unpack(x0)
    k_std = float(std[n_v]) if fit_beta else 0.0
    beta = b.beta_e_pa * k_beta
    beta_std = b.beta_e_pa * k_std
    air_std = float(std[n_v + int(fit_beta)]) * 1.0e-3 if fit_air else 0.0
    k = n_v + int(fit_beta) + int(fit_air)
    c_std = float(std[k]) * 1.0e-13 if fit_leakage else 0.0
    k += int(fit_leakage)
    delay_std = float(std[k]) * 1.0e-3 if fit_delay else 0.0
    result = CalibrationResult(tuple(ests), int(2 * starts.size), rms)
    return LogCalibration(
        result,
        float(beta),
        float(beta_std),
        c_l,
        c_std,
        air,
        air_std,
        delay,
        delay_std,
        float(lag_s),
        float(hysteresis_pct),
        float(window_s),
        int(starts.size),
        source,
        mode_samples,
        mismatch,
    )
