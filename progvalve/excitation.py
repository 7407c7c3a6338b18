"""Excitation plan for valve calibration (docs/calibration.md, §Excitation plan).

A calibration needs data in which every valve has been open over its command range and over a
spread of pressure drops. The plan is a sequence of rest-to-rest S-curve moves
(docs/model/trajectory.md, §Reference from a list of moves) over most of the joint range, with
peak velocities stepping from slow to fast (the flow, hence each valve's command, grows with the
speed) and alternating long and short strokes at different heights (the gravity load, hence
the chamber pressures and the valves' ΔP, changes with the angle). Extending moves are served by
valves 2 with 5 or 3 (SE, HSRE), retracting moves by valve 1 with 4 or 3 (SR, LSRR): the
schedule's ``mode`` column is the standard mode of each phase's direction (SE up, SR down, HOLD at
rest). A run with ``modes: "auto"`` lets the selector substitute the regeneration mode of the
same direction, which is what exercises valve 3, except on every third pair of moves, which the
plan's table marks for the standard modes (:func:`~progvalve.trajectory.standard_at`): on a
boom whose weight always loads the head, a retraction can always regenerate, and only those
moves open valve 4 over its range.

:func:`excitation_plan` returns the plan; ``plan.table`` is the reference a run follows
(``simulate(cfg, reference=plan.table)``). :func:`practice_log` runs it on the simulated rig
and writes what the rig's sensors saw as a measured log, with its true valves, for practice
without a machine (docs/calibration.md, §Practice without a machine).
"""

from __future__ import annotations

import dataclasses
import io
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from progvalve.boom import BoomParams, kinematics
from progvalve.config import Profile, RunConfig
from progvalve.errors import ConfigError, SimulationError
from progvalve.flowmap import FlowMap
from progvalve.modes import Mode
from progvalve.trajectory import TrajectoryTable, reference_many, table_from_moves
from progvalve.valves import N_VALVES, ValveDeviation

if TYPE_CHECKING:
    from progvalve.measured_log import MeasuredLog
    from progvalve.sim import SimResult

FloatArray = NDArray[np.float64]

PLAN_TIME_UNITS = ("s", "ms")
PLAN_ANGLE_UNITS = ("rad", "deg", "m", "mm")
"""Units of :meth:`ExcitationPlan.to_csv`: the angle, or the cylinder length in m or mm."""
MIN_PLAN_RATE_HZ = 1.0
MAX_PLAN_RATE_HZ = 1000.0
"""Sample rates of a plan: at most the controller's 1 kHz."""

MAX_PLAN_S = 60.0
"""Longest plan [s]."""
MIN_PLAN_S = 5.0
"""Shortest plan that still steps through the speeds [s]."""

SPEEDS_RAD_S = (0.06, 0.12, 0.2, 0.3, 0.45, 0.6, 0.8, 1.0)
"""Peak velocities of the moves, slow to fast [rad/s]."""
A_MAX_RAD_S2 = 2.0
JERK_MAX_RAD_S3 = 20.0
DWELL_S = 0.4
HOLD_S = 0.5
RANGE_MARGIN_RAD = 0.06
"""Distance kept from the end stops [rad]."""
STANDARD_EVERY = 3
"""Every this many pairs of moves, one is served in the standard modes only (valve 4)."""


