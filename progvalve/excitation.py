"""Excitation plan for valve calibration (docs/calibration.md, §Excitation plan).

A calibration needs data in which every valve has been open over its command range and over a
spread of pressure drops. The plan is a sequence of rest-to-rest S-curve moves
(docs/model/trajectory.md, §Reference from a list of moves) over most of the joint range, with
peak velocities stepping from slow to fast (the flow, hence each valve's command, grows with the
speed) and alternating long and short strokes at different heights (the gravity load, hence
the chamber pressures and the valves' ΔP, changes with the angle). Extending moves are served by
valves 2 with 5 or 3 (SE, HSRE), retracting moves by valve 1 with 4 or 3 (SR, LSRR): the
schedule's ``mode`` column is the standard mode of each phase's direction (SE up, SR down, HOLD at
rest), and a run with ``modes: "auto"`` lets the selector substitute the regeneration mode of
the same direction, which is what exercises valve 3.

:func:`excitation_plan` returns the plan; ``plan.table`` is the reference a run follows
(``simulate(cfg, reference=plan.table)``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from progvalve.boom import BoomParams
from progvalve.errors import ConfigError
from progvalve.modes import Mode
from progvalve.trajectory import TrajectoryTable, reference_many, table_from_moves

FloatArray = NDArray[np.float64]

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


@dataclass(frozen=True)
class ExcitationPlan:
    """A reference and its mode schedule, sampled every ``dt_s``, plus the table a run follows."""

    t_s: FloatArray
    q_d_rad: FloatArray
    qd_dot_rad_s: FloatArray
    mode: tuple[str, ...]
    table: TrajectoryTable
    duration_s: float

    def to_csv(self) -> str:
        """The plan as CSV: ``t_s,q_d_rad,qd_dot_rad_s,mode``, one row per sample."""
        lines = ["t_s,q_d_rad,qd_dot_rad_s,mode"]
        for t, q, v, m in zip(self.t_s, self.q_d_rad, self.qd_dot_rad_s, self.mode, strict=True):
            lines.append(f"{t:.4f},{q:.6f},{v:.6f},{m}")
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
        t += added
        k += 1
    table = table_from_moves(lo, moves, hold_s=HOLD_S)
    n = math.floor(duration_s / dt_s + 1e-9) + 1
    ts = np.arange(n, dtype=np.float64) * dt_s
    out = np.empty((4, n))
    reference_many(table, ts, out)
    modes = tuple(planned_mode(float(v)) for v in out[1])
    return ExcitationPlan(ts, out[0].copy(), out[1].copy(), modes, table, float(duration_s))


def _move_time(distance_rad: float, v_max_rad_s: float) -> float:
    from progvalve.trajectory import plan_move

    return plan_move(distance_rad, v_max_rad_s, A_MAX_RAD_S2, JERK_MAX_RAD_S3).duration_s
