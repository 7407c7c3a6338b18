"""Series of one run as the scene plays them: a finished run's stored series or live rows.

A :class:`Timeline` holds the columns the scene needs
(names of docs/model/simulation.md, §Simulation), sorted by ``t_s``. A
finished run is loaded once, thinned to at most :data:`MAX_REPLAY_HZ`; a running run grows row
by row from the job runner's live values. :class:`Playback` is the clock that replays it (time,
play/pause, speed). Both are plain Python with no viser import, guarded by the scene's lock.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

SCENE_FIELDS = (
    "t_s",
    "q_rad",
    "qd_rad",
    "e_rad",
    "p1_pa",
    "p2_pa",
    "u1_pct",
    "u2_pct",
    "u3_pct",
    "u4_pct",
    "u5_pct",
    "mode",
    "theta1_hat",
    "theta2_hat",
    "theta3_hat",
    "theta4_hat",
    "thetaq_hat",
    "z1",
)
"""Series the scene reads (the stored series hold more)."""
MAX_REPLAY_HZ = 200.0
"""A stored run is thinned to this sample rate for replay."""
STEP_FIELDS = frozenset({"mode"})
"""Fields sampled as a step (previous value) instead of interpolated."""


class Timeline:
    """Columns of one run, growing for a live run (``t_s`` increasing)."""

    def __init__(self, columns: Mapping[str, np.ndarray] | None = None) -> None:
        self._cols: dict[str, list[float]] = {name: [] for name in SCENE_FIELDS}
        self._arrays: dict[str, np.ndarray] | None = None
        if columns is not None:
            n = len(columns.get("t_s", ()))
            for name in SCENE_FIELDS:
                values = columns.get(name)
                self._cols[name] = (
                    [float(v) for v in values] if values is not None else [math.nan] * n
                )

    @classmethod
    def from_series(cls, series: Mapping[str, np.ndarray]) -> Timeline:
        """A stored run, thinned to at most :data:`MAX_REPLAY_HZ`."""
        t = np.asarray(series.get("t_s", np.zeros(0)), dtype=float)
        every = 1
        if len(t) > 1:
            dt = float(t[1] - t[0])
            if dt > 0.0:
                every = max(1, math.floor(1.0 / (dt * MAX_REPLAY_HZ)))
        idx = np.arange(0, len(t), every)
        if len(t) and idx[-1] != len(t) - 1:
            idx = np.append(idx, len(t) - 1)
        return cls({k: np.asarray(v, dtype=float)[idx] for k, v in series.items()})

    def __len__(self) -> int:
        return len(self._cols["t_s"])

    @property
    def start_s(self) -> float:
        """Time of the first sample (0 for a run; a measured log may start later)."""
        t = self._cols["t_s"]
        return t[0] if t else 0.0

    @property
    def duration_s(self) -> float:
        """Time of the last sample (the end of the replay)."""
        t = self._cols["t_s"]
        return t[-1] if t else 0.0

    def append(self, row: Mapping[str, float]) -> bool:
        """Add one live row; False if it is not later than the last one."""
        t = row.get("t_s")
        if t is None or not math.isfinite(t):
            return False
        ts = self._cols["t_s"]
        if ts and t <= ts[-1]:
            return False
        for name in SCENE_FIELDS:
            v = row.get(name)
            self._cols[name].append(float(v) if v is not None else math.nan)
        self._arrays = None
        return True

    def arrays(self) -> dict[str, np.ndarray]:
        """The columns as numpy arrays (cached until the next append)."""
        if self._arrays is None:
            self._arrays = {k: np.asarray(v, dtype=float) for k, v in self._cols.items()}
        return self._arrays

    def sample(self, t_s: float) -> dict[str, float]:
        """Values at time ``t_s``: linear between samples, ``mode`` as a step; {} if empty."""
        a = self.arrays()
        t = a["t_s"]
        if len(t) == 0:
            return {}
        tc = min(max(t_s, float(t[0])), float(t[-1]))
        i = int(np.searchsorted(t, tc, side="right")) - 1
        i = min(max(i, 0), len(t) - 1)
        out: dict[str, float] = {}
        for name, col in a.items():
            if name in STEP_FIELDS or i == len(t) - 1:
                out[name] = float(col[i])
            else:
                t0, t1 = float(t[i]), float(t[i + 1])
                f = 0.0 if t1 <= t0 else (tc - t0) / (t1 - t0)
                out[name] = float(col[i] + f * (col[i + 1] - col[i]))
        out["t_s"] = tc
        return out

    def thinned(self, max_points: int) -> dict[str, np.ndarray]:
        """At most ``max_points`` evenly spaced samples (the last one included), for plots."""
        a = self.arrays()
        n = len(a["t_s"])
        if n <= max_points:
            return a
        idx = np.linspace(0, n - 1, max_points).round().astype(int)
        return {k: v[idx] for k, v in a.items()}


SPEEDS = (0.1, 0.25, 0.5, 1.0, 2.0, 4.0)
"""Replay speeds offered (multiples of real time)."""


@dataclass
class Playback:
    """Replay clock: the shown time, whether it advances, and how fast.

    It runs from ``start_s`` (the first sample) to ``duration_s`` (the last one).
    """

    t_s: float = 0.0
    playing: bool = False
    speed: float = 1.0
    loop: bool = False
    duration_s: float = 0.0
    start_s: float = 0.0
    _last_wall: float | None = field(default=None, repr=False)

    def tick(self, now_wall_s: float) -> bool:
        """Advance by the wall time since the last tick; True if the shown time changed."""
        last, self._last_wall = self._last_wall, now_wall_s
        if not self.playing or last is None:
            return False
        t = self.t_s + (now_wall_s - last) * self.speed
        if t >= self.duration_s:
            span = self.duration_s - self.start_s
            if self.loop and span > 0.0:
                t = self.start_s + (t - self.start_s) % span
            else:
                t = self.duration_s
                self.playing = False
        changed = t != self.t_s
        self.t_s = t
        return changed

    def seek(self, t_s: float) -> None:
        self.t_s = min(max(t_s, self.start_s), self.duration_s)
