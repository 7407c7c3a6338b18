"""Model validation: replay a measured log through the valve and chamber model.

The log's measured boom angle and valve commands drive the model's chamber pressures
(docs/calibration.md, §Model validation). The plant is the simulator's own,
:func:`~progvalve.plant.plant_derivative` (eq. 2-3 with the valves of docs/model/valves.md; on
the rig profile also valve lag, entrained air, leakage, line reliefs and cavitation voids,
docs/model/rig.md), with its motion taken from the log: the angle and its speed (and on the
rig the supply pressure) are the logged ones instead of eq. (1), and only the other states are
integrated. The valves take the logged commands through :func:`~progvalve.plant.command_valves`,
as in a run. A calibration from a log brings the parameters fitted with the valves
(:class:`ReplayPlant`).

The fit of each chamber is the normalised RMS error fit of system-identification tools,

    fit = 100 (1 − ‖y − ŷ‖ / ‖y − mean(y)‖)  %,

100 % for a perfect prediction, 0 % for one no better than the mean, negative when worse.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple

import numpy as np
from numpy.typing import NDArray

from progvalve.boom import BoomParams
from progvalve.calibration import LogCalibration
from progvalve.config import Plant, RunConfig
from progvalve.errors import ConfigError
from progvalve.flowmap import FlowMap, load_default_flowmap, map_bank
from progvalve.jit import kernel, python_version
from progvalve.plant import (
    INTEGRATOR,
    N_IDEAL_STATES,
    PLANT_STATE,
    PlantLoads,
    PlantSetup,
    RigSetup,
    Stages,
    ValveHold,
    command_valves,
    new_stages,
    new_valve_hold,
    plant_step,
)
from progvalve.sim import resolve_engine
from progvalve.valves import N_VALVES, ValveDeviation, _deviation_record

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

MAX_STEP_S = 2.5e-4
"""Longest integration step: each logged interval is split into steps no longer than this
(the simulator's plant step at its default 1 kHz control rate and 4 substeps)."""


class ReplayLog(NamedTuple):
    """The motion and commands of a measured log that drive :func:`replay_chambers`."""

    t_s: FloatArray
    q_rad: FloatArray
    qdot_rad_s: FloatArray
    ps_pa: FloatArray
    u_pct: FloatArray
    """(n, 5): the five commands at each sample."""


class ReplayOut(NamedTuple):
    """What :func:`replay_chambers` predicts at every logged sample."""

    p1_pa: FloatArray
    p2_pa: FloatArray
    qv_m3_s: FloatArray
    """(n, 5): the five valve flows."""


@kernel
def replay_chambers(
    p: PlantSetup,
    hold: ValveHold,
    log: ReplayLog,
    max_step_s: float,
    x: FloatArray,
    st: Stages,
    out: ReplayOut,
) -> int:
    """Predicted P1, P2 at every logged sample from the plant state ``x`` at the first.

    The plant is the simulator's (:func:`~progvalve.plant.plant_derivative`) with its motion
    taken from the log: at every RK4 stage the angle and speed (and on the rig the supply
    pressure) are the log's, linear over each interval, and only the other states (chamber
    pressures; on the rig the valves' openings and the void volumes) are integrated. Over
    interval k the valves hold the commands ``log.u_pct[k]``
    (:func:`~progvalve.plant.command_valves`), and steps of at most ``max_step_s`` of the
    simulator's integrator (:func:`~progvalve.plant.plant_step` with RK4, with the log's
    motion imposed) integrate the state. The valve flows at each sample go to
    ``out.qv_m3_s[k]``. Returns the index of the first sample whose prediction is not finite,
    or the number of samples.
    """
    P = PLANT_STATE
    t_s, q_rad, qdot_rad_s, ps_pa = log.t_s, log.q_rad, log.qdot_rad_s, log.ps_pa
    p1_out, p2_out, qv_out = out.p1_pa, out.p2_pa, out.qv_m3_s
    motion = st.motion
    n: int = t_s.shape[0]
    p1_out[0] = x[P.p1_pa]
    p2_out[0] = x[P.p2_pa]
    for k in range(n - 1):
        dt = t_s[k + 1] - t_s[k]
        command_valves(p, log.u_pct[k], hold, x, dt)
        steps = max(1, math.ceil(dt / max_step_s - 1e-9))
        h = dt / steps
        dq = q_rad[k + 1] - q_rad[k]
        dqd = qdot_rad_s[k + 1] - qdot_rad_s[k]
        dps = ps_pa[k + 1] - ps_pa[k]
        for j in range(steps):
            # the log's motion, linear over the interval, at the step's start, middle and end
            for row in range(3):
                f = (j + 0.5 * row) / steps
                motion[row, 0] = q_rad[k] + f * dq
                motion[row, 1] = qdot_rad_s[k] + f * dqd
                motion[row, 2] = ps_pa[k] + f * dps
            t0 = t_s[k] + (j + 0.0) / steps * dt
            t_mid = t_s[k] + (j + 0.5) / steps * dt
            t1 = t_s[k] + (j + 1.0) / steps * dt
            plant_step(p, hold, t0, t_mid, t1, h, True, True, True, x, st)
            if j == 0:
                for i in range(qv_out.shape[1]):
                    qv_out[k, i] = st.qv0[i]
        p1_out[k + 1] = x[P.p1_pa]
        p2_out[k + 1] = x[P.p2_pa]
        if not (math.isfinite(x[P.p1_pa]) and math.isfinite(x[P.p2_pa])):
            return k + 1
    for i in range(qv_out.shape[1]):
        qv_out[n - 1, i] = st.qv[i]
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


@dataclass(frozen=True)
class ReplayPlant:
    """The plant a log is replayed through, beside the valves and the boom's geometry
    (docs/calibration.md, §Model validation).

    ``profile="rig"`` (the default) is the rig plant's chamber side (docs/model/rig.md):
    valve lag as a state, entrained air, leakage across the piston, line reliefs and
    cavitation voids, at the logged supply pressure. ``profile="ideal"`` is the ideal model of
    eq. (2)-(3) with the ideal supply. ``None`` is the boom's nominal β_e and the rig's default
    air and leakage; a calibration from a log gives fitted values
    (:meth:`from_calibration`). ``sensor_delay_s`` is how far the logged sensors lag the
    logged commands: the model's pressures are compared with those logged that much later.
    """

    profile: Literal["rig", "ideal"] = "rig"
    beta_e_pa: float | None = None
    air_fraction: float | None = None
    leakage_m3_s_pa: float | None = None
    sensor_delay_s: float = 0.0
    lag_s: float | None = None
    """The valves' lag where their deviations leave it ``None`` (default: the profile's)."""
    hysteresis_pct: float | None = None
    """The same for their play."""

    @classmethod
    def from_parameters(cls, values: Mapping[str, float]) -> ReplayPlant:
        """The rig plant of a calibration's identified parameters
        (:meth:`~progvalve.calibration.LogCalibration.plant_parameters`)."""
        return cls(
            profile="rig",
            beta_e_pa=float(values["beta_e_pa"]),
            air_fraction=float(values["air_fraction"]),
            leakage_m3_s_pa=float(values["leakage_m3_s_pa"]),
            sensor_delay_s=float(values["sensor_delay_s"]),
            lag_s=float(values["lag_s"]),
            hysteresis_pct=float(values["hysteresis_pct"]),
        )

    @classmethod
    def from_calibration(cls, cal: LogCalibration) -> ReplayPlant:
        """The plant parameters fitted with the valves by
        :func:`~progvalve.calibration.calibrate_log`."""
        return cls.from_parameters(cal.plant_parameters())

    def validate(self) -> None:
        if self.profile not in ("rig", "ideal"):
            raise ConfigError("plant.profile", f"must be 'rig' or 'ideal', got {self.profile!r}")
        checks = (
            ("beta_e_pa", self.beta_e_pa, 1.0e7, 1.0e10),
            ("air_fraction", self.air_fraction, 0.0, 0.5),
            ("leakage_m3_s_pa", self.leakage_m3_s_pa, 0.0, 1.0e-9),
            ("sensor_delay_s", self.sensor_delay_s, 0.0, 0.5),
            ("lag_s", self.lag_s, 0.0, 1.0),
            ("hysteresis_pct", self.hysteresis_pct, 0.0, 50.0),
        )
        for name, v, lo, hi in checks:
            if v is None:
                continue
            if not (isinstance(v, int | float) and math.isfinite(v) and lo <= v <= hi):
                raise ConfigError(f"plant.{name}", f"must be within {lo:g} … {hi:g}, got {v!r}")
        if self.profile == "ideal":
            for name in ("air_fraction", "leakage_m3_s_pa"):
                if getattr(self, name) is not None:
                    raise ConfigError(f"plant.{name}", "the ideal model has none; use the rig")

    def valve(self, d: ValveDeviation) -> ValveDeviation:
        """``d`` with this plant's lag and play where it leaves them ``None``."""
        return dataclasses.replace(
            d,
            lag_s=self.lag_s if d.lag_s is None else d.lag_s,
            hysteresis_pct=self.hysteresis_pct if d.hysteresis_pct is None else d.hysteresis_pct,
        )

    def setup(self, boom: BoomParams) -> tuple[BoomParams, RigSetup]:
        """The replay's boom (β_e replaced where given) and rig numbers."""
        if self.beta_e_pa is not None:
            boom = dataclasses.replace(boom, beta_e_pa=float(self.beta_e_pa))
        plant = (
            Plant(air_fraction=self.air_fraction, leakage_m3_s_pa=self.leakage_m3_s_pa)
            if self.profile == "rig"
            else Plant()
        )
        cfg = RunConfig(profile=self.profile, plant=plant)
        return boom, RigSetup.from_config(cfg, boom)


def validate_log(
    series: Mapping[str, Any],
    maps: FlowMap | Sequence[FlowMap] | None = None,
    *,
    valves: Sequence[ValveDeviation] | None = None,
    boom: BoomParams | None = None,
    plant: ReplayPlant | None = None,
    engine: str = "compiled",
    max_step_s: float = MAX_STEP_S,
) -> ValidationResult:
    """Replay a measured log (the SI series of :class:`~progvalve.measured_log.MeasuredLog`:
    ``t_s, q_rad, p1_pa, p2_pa, ps_pa, u1_pct … u5_pct``) through the model.

    ``maps`` are the valves' flow maps (one for all five, or five: e.g. a calibration's maps),
    default the library's catalogue map; ``valves`` optional deviations of the real valves
    from them, with their lag and play (default none, and the profile's lag and play);
    ``plant`` the rest of the plant (default :class:`ReplayPlant`: the rig's, nominal). The
    angular speed is the central difference of the measured angle (``numpy.gradient``).
    """
    kind = resolve_engine(engine)
    boom = boom or BoomParams()
    plant = plant or ReplayPlant()
    plant.validate()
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

    # the sensors lag the commands: the plant's state at t is what they logged at t + delay
    delay = float(plant.sensor_delay_s)
    ts = np.minimum(t + delay, t[-1])
    q_s, ps_s, p1_s, p2_s = (np.interp(ts, t, y) for y in (q, ps, p1, p2))
    qdot = np.ascontiguousarray(np.gradient(q_s, t))

    rig_on = plant.profile == "rig"
    b, rig = plant.setup(boom)
    bank = map_bank(fms)
    dev = _deviation_record(tuple(plant.valve(d).resolved(rig_on) for d in devs))
    setup = PlantSetup(
        loads=PlantLoads(0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        rig=rig,
        boom=b.record,
        maps=bank,
        dev=dev,
        q_min_rad=b.q_min_rad,
        q_max_rad=b.q_max_rad,
        integrator=INTEGRATOR.rk4,  # the replay imposes the motion on RK4's stages
        substeps=1,
    )
    n_x = len(PLANT_STATE) if rig_on else N_IDEAL_STATES
    x = np.zeros(n_x)
    x[:N_IDEAL_STATES] = (q_s[0], qdot[0], p1_s[0], p2_s[0])
    hold = new_valve_hold(bank)
    hold.u_play[:] = u[0]
    hold.u_eff[:] = u[0]
    if rig_on:
        x[PLANT_STATE.ps_pa] = ps_s[0]
        x[PLANT_STATE.u1_eff_pct : PLANT_STATE.u5_eff_pct + 1] = u[0]
    replay = ReplayLog(
        t_s=t,
        q_rad=np.ascontiguousarray(q_s),
        qdot_rad_s=qdot,
        ps_pa=np.ascontiguousarray(ps_s),
        u_pct=u,
    )
    out = ReplayOut(p1_pa=np.zeros(n), p2_pa=np.zeros(n), qv_m3_s=np.zeros((n, N_VALVES)))
    fn = replay_chambers if kind == "compiled" else python_version(replay_chambers)
    with np.errstate(all="ignore"):
        done = int(fn(setup, hold, replay, float(max_step_s), x, new_stages(n_x), out))
    p1_hat, p2_hat, qv_out = out.p1_pa, out.p2_pa, out.qv_m3_s
    if done < n:
        raise ConfigError("series", f"the predicted pressures went non-finite at t = {t[done]} s")
    if delay > 0.0:
        # on the log's own time: what the sensors would show, the model's state delay earlier
        back = np.maximum(t - delay, t[0])
        p1_hat, p2_hat = np.interp(back, t, p1_hat), np.interp(back, t, p2_hat)
        qv_out = np.column_stack([np.interp(back, t, qv_out[:, i]) for i in range(N_VALVES)])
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
    "ReplayLog",
    "ReplayOut",
    "ReplayPlant",
    "ValidationResult",
    "nrmse_fit_pct",
    "replay_chambers",
    "validate_log",
]


def replay_plant(profile: str, fitted: Mapping[str, float] | None) -> ReplayPlant:
    """The plant a validation replays through: the ideal model, the rig's chamber side as a
    calibration fitted it (``fitted``, :meth:`LogCalibration.plant_parameters`), or the rig's
    nominal one."""
    if profile == "ideal":
        return ReplayPlant(profile="ideal")
    return ReplayPlant() if fitted is None else ReplayPlant.from_parameters(fitted)


def replay_description(
    maps: Sequence[FlowMap], sources: Sequence[str], plant: ReplayPlant, fitted: bool
) -> dict[str, Any]:
    """What a validation replayed through, JSON-ready: each valve's map and its source, and the
    plant with ``source`` ``calibration`` (the fitted rig plant) or ``nominal``."""
    return {
        "maps": [
            {"valve": i + 1, "name": fm.name, "source": src}
            for i, (fm, src) in enumerate(zip(maps, sources, strict=True))
        ],
        "plant": {
            **dataclasses.asdict(plant),
            "source": "calibration" if fitted and plant.profile == "rig" else "nominal",
        },
    }


def replay_start(
    res: ValidationResult, series: Mapping[str, Any], plant: ReplayPlant
) -> dict[str, Any]:
    """How the replay of :func:`validate_log` started, JSON-ready: the log's first sample (time,
    angle), the model's pressures there (the state it started from), the logged supply pressure
    on the rig, and in words how the rest of the state was set."""
    ps = series.get("ps_pa")
    return {
        "t_s": float(res.t_s[0]),
        "q_rad": float(np.asarray(series["q_rad"])[0]),
        "p1_pa": float(res.p1_predicted_pa[0]),
        "p2_pa": float(res.p2_predicted_pa[0]),
        "ps_pa": None if plant.profile == "ideal" or ps is None else float(np.asarray(ps)[0]),
        "method": initial_state_text(plant),
    }


def initial_state_text(plant: ReplayPlant) -> str:
    """How :func:`progvalve.validation.validate_log` sets the model's state from the log's first
    sample, in words."""
    delay = plant.sensor_delay_s
    lag = (
        f" (taken {1e3 * delay:.3g} ms later: the sensors' fitted delay behind the commands)"
        if delay > 0.0
        else ""
    )
    head = (
        "The model's state is set from it: the angle, its speed (the central difference of the "
        f"logged angle) and the measured P1 and P2{lag}"
    )
    if plant.profile == "ideal":
        return (
            f"{head}. From there the angle and its speed follow the log, the valves its commands, "
            "and the chamber pressures are the ideal model's own (eq. (2)-(3))."
        )
    return (
        f"{head}, the logged supply pressure, the valves open as their first commands say and "
        "no cavitation voids. From there the angle, its speed and the supply pressure follow the "
        "log, the valves its commands, and the chamber pressures are the model's own."
    )


WARM_UP_SAMPLES = 8


def warm_up() -> None:
    """Compile the replay's kernel, or load it from the on-disk cache, by replaying a few
    samples through both profiles (a service calls this at start, in the background)."""
    t = np.arange(WARM_UP_SAMPLES) * 2e-3
    flat = np.zeros(WARM_UP_SAMPLES)
    series = {
        "t_s": t,
        "q_rad": flat,
        "p1_pa": np.full(WARM_UP_SAMPLES, 2e6),
        "p2_pa": np.full(WARM_UP_SAMPLES, 2e6),
        **{f"u{i}_pct": flat for i in range(1, 6)},
    }
    for profile in ("rig", "ideal"):
        validate_log(series, plant=ReplayPlant(profile=profile))
