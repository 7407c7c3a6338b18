"""Reference trajectory of the boom joint (docs/model/trajectory.md, §Reference trajectory).

The reference is a sequence of repeated rest-to-rest point-to-point moves between
``q_start_rad`` and ``q_end_rad`` with dwells between them::

    hold_s at q_start | move up | dwell_s | move down | dwell_s | move up | ...

Each move is a symmetric jerk-limited "S-curve" with seven segments (jerk ``+j, 0, -j, 0, -j,
0, +j`` times the direction of the move), so that q_d, q̇_d and q̈_d are continuous, the jerk
q⃛_d is piecewise constant and bounded by ``jerk_max_rad_s3``, ``|q̇_d| ≤ v_max_rad_s`` and
``|q̈_d| ≤ a_max_rad_s2``. The controller (docs/model/controller.md, §The controller) uses all four
signals.

Segment durations of one move of distance ``D`` with limits ``v``, ``a``, ``j``
(see :func:`plan_move`)::

    t_j  jerk phase          (acceleration ramps between 0 and a_p = j·t_j)
    t_c  constant-accel      (|q̈| = a_p)
    t_v  cruise              (|q̇| = v_p)
    accel phase   t_a = 2·t_j + t_c,  reaches v_p = a_p·(t_j + t_c)
    move duration T = 2·t_a + t_v,    D = v_p·(t_a + t_v)

Four cases arise: both limits reached; ``v`` reached but not ``a`` (``v·j < a²``); ``a`` reached
but not ``v`` (move too short for a cruise); neither reached (very short move). In the last
two the peak velocity ``v_p`` is the closed-form root of ``D = v_p·t_a(v_p)``.

With the defaults (D = 0.8 rad, v = 1 rad/s, a = 2 rad/s², j = 20 rad/s³): t_j = 0.1 s,
t_c = 0.4 s, t_v = 0.2 s and T = 1.4 s; with a 0.5 s hold and 1.5 s dwells the moves of a
12 s run start at 0.5, 3.4, 6.3 and 9.2 s and the run ends in a dwell.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from progvalve.errors import ConfigError
from progvalve.jit import inlined_kernel, kernel

__all__ = [
    "MoveProfile",
    "Trajectory",
    "TrajectoryParams",
    "TrajectoryTable",
    "plan_move",
    "reference_and_standard_at",
    "reference_at",
]

FloatArray = npt.NDArray[np.float64]

_LIMIT_FIELDS = ("v_max_rad_s", "a_max_rad_s2", "jerk_max_rad_s3")
_DURATION_FIELDS = ("dwell_s", "hold_s")


@dataclass(frozen=True)
class TrajectoryParams:
    """Parameters of the reference trajectory (docs/model/trajectory.md, §Reference trajectory;
    defaults are the reference run).

    Parameters
    ----------
    q_start_rad:
        Joint angle held at the start and reached at the end of every down move [rad].
    q_end_rad:
        Joint angle reached at the end of every up move [rad]. ``q_end_rad == q_start_rad``
        gives a constant reference.
    v_max_rad_s:
        Velocity limit, > 0 [rad/s].
    a_max_rad_s2:
        Acceleration limit, > 0 [rad/s²].
    jerk_max_rad_s3:
        Jerk limit, > 0 [rad/s³].
    dwell_s:
        Rest between consecutive moves, ≥ 0 [s].
    hold_s:
        Rest at ``q_start_rad`` before the first move, ≥ 0 [s].

    Raises
    ------
    ConfigError
        Naming the field (``"trajectory.<name>"``) for a non-numeric or non-finite value, a
        limit ≤ 0 or a negative duration.
    """

    q_start_rad: float = -0.30
    q_end_rad: float = 0.50
    v_max_rad_s: float = 1.0
    a_max_rad_s2: float = 2.0
    jerk_max_rad_s3: float = 20.0
    dwell_s: float = 1.5
    hold_s: float = 0.5

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            field = f"trajectory.{f.name}"
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ConfigError(field, f"must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ConfigError(field, f"must be finite, got {value!r}")
            if f.name in _LIMIT_FIELDS and value <= 0.0:
                raise ConfigError(field, f"must be > 0, got {value!r}")
            if f.name in _DURATION_FIELDS and value < 0.0:
                raise ConfigError(field, f"must be ≥ 0, got {value!r}")


@dataclass(frozen=True)
class MoveProfile:
    """Timing of one symmetric jerk-limited rest-to-rest move
    (docs/model/trajectory.md, §Reference trajectory).

    Parameters
    ----------
    distance_rad:
        Travelled distance ``D`` ≥ 0 [rad].
    jerk_rad_s3:
        Jerk magnitude used in the jerk phases (the jerk limit) [rad/s³].
    t_j_s:
        Duration of each of the four jerk phases [s].
    t_c_s:
        Duration of each of the two constant-acceleration phases [s].
    t_v_s:
        Duration of the cruise phase [s].
    v_peak_rad_s:
        Cruise (peak) velocity ≤ v_max [rad/s].
    a_peak_rad_s2:
        Peak acceleration ``j·t_j`` ≤ a_max [rad/s²].
    """

    distance_rad: float
    jerk_rad_s3: float
    t_j_s: float
    t_c_s: float
    t_v_s: float
    v_peak_rad_s: float
    a_peak_rad_s2: float

    @property
    def duration_s(self) -> float:
        """Total move time ``4·t_j + 2·t_c + t_v`` [s]."""
        return 4.0 * self.t_j_s + 2.0 * self.t_c_s + self.t_v_s

    @property
    def segment_durations_s(self) -> tuple[float, ...]:
        """Durations of the seven segments, in order (jerk +j, 0, −j, 0, −j, 0, +j) [s]."""
        tj, tc = self.t_j_s, self.t_c_s
        return (tj, tc, tj, self.t_v_s, tj, tc, tj)


def plan_move(
    distance_rad: float, v_max_rad_s: float, a_max_rad_s2: float, jerk_max_rad_s3: float
) -> MoveProfile:
    """Time-optimal symmetric S-curve for a rest-to-rest move
    (docs/model/trajectory.md, §Reference trajectory).

    Parameters
    ----------
    distance_rad:
        Distance ``D`` ≥ 0 [rad] (the direction is applied by the caller).
    v_max_rad_s, a_max_rad_s2, jerk_max_rad_s3:
        Limits ``v``, ``a``, ``j`` > 0 [rad/s, rad/s², rad/s³].

    Returns
    -------
    MoveProfile
        Segment durations and peaks. ``D = 0`` gives an all-zero profile.

    Notes
    -----
    Accelerating from rest to ``v_p`` with jerk ``j`` and acceleration limit ``a`` takes
    ``t_a = v_p/a + a/j`` when ``v_p ≥ a²/j`` (``a`` reached) and ``t_a = 2·sqrt(v_p/j)``
    otherwise; the accel and decel phases together cover ``v_p·t_a``. If ``v·t_a(v) ≤ D`` the
    move cruises at ``v`` for ``t_v = D/v − t_a``. Otherwise ``t_v = 0`` and ``v_p`` solves
    ``v_p·t_a(v_p) = D``:

    * ``D ≥ 2a³/j²`` (``a`` reached): ``v_p²/a + v_p·a/j = D``, whose positive root is
      ``v_p = 2aD / (a²/j + sqrt(a⁴/j² + 4aD))`` (written without cancellation);
    * else: ``D = 2·j·t_j³``, ``t_j = (D/(2j))^(1/3)``, ``v_p = j·t_j²``.
    """
    D, v, a, j = distance_rad, v_max_rad_s, a_max_rad_s2, jerk_max_rad_s3
    if D <= 0.0:
        return MoveProfile(D, j, 0.0, 0.0, 0.0, 0.0, 0.0)
    # Accel phase to the full velocity v.
    if v * j >= a * a:
        t_j, t_c = a / j, v / a - a / j
    else:
        t_j, t_c = math.sqrt(v / j), 0.0
    t_a = 2.0 * t_j + t_c
    if v * t_a <= D:
        t_v = D / v - t_a
        return MoveProfile(D, j, t_j, t_c, t_v, v, j * t_j)
    # No cruise: reduced peak velocity.
    if D * j * j >= 2.0 * a**3:
        b = a * a / j
        v_p = 2.0 * a * D / (b + math.sqrt(b * b + 4.0 * a * D))
        t_j, t_c = a / j, max(v_p / a - a / j, 0.0)
    else:
        t_j, t_c = (D / (2.0 * j)) ** (1.0 / 3.0), 0.0
        v_p = j * t_j * t_j
    return MoveProfile(D, j, t_j, t_c, 0.0, v_p, j * t_j)


# A segment is (t0_s, c0, c1, c2, c3) with q(t) = c0 + c1·τ + c2·τ² + c3·τ³, τ = t − t0_s.
_Segment = tuple[float, float, float, float, float]


def _move_segments(profile: MoveProfile, t0_s: float, q0_rad: float, sign: float) -> list[_Segment]:
    """Polynomial segments of one move starting at rest at ``q0_rad`` at time ``t0_s``.

    The accel half is integrated forward from rest; the decel half is its mirror image about
    the move's midpoint (``p(T − τ) = D − p(τ)``, ``v(T − τ) = v(τ)``, ``a(T − τ) = −a(τ)``),
    so the endpoint is ``D`` up to one rounding.
    """
    j = profile.jerk_rad_s3
    t_j, t_c = profile.t_j_s, profile.t_c_s
    D = profile.distance_rad
    a_p = j * t_j
    # States (p, v, a) of the accel half at τ = 0, t_j, t_j + t_c, t_a.
    s0 = (0.0, 0.0, 0.0)
    s1 = (j * t_j**3 / 6.0, j * t_j**2 / 2.0, a_p)
    s2 = (s1[0] + s1[1] * t_c + a_p * t_c**2 / 2.0, s1[1] + a_p * t_c, a_p)
    s3 = (
        s2[0] + s2[1] * t_j + a_p * t_j**2 / 2.0 - j * t_j**3 / 6.0,
        s2[1] + a_p * t_j - j * t_j**2 / 2.0,
        0.0,
    )

    def mirror(s: tuple[float, float, float]) -> tuple[float, float, float]:
        return (D - s[0], s[1], -s[2])

    # Segment start states; the cruise starts at s3 and ends at the mirror of s3.
    starts = (s0, s1, s2, s3, mirror(s3), mirror(s2), mirror(s1))
    jerks = (j, 0.0, -j, 0.0, -j, 0.0, j)
    out: list[_Segment] = []
    t = t0_s
    for (p, v, a), jerk, dur in zip(starts, jerks, profile.segment_durations_s, strict=True):
        out.append((t, q0_rad + sign * p, sign * v, sign * a / 2.0, sign * jerk / 6.0))
        t += dur
    return out


class TrajectoryTable(NamedTuple):
    """The reference as the kernels take it: one cycle's cubic segments and the timing.

    ``coef[s]`` = (t0, c0, c1, c2, c3, 2·c2, 3·c3, 6·c3) of segment s, with
    q(t) = c0 + c1·τ + c2·τ² + c3·τ³, τ = t − t0 within the cycle; ``starts[s]`` = t0;
    ``standard[s]`` 1 where the segment is to be served in the standard modes only (no
    regeneration, docs/model/trajectory.md, §Reference from a list of moves), else 0.
    """

    starts: FloatArray
    coef: FloatArray
    hold_s: float
    cycle_s: float
    q_start_rad: float
    constant: bool
    standard: FloatArray


@kernel
def segment_at(tr: TrajectoryTable, t_s: float) -> tuple[int, float]:
    """The segment of the table at ``t_s`` and the time into it (−1 and 0 before the first
    move's start or for a constant reference; negative times count as 0)."""
    if t_s < 0.0:
        t_s = 0.0
    tau = t_s - tr.hold_s
    if tau < 0.0 or tr.constant:
        return -1, 0.0
    tau = np.fmod(tau, tr.cycle_s)  # C fmod (exact), in both the compiled and Python runs
    lo = 0
    hi = tr.starts.shape[0]
    while lo < hi:  # bisect_right over the segment start times
        mid = (lo + hi) // 2
        if tau < tr.starts[mid]:
            hi = mid
        else:
            lo = mid + 1
    return lo - 1, tau - tr.starts[lo - 1]


@inlined_kernel
def reference_in_segment(
    tr: TrajectoryTable, k: int, x: float
) -> tuple[float, float, float, float]:
    """(q_d, q̇_d, q̈_d, q⃛_d) at time ``x`` into segment ``k`` of the table (:func:`segment_at`;
    −1 before the first move or for a constant reference)."""
    if k < 0:
        return tr.q_start_rad, 0.0, 0.0, 0.0
    c = tr.coef[k]
    return (
        c[1] + x * (c[2] + x * (c[3] + x * c[4])),
        c[2] + x * (c[5] + x * c[6]),
        c[5] + x * c[7],
        c[7],
    )


@kernel
def reference_at(tr: TrajectoryTable, t_s: float) -> tuple[float, float, float, float]:
    """(q_d, q̇_d, q̈_d, q⃛_d) at ``t_s`` (negative times count as 0; docs/model/trajectory.md)."""
    k, x = segment_at(tr, t_s)
    return reference_in_segment(tr, k, x)


@inlined_kernel
def standard_in_segment(tr: TrajectoryTable, k: int) -> bool:
    """True where segment ``k`` of the table (:func:`segment_at`) is to be served in the
    standard modes only."""
    return k >= 0 and tr.standard[k] != 0.0


@kernel
def standard_at(tr: TrajectoryTable, t_s: float) -> bool:
    """True where the reference at ``t_s`` is to be served in the standard modes only."""
    k, _ = segment_at(tr, t_s)
    return standard_in_segment(tr, k)


@kernel
def reference_and_standard_at(
    tr: TrajectoryTable, t_s: float
) -> tuple[tuple[float, float, float, float], bool]:
    """:func:`reference_at` and :func:`standard_at` at ``t_s`` from one segment lookup (the
    sample loop needs both at every sample)."""
    k, x = segment_at(tr, t_s)
    return reference_in_segment(tr, k, x), standard_in_segment(tr, k)


@kernel
def reference_many(tr: TrajectoryTable, t_s: FloatArray, out: FloatArray) -> None:
    """``out[:, n]`` = the reference at ``t_s[n]`` (out has shape (4, n))."""
    for n in range(t_s.shape[0]):
        q, qd, qdd, qddd = reference_at(tr, t_s[n])
        out[0, n] = q
        out[1, n] = qd
        out[2, n] = qdd
        out[3, n] = qddd


class Trajectory:
    """Periodic jerk-limited point-to-point reference q_d(t)
    (docs/model/trajectory.md, §Reference trajectory).

    Parameters
    ----------
    params:
        Trajectory parameters; defaults are the reference run.

    Attributes
    ----------
    params:
        The parameters it was built from.
    move:
        Timing of one move (:class:`MoveProfile`); up and down moves share it.

    Notes
    -----
    Time layout: ``[0, hold_s)`` rest at ``q_start_rad``; then a cycle of length
    :attr:`cycle_s` = ``2·(move_duration_s + dwell_s)`` repeated forever: move to ``q_end_rad``,
    dwell, move back to ``q_start_rad``, dwell. The cycle is stored as a table of cubic
    segments (16 at most) located by :func:`bisect.bisect_right` after reducing the time
    modulo the cycle. Negative times are treated as 0. Times must be finite.
    """

    def __init__(self, params: TrajectoryParams | None = None) -> None:
        self.params = TrajectoryParams() if params is None else params
        p = self.params
        distance = abs(p.q_end_rad - p.q_start_rad)
        self.move = plan_move(distance, p.v_max_rad_s, p.a_max_rad_s2, p.jerk_max_rad_s3)
        self._hold_s = float(p.hold_s)
        self._q_start = float(p.q_start_rad)
        self._constant = distance == 0.0
        T = self.move.duration_s
        self._cycle_s = 2.0 * (T + p.dwell_s) if not self._constant else 2.0 * p.dwell_s
        sign = 1.0 if p.q_end_rad >= p.q_start_rad else -1.0
        segments: list[_Segment] = []
        if not self._constant:
            segments += _move_segments(self.move, 0.0, p.q_start_rad, sign)
            segments.append((T, float(p.q_end_rad), 0.0, 0.0, 0.0))
            segments += _move_segments(self.move, T + p.dwell_s, p.q_end_rad, -sign)
            segments.append((2.0 * T + p.dwell_s, float(p.q_start_rad), 0.0, 0.0, 0.0))
        else:
            segments.append((0.0, float(p.q_start_rad), 0.0, 0.0, 0.0))
        # Drop empty segments (a later segment with the same start wins anyway).
        kept = [
            s for k, s in enumerate(segments) if k + 1 == len(segments) or segments[k + 1][0] > s[0]
        ]
        coef = np.array(
            [(t0, c0, c1, c2, c3, 2.0 * c2, 3.0 * c3, 6.0 * c3) for t0, c0, c1, c2, c3 in kept],
            dtype=np.float64,
        ).reshape(len(kept), 8)
        self.table = TrajectoryTable(
            starts=np.ascontiguousarray(coef[:, 0]),
            coef=coef,
            hold_s=self._hold_s,
            cycle_s=float(self._cycle_s),
            q_start_rad=self._q_start,
            constant=self._constant,
            standard=np.zeros(len(kept)),
        )
        """The reference as the kernels take it (:func:`reference_at`)."""

    @property
    def move_duration_s(self) -> float:
        """Duration of one move (0 for a constant reference) [s]."""
        return self.move.duration_s

    @property
    def cycle_s(self) -> float:
        """Period of the reference after the initial hold: up, dwell, down, dwell [s]."""
        return self._cycle_s

    def move_start_times_s(self, t_end_s: float) -> list[float]:
        """Start times of the moves that begin before ``t_end_s`` [s]; up and down alternate."""
        if self._constant:
            return []
        half = 0.5 * self._cycle_s
        out: list[float] = []
        k = 0
        while (t := self._hold_s + k * half) < t_end_s:
            out.append(t)
            k += 1
        return out

    def eval_scalar(self, t_s: float) -> tuple[float, float, float, float]:
        """``(q_d [rad], q̇_d [rad/s], q̈_d [rad/s²], q⃛_d [rad/s³])`` at ``t_s`` [s].

        Negative times count as 0 (the kernel :func:`reference_at`).
        """
        q, qd, qdd, qddd = reference_at(self.table, float(t_s))
        return (float(q), float(qd), float(qdd), float(qddd))

    def evaluate(self, t_s: npt.ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Vectorised reference: ``(q_d, q̇_d, q̈_d, q⃛_d)``, each of the shape of ``t_s``."""
        t = np.asarray(t_s, dtype=np.float64)
        out = np.empty((4, t.size))
        reference_many(self.table, np.ascontiguousarray(t).ravel(), out)
        q, qd, qdd, qddd = (out[i].reshape(t.shape) for i in range(4))
        return q, qd, qdd, qddd


def table_from_moves(
    q0_rad: float,
    moves: list[tuple[float, float, float, float, float]],
    hold_s: float = 0.0,
    standard: Sequence[bool] | None = None,
) -> TrajectoryTable:
    """A non-repeating reference from a list of rest-to-rest moves
    (docs/model/trajectory.md, §Reference from a list of moves).

    ``moves[k]`` = (target_rad, v_max_rad_s, a_max_rad_s2, jerk_max_rad_s3, dwell_s): move
    from rest to ``target_rad`` with the S-curve of :func:`plan_move` under these limits, then
    rest ``dwell_s``. The reference rests at ``q0_rad`` for ``hold_s`` first and at the last
    target after the last dwell (the table's cycle is longer than any run). Where
    ``standard[k]`` is true, move k and the rest before it are served in the standard modes
    only (:func:`standard_at`).
    """
    flags = [False] * len(moves) if standard is None else [bool(f) for f in standard]
    if len(flags) != len(moves):
        raise ValueError(f"standard has {len(flags)} flags for {len(moves)} moves")
    segments: list[_Segment] = [(0.0, float(q0_rad), 0.0, 0.0, 0.0)]
    seg_flags = [flags[0] if flags else False]
    t, q = 0.0, float(q0_rad)
    for k, (target, v, a, j, dwell) in enumerate(moves):
        prof = plan_move(abs(target - q), v, a, j)
        if prof.distance_rad > 0.0:
            added = _move_segments(prof, t, q, 1.0 if target >= q else -1.0)
            segments += added
            seg_flags += [flags[k]] * len(added)
            t += prof.duration_s
            q = float(target)
        segments.append((t, q, 0.0, 0.0, 0.0))
        # the rest after move k belongs to the move after it (prepared at rest)
        seg_flags.append(flags[k + 1] if k + 1 < len(flags) else flags[k])
        t += dwell
    keep = [k + 1 == len(segments) or segments[k + 1][0] > s[0] for k, s in enumerate(segments)]
    kept = [s for s, f in zip(segments, keep, strict=True) if f]
    kept_flags = [g for g, f in zip(seg_flags, keep, strict=True) if f]
    coef = np.array(
        [(t0, c0, c1, c2, c3, 2.0 * c2, 3.0 * c3, 6.0 * c3) for t0, c0, c1, c2, c3 in kept],
        dtype=np.float64,
    ).reshape(len(kept), 8)
    return TrajectoryTable(
        starts=np.ascontiguousarray(coef[:, 0]),
        coef=coef,
        hold_s=float(hold_s),
        cycle_s=1.0e9,
        q_start_rad=float(q0_rad),
        constant=False,
        standard=np.array(kept_flags, dtype=np.float64),
    )