@dataclass(frozen=True)
class ExcitationPlan:
    """A reference and its mode schedule, sampled every ``dt_s``, plus the table a run follows."""

    t_s: FloatArray
    q_d_rad: FloatArray
    qd_dot_rad_s: FloatArray
    mode: tuple[str, ...]
    table: TrajectoryTable
    duration_s: float

    def to_csv(self, *, time: str = "s", angle: str = "rad", boom: BoomParams | None = None) -> str:
        """The plan as CSV, one row per sample: the time (``time`` ``s`` or ``ms``), the
        reference and its rate (``angle`` ``rad``, ``deg``, or the cylinder's pin-to-pin length
        and its speed in ``m`` or ``mm`` by the kinematics of ``boom``, docs/model/boom.md,
        §Kinematics: ẋ = ∂x/∂q · q̇) and the ``mode``. The default is
        ``t_s,q_d_rad,qd_dot_rad_s,mode``.

        Raises
        ------
        ConfigError
            Naming ``time`` or ``angle`` for a unit it does not know.
        """
        if time not in PLAN_TIME_UNITS:
            raise ConfigError("time", f"unknown unit {time!r}; known: {', '.join(PLAN_TIME_UNITS)}")
        if angle not in PLAN_ANGLE_UNITS:
            raise ConfigError(
                "angle", f"unknown unit {angle!r}; known: {', '.join(PLAN_ANGLE_UNITS)}"
            )
        t = self.t_s * (1.0e3 if time == "ms" else 1.0)
        t_dec = 1 if time == "ms" else 4
        if angle in ("m", "mm"):
            b = boom or BoomParams()
            k = 1.0e3 if angle == "mm" else 1.0
            kin = [kinematics(b, float(q)) for q in self.q_d_rad]
            pos = np.array([c.x_m for c in kin]) * k
            rate = np.array([c.dxdq_m for c in kin]) * self.qd_dot_rad_s * k
            head = f"t_{time},x_d_{angle},xd_dot_{angle}_s,mode"
            dec = 3 if angle == "mm" else 6
        else:
            k = 180.0 / math.pi if angle == "deg" else 1.0
            pos, rate = self.q_d_rad * k, self.qd_dot_rad_s * k
            head = f"t_{time},q_d_{angle},qd_dot_{angle}_s,mode"
            dec = 4 if angle == "deg" else 6
        lines = [head]
        for tv, q, v, m in zip(t, pos, rate, self.mode, strict=True):
            lines.append(f"{tv:.{t_dec}f},{q:.{dec}f},{v:.{dec}f},{m}")
        return "\n".join(lines) + "\n"


def planned_mode(qd_dot_rad_s: float, v_moving_rad_s: float = 1.0e-3) -> str:
    """The standard mode of the reference's direction: SE extending, SR retracting, else HOLD
    (docs/model/modes.md, §Working modes)."""
    if qd_dot_rad_s > v_moving_rad_s:
        return Mode.SE.name
    if qd_dot_rad_s < -v_moving_rad_s:
        return Mode.SR.name
    return Mode.HOLD.name


def excitation_plan(
    duration_s: float = 40.0, boom: BoomParams | None = None, dt_s: float = 0.01
) -> ExcitationPlan:
    """The excitation plan of ``duration_s`` on ``boom`` (default the reference boom).

    Raises
    ------
    ConfigError
        Naming ``duration_s`` outside [5, 60] s or ``dt_s`` outside (0, 1] s.
    """
    if not (isinstance(duration_s, int | float) and MIN_PLAN_S <= duration_s <= MAX_PLAN_S):
        raise ConfigError(
            "duration_s", f"must be within {MIN_PLAN_S:g} … {MAX_PLAN_S:g} s, got {duration_s!r}"
        )
    if not (isinstance(dt_s, int | float) and 0.0 < dt_s <= 1.0):
        raise ConfigError("dt_s", f"must be within (0, 1] s, got {dt_s!r}")
    b = boom or BoomParams()
    lo = b.q_min_rad + RANGE_MARGIN_RAD
    hi = b.q_max_rad - RANGE_MARGIN_RAD
    span = hi - lo
    # Stroke pairs (bottom, top) as fractions of the range: full, upper, lower, middle.
    strokes = ((0.0, 1.0), (0.45, 1.0), (0.0, 0.55), (0.2, 0.8))
    moves: list[tuple[float, float, float, float, float]] = []
    standard: list[bool] = []
    t, q = HOLD_S, lo
    k = 0
    budget = duration_s - HOLD_S
    while True:
        v = SPEEDS_RAD_S[k % len(SPEEDS_RAD_S)]
        bot, top = strokes[k % len(strokes)]
        # a slow move covers only part of the stroke so that it does not eat the budget
        reach = min(1.0, max(0.3, v * budget / (4.0 * len(SPEEDS_RAD_S) * span)))
        up = lo + span * (bot + (top - bot) * reach) if bot > 0.0 else lo + span * top * reach
        down = lo + span * bot
        added = 0.0
        pair = []
        for target in (max(up, q + 0.05), down):
            dist = abs(target - q)
            dur = _move_time(dist, v) + DWELL_S
            added += dur
            pair.append((target, v, A_MAX_RAD_S2, JERK_MAX_RAD_S3, DWELL_S))
            q = target
        if t + added > duration_s:
            break
        moves += pair
        standard += [k % STANDARD_EVERY == STANDARD_EVERY - 1] * 2
        t += added
        k += 1
    table = table_from_moves(lo, moves, hold_s=HOLD_S, standard=standard)
    n = math.floor(duration_s / dt_s + 1e-9) + 1
    ts = np.arange(n, dtype=np.float64) * dt_s
    out = np.empty((4, n))
    reference_many(table, ts, out)
    modes = tuple(planned_mode(float(v)) for v in out[1])
    return ExcitationPlan(ts, out[0].copy(), out[1].copy(), modes, table, float(duration_s))


