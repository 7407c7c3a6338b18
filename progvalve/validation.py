"""Model validation: replay a measured log through the valve and chamber model.

The log's measured boom angle and valve commands drive the model's chamber pressures
(paper eq. 2-3, docs/model/boom.md, §Dynamics (eq. 1–3)): over each logged interval the five
commands are held, each valve passes its flow at the *predicted* chamber pressures and the
logged supply pressure (docs/model/valves.md), and the chamber equations integrate P1, P2 with
the volumes and piston speed of the measured angle. The same kernels as the simulator
(:func:`~progvalve.valves.apply_commands`, :func:`~progvalve.valves.hold_segments`,
:func:`~progvalve.valves.true_flow`, :func:`~progvalve.boom.valve_pressure_drops_at_`,
:func:`~progvalve.boom.boom_derivative`, :func:`~progvalve.sim.apply_constraints`) do it; only
the angle comes from the log instead of eq. (1).

The fit of each chamber is the normalised RMS error fit of system-identification tools,

    fit = 100 (1 − ‖y − ŷ‖ / ‖y − mean(y)‖)  %,

100 % for a perfect prediction, 0 % for one no better than the mean, negative when worse.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from progvalve.boom import BoomParams, boom_derivative, chamber_flows, valve_pressure_drops_at_
from progvalve.errors import ConfigError
from progvalve.flowmap import FlowMap, MapBank, load_default_flowmap, map_bank
from progvalve.jit import kernel, python_version
from progvalve.sim import apply_constraints
from progvalve.valves import (
    N_VALVES,
    ValveDeviation,
    _deviation_record,
    apply_commands,
    hold_segments,
    true_flow,
)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

MAX_STEP_S = 2.5e-4
"""Longest integration step: each logged interval is split into steps no longer than this
(the simulator's plant step at its default 1 kHz control rate and 4 substeps)."""


@kernel
def chamber_pressure_rates(
    b: Any,
    m: MapBank,
    dev: Any,
    seg_j: IntArray,
    kc: FloatArray,
    seg_i: IntArray,
    ps_pa: float,
    q_rad: float,
    qdot_rad_s: float,
    p1_pa: float,
    p2_pa: float,
    qv: FloatArray,
) -> tuple[float, float]:
    """(Ṗ1, Ṗ2) at the given angle, speed and pressures with the valves' held commands:
    true-valve flows at the pressure drops, eq. (3), and eq. (2) of
    :func:`~progvalve.boom.boom_derivative` (its q̈ is not used)."""
    dps = valve_pressure_drops_at_(b, ps_pa, p1_pa, p2_pa)
    qv[0] = true_flow(m, dev, seg_j, kc, seg_i, 0, dps[0])
    qv[1] = true_flow(m, dev, seg_j, kc, seg_i, 1, dps[1])
    qv[2] = true_flow(m, dev, seg_j, kc, seg_i, 2, dps[2])
    qv[3] = true_flow(m, dev, seg_j, kc, seg_i, 3, dps[3])
    qv[4] = true_flow(m, dev, seg_j, kc, seg_i, 4, dps[4])
    q1, q2 = chamber_flows(qv)
    d = boom_derivative(b, 0.0, q_rad, qdot_rad_s, p1_pa, p2_pa, q1, q2, 0.0)
    return d[2], d[3]


@kernel
def replay_chambers(
    b: Any,
    m: MapBank,
    dev: Any,
    q_min_rad: float,
    q_max_rad: float,
    max_step_s: float,
    t_s: FloatArray,
    q_rad: FloatArray,
    qdot_rad_s: FloatArray,
    ps_pa: FloatArray,
    u_pct: FloatArray,
    u_play: FloatArray,
    u_eff: FloatArray,
    seg_j: IntArray,
    seg_w: FloatArray,
    kc: FloatArray,
    seg_i: IntArray,
    qv: FloatArray,
    x: FloatArray,
    p1_out: FloatArray,
    p2_out: FloatArray,
    qv_out: FloatArray,
) -> int:
    """Predicted P1, P2 at every logged sample from ``x = (q, q̇, P1, P2)`` at the first.

    Over interval k the commands ``u_pct[k]`` are held (play and lag of the valves,
    :func:`~progvalve.valves.apply_commands`), the angle and speed go linearly from sample k
    to k+1, and classic RK4 steps of at most ``max_step_s`` integrate the pressures, each
    followed by the constraints of :func:`~progvalve.sim.apply_constraints`. The valve flows
    at each sample go to ``qv_out[k]``. Returns the index of the first sample whose
    prediction is not finite, or the number of samples.
    """
    n: int = t_s.shape[0]
    p1_out[0] = x[2]
    p2_out[0] = x[3]
    for k in range(n - 1):
        dt = t_s[k + 1] - t_s[k]
        apply_commands(dev, u_pct[k], u_play, u_eff, dt)
        hold_segments(m, dev, u_eff, seg_j, seg_w, kc)
        steps = max(1, math.ceil(dt / max_step_s - 1e-9))
        h = dt / steps
        dq = q_rad[k + 1] - q_rad[k]
        dqd = qdot_rad_s[k + 1] - qdot_rad_s[k]
        ps = ps_pa[k]
        for j in range(steps):
            f0 = j / steps
            fm = (j + 0.5) / steps
            f1 = (j + 1.0) / steps
            qa, qda = q_rad[k] + f0 * dq, qdot_rad_s[k] + f0 * dqd
            qm, qdm = q_rad[k] + fm * dq, qdot_rad_s[k] + fm * dqd
            qb, qdb = q_rad[k] + f1 * dq, qdot_rad_s[k] + f1 * dqd
            p1, p2 = x[2], x[3]
            a1, a2 = chamber_pressure_rates(b, m, dev, seg_j, kc, seg_i, ps, qa, qda, p1, p2, qv)
            if j == 0:
                for i in range(qv.shape[0]):
                    qv_out[k, i] = qv[i]
            b1, b2 = chamber_pressure_rates(
                b, m, dev, seg_j, kc, seg_i, ps, qm, qdm, p1 + 0.5 * h * a1, p2 + 0.5 * h * a2, qv
            )
            c1, c2 = chamber_pressure_rates(
                b, m, dev, seg_j, kc, seg_i, ps, qm, qdm, p1 + 0.5 * h * b1, p2 + 0.5 * h * b2, qv
            )
            d1, d2 = chamber_pressure_rates(
                b, m, dev, seg_j, kc, seg_i, ps, qb, qdb, p1 + h * c1, p2 + h * c2, qv
            )
            x[0] = qb
            x[1] = qdb
            x[2] = p1 + h / 6.0 * (a1 + 2.0 * b1 + 2.0 * c1 + d1)
            x[3] = p2 + h / 6.0 * (a2 + 2.0 * b2 + 2.0 * c2 + d2)
            apply_constraints(q_min_rad, q_max_rad, x)
        p1_out[k + 1] = x[2]
        p2_out[k + 1] = x[3]
        if not (math.isfinite(x[2]) and math.isfinite(x[3])):
            return k + 1
    for i in range(qv.shape[0]):
        qv_out[n - 1, i] = qv[i]
    return n


# -- Python entry point ---------------------------------------------------------------------


def nrmse_fit_pct(y: FloatArray, y_hat: FloatArray) -> float:
    """Fit % = 100 (1 − ‖y − ŷ‖ / ‖y − mean(y)‖); NaN for a constant ``y``."""
    y = np.asarray(y, dtype=np.float64)
    y_hat = np.asarray(y_hat, dtype=np.float64)
    spread = float(np.linalg.norm(y - y.mean()))
    if spread == 0.0:
        return math.nan
    return 100.0 * (1.0 - float(np.linalg.norm(y - y_hat)) / spread)


@dataclass(frozen=True)
class ValidationResult:
    """Predicted against measured chamber pressures of one log."""

    t_s: FloatArray
    p1_measured_pa: FloatArray
    p2_measured_pa: FloatArray
    p1_predicted_pa: FloatArray
    p2_predicted_pa: FloatArray
    valve_flows_m3_s: FloatArray
    """Shape (5, n): the model's valve flows Qv1..Qv5 at each sample."""
    fit_p1_pct: float
    fit_p2_pct: float
    rmse_p1_pa: float
    rmse_p2_pa: float

    @property
    def series(self) -> dict[str, FloatArray]:
        out = {
            "t_s": self.t_s,
            "p1_meas_pa": self.p1_measured_pa,
            "p2_meas_pa": self.p2_measured_pa,
            "p1_pred_pa": self.p1_predicted_pa,
            "p2_pred_pa": self.p2_predicted_pa,
        }
        for i in range(N_VALVES):
            out[f"qv{i + 1}_m3_s"] = self.valve_flows_m3_s[i]
        return out

    def summary(self) -> dict[str, float]:
        return {
            "fit_p1_pct": self.fit_p1_pct,
            "fit_p2_pct": self.fit_p2_pct,
            "rmse_p1_pa": self.rmse_p1_pa,
            "rmse_p2_pa": self.rmse_p2_pa,
        }


def validate_log(
    series: Mapping[str, Any],
    maps: FlowMap | Sequence[FlowMap] | None = None,
    *,
    valves: Sequence[ValveDeviation] | None = None,
    boom: BoomParams | None = None,
    engine: Literal["compiled", "python"] = "compiled",
    max_step_s: float = MAX_STEP_S,
) -> ValidationResult:
    """Replay a measured log (the SI series of :class:`~progvalve.measured_log.MeasuredLog`:
    ``t_s, q_rad, p1_pa, p2_pa, ps_pa, u1_pct … u5_pct``) through the model.

    ``maps`` are the valves' flow maps (one for all five, or five: e.g. a calibration's maps),
    default the library's catalogue map; ``valves`` optional deviations of the real valves
    from them (default none). The angular speed is the central difference of the measured
    angle (``numpy.gradient``).
    """
    if engine not in ("compiled", "python"):
        raise ConfigError("engine", f"must be 'compiled' or 'python', got {engine!r}")
    boom = boom or BoomParams()
    if maps is None:
        maps = load_default_flowmap()
    fms = (maps,) * N_VALVES if isinstance(maps, FlowMap) else tuple(maps)
    if len(fms) != N_VALVES:
        raise ConfigError("maps", f"need one map or {N_VALVES}, got {len(fms)}")
    devs = tuple(valves) if valves is not None else (ValveDeviation(),) * N_VALVES
    if len(devs) != N_VALVES:
        raise ConfigError("valves", f"need exactly {N_VALVES} valves, got {len(devs)}")
    for i, d in enumerate(devs):
        d.validate(f"valves[{i}]")
    if not (math.isfinite(max_step_s) and max_step_s > 0.0):
        raise ConfigError("max_step_s", f"must be > 0, got {max_step_s!r}")
    names = ("t_s", "q_rad", "p1_pa", "p2_pa", *(f"u{i}_pct" for i in range(1, N_VALVES + 1)))
    for name in names:
        if name not in series:
            raise ConfigError(f"series.{name}", "missing from the log")
    t = np.ascontiguousarray(series["t_s"], dtype=np.float64)
    n = t.size
    if n < 3:
        raise ConfigError("series.t_s", f"need at least 3 samples, got {n}")
    if not np.all(np.diff(t) > 0.0):
        raise ConfigError("series.t_s", "must be strictly increasing")
    q = np.ascontiguousarray(series["q_rad"], dtype=np.float64)
    p1 = np.ascontiguousarray(series["p1_pa"], dtype=np.float64)
    p2 = np.ascontiguousarray(series["p2_pa"], dtype=np.float64)
    ps_raw = series.get("ps_pa")
    ps = (
        np.full(n, boom.p_supply_pa)
        if ps_raw is None
        else np.ascontiguousarray(ps_raw, dtype=np.float64)
    )
    u = np.ascontiguousarray(
        np.column_stack([np.asarray(series[f"u{i}_pct"], dtype=np.float64) for i in range(1, 6)])
    )
    for name, arr in (("q_rad", q), ("p1_pa", p1), ("p2_pa", p2), ("ps_pa", ps), ("u_pct", u)):
        if arr.shape[0] != n:
            raise ConfigError(f"series.{name}", f"has {arr.shape[0]} samples, t_s has {n}")
        if not np.all(np.isfinite(arr)):
            raise ConfigError(f"series.{name}", "has non-finite values")
    qdot = np.ascontiguousarray(np.gradient(q, t))

    bank = map_bank(fms)
    dev = _deviation_record(devs)
    u_play = u[0].copy()
    u_eff = u[0].copy()
    seg_j = np.full(N_VALVES, -1, dtype=np.int64)
    seg_w = np.zeros(N_VALVES)
    seg_i = np.zeros(N_VALVES, dtype=np.int64)
    kc = np.zeros((N_VALVES, int(bank.n_dp.max())))
    qv = np.zeros(N_VALVES)
    x = np.array([q[0], qdot[0], p1[0], p2[0]])
    p1_hat = np.zeros(n)
    p2_hat = np.zeros(n)
    qv_out = np.zeros((n, N_VALVES))
    fn = replay_chambers if engine == "compiled" else python_version(replay_chambers)
    with np.errstate(all="ignore"):
        done = int(
            fn(
                boom.record, bank, dev, boom.q_min_rad, boom.q_max_rad, float(max_step_s),
                t, q, qdot, ps, u, u_play, u_eff, seg_j, seg_w, kc, seg_i, qv, x,
                p1_hat, p2_hat, qv_out,
            )
        )  # fmt: skip
    if done < n:
        raise ConfigError("series", f"the predicted pressures went non-finite at t = {t[done]} s")
    return ValidationResult(
        t_s=t,
        p1_measured_pa=p1,
        p2_measured_pa=p2,
        p1_predicted_pa=p1_hat,
        p2_predicted_pa=p2_hat,
        valve_flows_m3_s=np.ascontiguousarray(qv_out.T),
        fit_p1_pct=nrmse_fit_pct(p1, p1_hat),
        fit_p2_pct=nrmse_fit_pct(p2, p2_hat),
        rmse_p1_pa=float(np.sqrt(np.mean((p1 - p1_hat) ** 2))),
        rmse_p2_pa=float(np.sqrt(np.mean((p2 - p2_hat) ** 2))),
    )


__all__ = [
    "MAX_STEP_S",
    "ValidationResult",
    "chamber_pressure_rates",
    "nrmse_fit_pct",
    "replay_chambers",
    "validate_log",
]