def _move_time(distance_rad: float, v_max_rad_s: float) -> float:
    from progvalve.trajectory import plan_move

    return plan_move(distance_rad, v_max_rad_s, A_MAX_RAD_S2, JERK_MAX_RAD_S3).duration_s


# -- practice without a machine -----------------------------------------------------------------

PRACTICE_GAIN_BOUND = 0.15
"""Random practice valves: gain errors drawn uniformly within ± this (fraction)."""
PRACTICE_SHIFT_BOUND_PCT = 3.0
"""... and dead-band shifts within ± this (%)."""
PRACTICE_UNITS = {"time": "s", "angle": "deg", "pressure": "bar", "command": "pct"}
"""The units a practice log is written in unless told otherwise."""
PRACTICE_RATE_HZ = 500.0
"""Its sample rate unless told otherwise (a rig logger's)."""
PRACTICE_PLANT_STEPS = {"plant_integrator": "rk4", "plant_substeps": 4}
"""The plant step of a practice log: four RK4 steps per sample, the finest default step
(docs/model/simulation.md, §Accuracy of the plant step), not the one ROS2 step of an
interactive rig run. A practice log stands in for a measurement of the machine whose true
valves it reports, and the calibration replays it on RK4: the truth is computed to within
about 100 Pa per sample, so that what a calibration misses is the model's and the sensors'
doing, not the integrator's."""


def random_valves(
    seed: int,
    gain_bound: float = PRACTICE_GAIN_BOUND,
    shift_bound_pct: float = PRACTICE_SHIFT_BOUND_PCT,
) -> tuple[ValveDeviation, ...]:
    """Five valves with gain errors and dead-band shifts drawn uniformly within the bounds,
    by ``numpy.random.default_rng(seed)`` (five gains, then five shifts)."""
    if not (isinstance(seed, int) and not isinstance(seed, bool) and seed >= 0):
        raise ConfigError("valve_seed", f"must be an integer >= 0, got {seed!r}")
    rng = np.random.default_rng(seed)
    g = rng.uniform(-gain_bound, gain_bound, N_VALVES)
    sh = rng.uniform(-shift_bound_pct, shift_bound_pct, N_VALVES)
    return tuple(
        ValveDeviation(gain_error=float(a), deadband_shift_pct=float(b))
        for a, b in zip(g, sh, strict=True)
    )


@dataclass(frozen=True)
class PracticeLog:
    """An excitation plan run on the simulated rig and written as a measured log.

    ``text`` is the log's CSV as a rig logger would write it; ``log`` the same file read back
    (:func:`~progvalve.measured_log.read_measured_log`), which is what an upload of it stores;
    ``valves`` are the true valves the run had, the answer a calibration of the log should
    find; ``config`` the run's config and ``result`` the run.
    """

    text: str
    log: MeasuredLog
    valves: tuple[ValveDeviation, ...]
    config: RunConfig
    plan: ExcitationPlan
    result: SimResult
    units: dict[str, str]
    rate_hz: float
    max_current_ma: float | None
    valve_seed: int | None

    def truth(self) -> dict[str, Any]:
        """What made the log, JSON-ready: the true valves, payload, noise seed, plan length,
        profile, units and rate."""
        return {
            "valves": [
                {"gain_error": v.gain_error, "deadband_shift_pct": v.deadband_shift_pct}
                for v in self.valves
            ],
            "valve_seed": self.valve_seed,
            "payload_kg": self.config.payload_kg,
            "seed": self.config.seed,
            "duration_s": self.plan.duration_s,
            "profile": self.config.profile,
            "units": dict(self.units),
            "rate_hz": self.rate_hz,
            "max_current_ma": self.max_current_ma,
        }


def practice_log(
    *,
    duration_s: float = 40.0,
    valves: Sequence[ValveDeviation] | None = None,
    valve_seed: int = 1,
    payload_kg: float = 0.0,
    seed: int = 1,
    profile: Profile = "rig",
    units: Mapping[str, str] | None = None,
    rate_hz: float = PRACTICE_RATE_HZ,
    max_current_ma: float | None = None,
    mode: bool = False,
    delimiter: str = ",",
    flowmap: FlowMap | None = None,
    progress: Callable[[float], None] | None = None,
) -> PracticeLog:
    """Run the excitation plan of ``duration_s`` on the simulated machine and write what its
    sensors saw as a measured log (docs/calibration.md, §Practice without a machine).

    The machine is the ``profile`` plant (the rig by default: valve lag and play, sensor noise
    from ``seed``, friction, leakage, air, parameter mismatch) carrying ``payload_kg``, its
    ARC following the plan (``modes: "auto"``, so that the regeneration modes open valve 3),
    on the valves ``valves`` (five deviations from ``flowmap``, default the shipped map), or
    on :func:`random_valves` of ``valve_seed`` when none are given (``valve_seed`` is the
    machine, ``seed`` its sensor noise: two logs of one machine differ in ``seed`` only). The log
    is written by :func:`~progvalve.measured_log.write_measured_log` in ``units`` (default
    :data:`PRACTICE_UNITS`) at ``rate_hz`` (1 kHz divided by a whole number), ``mode`` with
    the mode column, the commands in mA with ``max_current_ma``. ``progress(fraction)`` follows
    the run.

    Raises
    ------
    ConfigError
        Naming the field: the plan's ``duration_s``, a run-config field (``payload_kg``,
        ``seed``, ``valves[i].gain_error`` …), ``rate_hz``, ``units.*`` or ``max_current_ma``.
    SimulationError
        When the run does not finish.
    """
    from progvalve.measured_log import read_measured_log, write_measured_log
    from progvalve.sim import simulate

    plan = excitation_plan(duration_s)
    chosen = {**PRACTICE_UNITS, **dict(units or {})}
    vs: int | None
    if valves is None:
        vs = valve_seed
        true_valves = random_valves(vs)
    else:
        vs = None
        true_valves = tuple(valves)
    cfg = RunConfig.from_dict(
        {
            "profile": profile,
            "duration_s": plan.duration_s,
            "payload_kg": payload_kg,
            "seed": seed,
            "valves": [dataclasses.asdict(v) for v in true_valves],
            "log_every": 1,
            **PRACTICE_PLANT_STEPS,
        }
    )
    if chosen.get("command") == "ma" and max_current_ma is None:
        raise ConfigError("max_current_ma", "commands in mA need the coil's full-scale current")

    def on_progress(fraction: float, row: Mapping[str, float]) -> None:
        if progress is not None:
            progress(float(fraction))

    res = simulate(cfg, flowmap=flowmap, reference=plan.table, progress=on_progress)
    if res.status != "done":
        raise SimulationError(f"the practice run did not finish: {res.status}, {res.error}")
    buf = io.StringIO()
    comments = [
        f"practice log: the {plan.duration_s:g} s excitation plan on the simulated machine "
        f"({profile} profile), payload {payload_kg:g} kg, noise seed {seed}",
        "valves: "
        + (f"random, valve seed {vs}" if vs is not None else "as given")
        + f", on the catalogue map {(flowmap.name if flowmap else 'generic-poppet-30lpm')}",
    ]
    write_measured_log(
        res,
        buf,
        units=chosen,
        rate_hz=rate_hz,
        mode=mode,
        max_current_ma=max_current_ma,
        delimiter=delimiter,
        comments=comments,
    )
    text = buf.getvalue()
    log = read_measured_log(text, max_current_ma=max_current_ma)
    return PracticeLog(
        text, log, true_valves, cfg, plan, res, chosen, float(rate_hz), max_current_ma, vs
    )
