"""Manufacturer flow maps of a cartridge valve: grid, interpolation, inverse and CSV (SPEC §3).

A catalogue gives the flow Q through one valve as a family of curves, flow against command u
at several pressure drops ΔP. :class:`FlowMap` holds that grid in SI units and evaluates the
interpolated map f_m(ΔP, u) and its inverse u = f_m⁻¹(Q, ΔP):

* linear in the command between grid commands (commands clipped to the grid, within 0–100 %);
* between curves, the conductance K = Q/√ΔP is interpolated linearly in ΔP; outside the ΔP
  range the nearest curve's conductance is kept, i.e. that curve is scaled by √(ΔP/ΔP_edge);
* odd in ΔP: f_m(−ΔP, u) = −f_m(ΔP, u) (an open poppet passes reverse flow);
* near ΔP = 0 the square root is replaced by a laminar branch, the odd cubic
  g(ΔP) = ΔP/(4√d)·(5 − (ΔP/d)²) for |ΔP| < d = ``dp_reg_pa``, which matches sign(ΔP)·√|ΔP|
  in value and slope at ±d, so f_m is C¹ in ΔP with a finite slope at 0.

So f_m(ΔP, u) = K(|ΔP|, u)·g(ΔP). Every evaluation exists twice: a numpy version that
broadcasts over arrays, and a scalar version on Python floats for the simulation's inner loop.
Both perform the same floating-point operations in the same order, so they agree exactly.
"""

from __future__ import annotations

import csv
import functools
import itertools
import math
import os
import re
from bisect import bisect_right
from dataclasses import dataclass, field
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from progvalve.errors import FlowMapError
from progvalve.units import (
    M3_S_PER_GPM,
    M3_S_PER_LPM,
    PA_PER_BAR,
    PA_PER_MPA,
    PA_PER_PSI,
)

__all__ = [
    "DEFAULT_FLOWMAP_NAME",
    "FlowMap",
    "default_flowmap_paths",
    "load_default_flowmap",
    "load_flowmap_csv",
    "parse_flowmap_csv",
]

DEFAULT_FLOWMAP_NAME = "generic-poppet-30lpm"
"""Name of the shipped catalogue-style map (synthetic, see its comments)."""

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class FlowMap:
    """A catalogue flow map Q = f_m(ΔP, u) on a full grid, in SI units (SPEC §3).

    Parameters
    ----------
    name:
        Label of the map (catalogue or file name).
    command_pct:
        Grid commands, %, shape (n_u,), strictly ascending within [0, 100], n_u ≥ 3.
    dp_pa:
        Pressure drop of each curve, Pa, shape (n_dp,), strictly ascending and > 0, n_dp ≥ 2.
    q_m3_s:
        Flow, m³/s, shape (n_dp, n_u): row i is the curve at ``dp_pa[i]``, column j the
        command ``command_pct[j]``. Finite, ≥ 0 and non-decreasing along each row.
    comments:
        Comment lines of the source file, without the leading ``#``.
    warnings:
        Non-fatal findings of the parser (e.g. flow non-monotone in ΔP).
    dp_reg_pa:
        Half-width d of the laminar branch around ΔP = 0, Pa, > 0.

    Attributes
    ----------
    cracking_pct:
        Cracking command of each curve, %, shape (n_dp,): the last grid command with Q = 0,
        where the curve leaves zero (0.0 for a curve open at every command, the parser warns).
        ``cracking_command_pct`` (the minimum) is closed at every ΔP, ``cracking_pct_max``
        open at every ΔP ≠ 0 above it.

    The arrays are copied and made read-only. Construction checks the grid and raises
    :class:`FlowMapError` naming the field.
    """

    name: str
    command_pct: FloatArray
    dp_pa: FloatArray
    q_m3_s: FloatArray
    comments: tuple[str, ...] = ()
    warnings: tuple[str, ...] = ()
    dp_reg_pa: float = 0.5e5

    cracking_pct: FloatArray = field(init=False, repr=False)
    # Precomputed tables; the *_l lists serve the scalar path, the arrays the numpy path.
    _c_l: list[float] = field(init=False, repr=False)
    _dc_l: list[float] = field(init=False, repr=False)
    _dp_l: list[float] = field(init=False, repr=False)
    _ddp_l: list[float] = field(init=False, repr=False)
    _k_l: list[list[float]] = field(init=False, repr=False)
    _dk_l: list[list[float]] = field(init=False, repr=False)
    _dc: FloatArray = field(init=False, repr=False)
    _ddp: FloatArray = field(init=False, repr=False)
    _k: FloatArray = field(init=False, repr=False)
    _dk: FloatArray = field(init=False, repr=False)
    _reg_c1: float = field(init=False, repr=False)

    def __post_init__(self) -> None:
        c, dp, q = _checked_grid(self.command_pct, self.dp_pa, self.q_m3_s)
        reg = float(self.dp_reg_pa)
        if not (math.isfinite(reg) and reg > 0.0):
            raise FlowMapError(f"must be > 0, got {self.dp_reg_pa!r}", column="dp_reg_pa")
        # K = Q/√ΔP, the conductance interpolated between curves (SPEC §3)
        k = q / np.sqrt(dp)[:, None]
        dk = np.diff(k, axis=1)
        dc = np.diff(c)
        ddp = np.diff(dp)
        cracking = np.empty(dp.size)
        for i, row in enumerate(q):
            open_ = row > 0.0
            if not open_.any():
                cracking[i] = c[-1]
            elif open_[0]:
                cracking[i] = 0.0
            else:
                cracking[i] = c[int(np.argmax(open_)) - 1]
        values: dict[str, Any] = {
            "command_pct": c,
            "dp_pa": dp,
            "q_m3_s": q,
            "comments": tuple(str(s) for s in self.comments),
            "warnings": tuple(str(s) for s in self.warnings),
            "dp_reg_pa": reg,
            "cracking_pct": cracking,
            "_c_l": c.tolist(),
            "_dc_l": dc.tolist(),
            "_dp_l": dp.tolist(),
            "_ddp_l": ddp.tolist(),
            "_k_l": k.tolist(),
            "_dk_l": dk.tolist(),
            "_dc": dc,
            "_ddp": ddp,
            "_k": k,
            "_dk": dk,
            "_reg_c1": 0.25 / math.sqrt(reg),
        }
        for key, value in values.items():
            if isinstance(value, np.ndarray):
                value.flags.writeable = False
            object.__setattr__(self, key, value)

    def __repr__(self) -> str:
        return (
            f"FlowMap(name={self.name!r}, n_dp={self.dp_pa.size}, n_u={self.command_pct.size}, "
            f"dp={self.dp_pa[0] / PA_PER_BAR:g}..{self.dp_pa[-1] / PA_PER_BAR:g} bar, "
            f"q_max={self.q_m3_s.max() / M3_S_PER_LPM:g} L/min, warnings={len(self.warnings)})"
        )

    # ----------------------------------------------------------------------------- properties

    @property
    def cracking_command_pct(self) -> float:
        """Largest command, %, closed at every ΔP: the minimum of ``cracking_pct``."""
        return float(self.cracking_pct.min())

    @property
    def cracking_pct_max(self) -> float:
        """Command, %, above which every curve is open: the maximum of ``cracking_pct``."""
        return float(self.cracking_pct.max())

    # ----------------------------------------------------------------------------- forward map

    def flow(self, dp_pa: ArrayLike, u_pct: ArrayLike) -> FloatArray:
        """Interpolated flow f_m(ΔP, u), m³/s (SPEC §3), vectorised.

        Parameters
        ----------
        dp_pa:
            Pressure drop, Pa, any shape; negative gives reverse (negative) flow.
        u_pct:
            Command, %, broadcastable with ``dp_pa``; clipped to the grid within [0, 100].

        Returns
        -------
        Flow, m³/s, of the broadcast shape (0-d for scalar inputs). Equal to
        :meth:`flow_scalar` element by element.
        """
        dp, u = np.broadcast_arrays(
            np.asarray(dp_pa, dtype=np.float64), np.asarray(u_pct, dtype=np.float64)
        )
        a = np.abs(dp)
        c = self.command_pct
        n_u = c.size
        uc = np.clip(u, c[0], c[-1])
        j = np.clip(np.searchsorted(c, uc, side="right") - 1, 0, n_u - 2)
        w = (uc - c[j]) / self._dc[j]
        i, v = self._dp_segment(a)
        k, dk = self._k, self._dk
        ka = np.minimum(k[i, j] + w * dk[i, j], k[i, j + 1])
        kb = np.minimum(k[i + 1, j] + w * dk[i + 1, j], k[i + 1, j + 1])
        with np.errstate(invalid="ignore"):  # 0·∞ at infinite ΔP gives NaN, as in flow_scalar
            q = ((1.0 - v) * ka + v * kb) * self._sqrt_reg(a)
        out: FloatArray = np.where(dp < 0.0, -q, q)
        return out

    def flow_scalar(self, dp_pa: float, u_pct: float) -> float:
        """Interpolated flow f_m(ΔP, u), m³/s, for one Python float pair (SPEC §3).

        The fast path of :meth:`flow` (same arithmetic, same result) for the simulation loop.

        Parameters
        ----------
        dp_pa:
            Pressure drop, Pa; negative gives reverse flow.
        u_pct:
            Command, %; clipped to the grid within [0, 100].
        """
        c = self._c_l
        if u_pct <= c[0]:
            j = 0
            w = 0.0
        elif u_pct < c[-1]:
            j = bisect_right(c, u_pct) - 1
            w = (u_pct - c[j]) / self._dc_l[j]
        else:  # at or above the last command, or NaN
            j = len(c) - 2
            w = 1.0 if u_pct >= c[-1] else math.nan
        a = -dp_pa if dp_pa < 0.0 else dp_pa
        dps = self._dp_l
        k_l = self._k_l
        dk_l = self._dk_l
        if a <= dps[0]:
            row = k_l[0]
            k = row[j] + w * dk_l[0][j]
            if k > row[j + 1]:
                k = row[j + 1]
        elif a < dps[-1]:
            i = bisect_right(dps, a) - 1
            v = (a - dps[i]) / self._ddp_l[i]
            row = k_l[i]
            ka = row[j] + w * dk_l[i][j]
            if ka > row[j + 1]:
                ka = row[j + 1]
            row = k_l[i + 1]
            kb = row[j] + w * dk_l[i + 1][j]
            if kb > row[j + 1]:
                kb = row[j + 1]
            k = (1.0 - v) * ka + v * kb
        else:  # at or beyond the last curve, or NaN
            row = k_l[-1]
            k = row[j] + w * dk_l[-1][j]
            if k > row[j + 1]:
                k = row[j + 1]
        d = self.dp_reg_pa
        if a >= d:
            g = math.sqrt(a)
        else:
            r = a / d
            g = a * self._reg_c1 * (5.0 - r * r)
        q = k * g
        return -q if dp_pa < 0.0 else q

    def max_flow(self, dp_pa: ArrayLike) -> FloatArray:
        """Flow at 100 % command, m³/s, at pressure drop ``dp_pa`` (Pa, any shape)."""
        return self.flow(dp_pa, 100.0)

    def max_flow_scalar(self, dp_pa: float) -> float:
        """Flow at 100 % command, m³/s, at pressure drop ``dp_pa`` (Pa), scalar fast path."""
        return self.flow_scalar(dp_pa, 100.0)

    # ----------------------------------------------------------------------------- inverse map

    def command_for_flow(self, q_m3_s: ArrayLike, dp_pa: ArrayLike) -> FloatArray:
        """Inverse map u = f_m⁻¹(Q, ΔP), %, vectorised (SPEC §3).

        The smallest command whose flow reaches ``q_m3_s`` at ``dp_pa``, solved segment by
        segment on the map, which is piecewise linear in u at fixed ΔP; hence
        ``flow(dp, command_for_flow(q, dp)) == q`` to rounding for 0 < |q| < max flow with q
        and ΔP of the same sign.

        Parameters
        ----------
        q_m3_s:
            Wanted flow, m³/s, any shape.
        dp_pa:
            Pressure drop, Pa, broadcastable with ``q_m3_s``.

        Returns
        -------
        Command, %, of the broadcast shape: 0.0 (closed) where the valve cannot pass that flow
        (q = 0, ΔP = 0, or q and ΔP of opposite signs); 100.0 where |q| exceeds the flow at
        100 %; NaN where an input is NaN. Equal to :meth:`command_for_flow_scalar` elementwise.
        """
        q, dp = np.broadcast_arrays(
            np.asarray(q_m3_s, dtype=np.float64), np.asarray(dp_pa, dtype=np.float64)
        )
        a = np.abs(dp)
        g = self._sqrt_reg(a)
        active = (((q > 0.0) & (dp > 0.0)) | ((q < 0.0) & (dp < 0.0))) & (g > 0.0)
        i, v = self._dp_segment(a)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            kt = np.abs(q) / g
            # conductance of the blended curve at every grid command, shape (..., n_u)
            nodes = (1.0 - v)[..., None] * self._k[i] + v[..., None] * self._k[i + 1]
            j = np.sum(nodes < kt[..., None], axis=-1)
            n_u = self.command_pct.size
            jj = np.clip(j, 1, n_u - 1)
            k0 = np.take_along_axis(nodes, (jj - 1)[..., None], axis=-1)[..., 0]
            k1 = np.take_along_axis(nodes, jj[..., None], axis=-1)[..., 0]
            u = self.command_pct[jj - 1] + (kt - k0) / (k1 - k0) * self._dc[jj - 1]
        u = np.where(j >= n_u, 100.0, np.where(j == 0, 0.0, u))
        out: FloatArray = np.where(active, u, 0.0)
        out = np.where(np.isnan(q) | np.isnan(dp), np.nan, out)
        return out

    def command_for_flow_scalar(self, q_m3_s: float, dp_pa: float) -> float:
        """Inverse map u = f_m⁻¹(Q, ΔP), %, for one Python float pair (SPEC §3).

        The fast path of :meth:`command_for_flow` (same arithmetic, same result).

        Parameters
        ----------
        q_m3_s:
            Wanted flow, m³/s.
        dp_pa:
            Pressure drop, Pa.
        """
        if q_m3_s > 0.0 and dp_pa > 0.0:
            qa = q_m3_s
            a = dp_pa
        elif q_m3_s < 0.0 and dp_pa < 0.0:
            qa = -q_m3_s
            a = -dp_pa
        elif q_m3_s == q_m3_s and dp_pa == dp_pa:
            return 0.0
        else:
            return math.nan
        d = self.dp_reg_pa
        if a >= d:
            g = math.sqrt(a)
        else:
            r = a / d
            g = a * self._reg_c1 * (5.0 - r * r)
        if not g > 0.0:
            return 0.0
        kt = qa / g
        dps = self._dp_l
        k_l = self._k_l
        n_u = len(self._c_l)
        if a <= dps[0] or a >= dps[-1]:
            row = k_l[0] if a <= dps[0] else k_l[-1]
            if row[-1] < kt:
                return 100.0
            lo, hi = 0, n_u - 1
            while lo < hi:  # smallest j with row[j] >= kt
                mid = (lo + hi) >> 1
                if row[mid] < kt:
                    lo = mid + 1
                else:
                    hi = mid
            if lo == 0:
                return 0.0
            k0 = row[lo - 1]
            k1 = row[lo]
        else:
            i = bisect_right(dps, a) - 1
            v = (a - dps[i]) / self._ddp_l[i]
            omv = 1.0 - v
            ra = k_l[i]
            rb = k_l[i + 1]
            if omv * ra[-1] + v * rb[-1] < kt:
                return 100.0
            lo, hi = 0, n_u - 1
            while lo < hi:
                mid = (lo + hi) >> 1
                if omv * ra[mid] + v * rb[mid] < kt:
                    lo = mid + 1
                else:
                    hi = mid
            if lo == 0:
                return 0.0
            k0 = omv * ra[lo - 1] + v * rb[lo - 1]
            k1 = omv * ra[lo] + v * rb[lo]
        return self._c_l[lo - 1] + (kt - k0) / (k1 - k0) * self._dc_l[lo - 1]

    # ----------------------------------------------------------------------------- CSV

    def to_csv(self) -> str:
        """The map as CSV text, ``command_pct,dp_bar,q_lpm``, comments first (SPEC §3).

        Numbers carry 15 significant digits, so :func:`parse_flowmap_csv` reads back the same
        grid to rounding.
        """
        lines = [f"# {s}" if s else "#" for s in self.comments]
        lines.append("command_pct,dp_bar,q_lpm")
        for dp, row in zip(self.dp_pa.tolist(), self.q_m3_s.tolist(), strict=True):
            dp_bar = dp / PA_PER_BAR
            for u, q in zip(self._c_l, row, strict=True):
                lines.append(f"{u:.15g},{dp_bar:.15g},{q / M3_S_PER_LPM:.15g}")
        return "\n".join(lines) + "\n"

    # ----------------------------------------------------------------------------- helpers

    def _dp_segment(self, a: FloatArray) -> tuple[NDArray[np.intp], FloatArray]:
        """Curve segment index i and weight v in [0, 1] for |ΔP| = ``a``, clipped to the grid."""
        dps = self.dp_pa
        ac = np.clip(a, dps[0], dps[-1])
        i = np.clip(np.searchsorted(dps, ac, side="right") - 1, 0, dps.size - 2)
        v: FloatArray = (ac - dps[i]) / self._ddp[i]
        return i, v

    def _sqrt_reg(self, a: FloatArray) -> FloatArray:
        """Regularised √|ΔP| for ``a`` = |ΔP| ≥ 0: the laminar cubic below ``dp_reg_pa``."""
        d = self.dp_reg_pa
        a_in = np.minimum(a, d)  # the cubic only matters (and is only evaluated) below d
        r = a_in / d
        g: FloatArray = np.where(a >= d, np.sqrt(a), a_in * self._reg_c1 * (5.0 - r * r))
        return g


def _checked_grid(
    command_pct: ArrayLike, dp_pa: ArrayLike, q_m3_s: ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Copies of the grid arrays as float64, validated (SPEC §3); raises FlowMapError."""
    arrays = []
    for name, value, ndim in (
        ("command_pct", command_pct, 1),
        ("dp_pa", dp_pa, 1),
        ("q_m3_s", q_m3_s, 2),
    ):
        try:
            arr = np.array(value, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise FlowMapError(f"not a numeric array: {exc}", column=name) from None
        if arr.ndim != ndim:
            raise FlowMapError(f"must be {ndim}-D, got shape {arr.shape}", column=name)
        if not np.isfinite(arr).all():
            raise FlowMapError("contains non-finite values", column=name)
        arrays.append(arr)
    c, dp, q = arrays
    if c.size < 3:
        raise FlowMapError(f"need at least 3 commands, got {c.size}", column="command_pct")
    if dp.size < 2:
        raise FlowMapError(f"need at least 2 ΔP curves, got {dp.size}", column="dp_pa")
    if q.shape != (dp.size, c.size):
        raise FlowMapError(
            f"shape must be (n_dp, n_u) = ({dp.size}, {c.size}), got {q.shape}", column="q_m3_s"
        )
    if not (np.all(np.diff(c) > 0.0) and c[0] >= 0.0 and c[-1] <= 100.0):
        raise FlowMapError("must be strictly ascending within [0, 100]", column="command_pct")
    if not (np.all(np.diff(dp) > 0.0) and dp[0] > 0.0):
        raise FlowMapError("must be strictly ascending and > 0", column="dp_pa")
    if (q < 0.0).any():
        raise FlowMapError("flow must be >= 0", column="q_m3_s")
    if (np.diff(q, axis=1) < 0.0).any():
        raise FlowMapError("flow must be non-decreasing in command on every curve", column="q_m3_s")
    return c, dp, q + 0.0  # + 0.0 turns any -0.0 into 0.0


# --------------------------------------------------------------------------------- CSV parsing

_COMMAND_COLUMNS = ("command_pct", "current_ma")
_DP_COLUMNS = {"dp_bar": PA_PER_BAR, "dp_psi": PA_PER_PSI, "dp_mpa": PA_PER_MPA}
_Q_COLUMNS = {"q_lpm": M3_S_PER_LPM, "q_gpm": M3_S_PER_GPM}
_LINE_BREAK = re.compile(r"\r\n|\r|\n")
_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
_DECIMAL_COMMA = re.compile(r"[+-]?(?:\d+,?\d*|,\d+)(?:[eE][+-]?\d+)?")
_DELIMITERS = (",", ";", "\t")
"""Field separators recognised in the header; a decimal comma is read only with ``;``."""
_SEP_DIRECTIVE = re.compile(r"\s*sep=(.)\s*", re.IGNORECASE)
"""Excel's optional first line ``sep=;`` naming the separator."""
_UNIT_HEADER = re.compile(r"(?P<name>[^\[\]()]*?)\s*[\[(]\s*(?P<unit>[^\[\]()]*?)\s*[\])]\s*")
"""A header field with its unit in brackets: ``Q [l/min]``, ``dp (bar)``."""

# Header fields with units in brackets: quantity names (lower case, without spaces, ``_``,
# ``-`` and ``.``; Δ read as d) and, per quantity, the units mapped to the canonical columns.
_QUANTITY_NAMES: dict[str, frozenset[str]] = {
    "command": frozenset(
        {"command", "cmd", "u", "signal", "input", "current", "i", "coilcurrent", "controlsignal"}
    ),
    "pressure drop": frozenset(
        {
            "dp",
            "deltap",
            "p",
            "pressure",
            "pressuredrop",
            "pressuredifference",
            "differentialpressure",
        }
    ),
    "flow": frozenset({"q", "flow", "flowrate", "qv"}),
}
_UNITS: dict[str, dict[str, str]] = {
    "command": {
        "%": "command_pct",
        "pct": "command_pct",
        "percent": "command_pct",
        "ma": "current_ma",
    },
    "pressure drop": {"bar": "dp_bar", "psi": "dp_psi", "psid": "dp_psi", "mpa": "dp_mpa"},
    "flow": {
        "l/min": "q_lpm",
        "lpm": "q_lpm",
        "dm3/min": "q_lpm",
        "dm³/min": "q_lpm",
        "gpm": "q_gpm",
        "gal/min": "q_gpm",
        "usgpm": "q_gpm",
        "usgal/min": "q_gpm",
    },
}
_CANONICAL: dict[str, tuple[str, ...]] = {
    "command": _COMMAND_COLUMNS,
    "pressure drop": tuple(_DP_COLUMNS),
    "flow": tuple(_Q_COLUMNS),
}
_MAX_DP_PA = 1.0e9
"""Largest plausible pressure drop of a catalogue point (10 000 bar); larger is a unit error."""
_MAX_Q_M3_S = 1.0e5 * M3_S_PER_LPM
"""Largest plausible flow of a catalogue point (100 000 L/min)."""


@dataclass(frozen=True)
class _Point:
    u: float  # command in the file's unit (% or mA)
    dp: float  # ΔP in the file's unit
    q: float  # flow in the file's unit
    line: int


@dataclass(frozen=True)
class _Header:
    n_fields: int
    index: tuple[int, int, int]  # command, ΔP, flow field positions
    names: tuple[str, str, str]  # as written in the file
    keys: tuple[str, str, str]  # canonical lower-case names
    delimiter: str = ","

    @property
    def decimal_comma(self) -> bool:
        """Numbers may use a decimal comma (only in ``;``-separated files)."""
        return self.delimiter == ";"


@dataclass(frozen=True)
class _Decoded:
    text: str
    latin1: bool = False  # not UTF-8: read as Latin-1
    bad_byte: tuple[int, int, int] | None = None  # (line, offset, byte) of the first non-UTF-8
    bad_lines: frozenset[int] = frozenset()  # lines with bytes >= 0x80 in a Latin-1 read


def parse_flowmap_csv(
    data: bytes | str,
    *,
    name: str,
    max_current_ma: float | None = None,
    max_bytes: int = 2 * 1024 * 1024,
    max_rows: int = 20000,
) -> FlowMap:
    """Parse and validate a long-format flow-map CSV into SI units (SPEC §3).

    One point per row; a header names the columns: command ``command_pct`` or ``current_ma``,
    pressure drop ``dp_bar``, ``dp_psi`` or ``dp_mpa``, flow ``q_lpm`` or ``q_gpm`` (case and
    surrounding spaces ignored, extra columns ignored). A header may instead give the unit in
    brackets, as spreadsheets do: ``command [%]``, ``I [mA]``, ``dp [bar]``, ``p [psi]``,
    ``Q [l/min]``, ``Q [gpm]``; a known quantity with an unknown unit is refused. Lines
    starting with ``#`` are comments, blank lines are skipped.

    Spreadsheet exports are read as they come: UTF-8 with or without a byte-order mark,
    UTF-16 with one, or, failing UTF-8, Latin-1 (with a warning); CRLF, CR or LF line ends;
    fields separated by ``,``, ``;`` or tabs (detected from the header, or from an Excel
    ``sep=`` first line); decimal commas in ``;``-separated files (``0,56``); trailing empty
    fields.

    Parameters
    ----------
    data:
        File contents (bytes, or already decoded text).
    name:
        Label of the resulting map.
    max_current_ma:
        Full-scale coil current, mA, required when the command column is ``current_ma``.
    max_bytes, max_rows:
        Size limit of the file in bytes and of the number of data rows.

    Returns
    -------
    The validated :class:`FlowMap`; non-fatal findings (flow decreasing with ΔP at some
    command, a curve that never closes or never opens, a Latin-1 file) are in its ``warnings``.

    Raises
    ------
    FlowMapError
        With ``line`` (1-based physical line) and ``column`` (header name) where they apply.
    """
    decoded = _decode(data, max_bytes)
    try:
        fm = _parse_text(decoded.text, name=name, max_current_ma=max_current_ma, max_rows=max_rows)
    except FlowMapError as exc:
        if not decoded.latin1:
            raise
        assert decoded.bad_byte is not None
        bad_line, offset, byte = decoded.bad_byte
        if exc.line is None or exc.line in decoded.bad_lines:
            # the refused line holds non-UTF-8 bytes: the encoding is the likelier culprit
            raise FlowMapError(
                f"not valid UTF-8 (byte 0x{byte:02x} at offset {offset}); read as Latin-1 "
                f"it is refused too: {exc}; save the file as UTF-8",
                line=bad_line,
            ) from None
        raise FlowMapError(
            f"{exc.message} (the file is not valid UTF-8 and was read as Latin-1)",
            line=exc.line,
            column=exc.column,
        ) from None
    if decoded.latin1:
        assert decoded.bad_byte is not None
        bad_line, offset, byte = decoded.bad_byte
        note = (
            f"the file is not valid UTF-8 (byte 0x{byte:02x} on line {bad_line}); it was read "
            "as Latin-1 (ISO 8859-1): check the text of its comments and header"
        )
        fm = FlowMap(
            name=fm.name,
            command_pct=fm.command_pct,
            dp_pa=fm.dp_pa,
            q_m3_s=fm.q_m3_s,
            comments=fm.comments,
            warnings=(note, *fm.warnings),
            dp_reg_pa=fm.dp_reg_pa,
        )
    return fm


def _parse_text(text: str, *, name: str, max_current_ma: float | None, max_rows: int) -> FlowMap:
    comments: list[str] = []
    header: _Header | None = None
    header_line = 0
    delimiter: str | None = None
    points: dict[tuple[float, float], _Point] = {}
    for line_no, line in enumerate(_LINE_BREAK.split(text), start=1):
        stripped = line.strip()
        if not stripped:
            continue
        if stripped.startswith("#"):
            comments.append(stripped[1:].strip())
            continue
        if header is None:
            sep = _SEP_DIRECTIVE.fullmatch(line)
            if sep is not None and delimiter is None:
                delimiter = sep.group(1)
                if delimiter not in _DELIMITERS:
                    raise FlowMapError(
                        f"unsupported separator {delimiter!r} in {stripped!r}; use ',', ';' "
                        "or a tab",
                        line=line_no,
                    )
                continue
            header = _parse_header(line, line_no, max_current_ma, delimiter)
            header_line = line_no
            continue
        if len(points) >= max_rows:
            raise FlowMapError(f"more than {max_rows} data rows", line=line_no)
        point = _parse_row(
            _split_fields(line, line_no, header.delimiter), line_no, header, max_current_ma
        )
        key = (point.dp, point.u)
        if key in points:
            first = points[key]
            same = "the same flow" if first.q == point.q else f"flow {first.q:g}"
            raise FlowMapError(
                f"duplicate point ({header.names[1]} = {point.dp:g}, "
                f"{header.names[0]} = {point.u:g}), first given on line {first.line} with "
                f"{same}; give each point once",
                line=line_no,
                column=header.names[0],
            )
        points[key] = point
    if header is None:
        what = "the file is empty" if not text.strip() else "only comments and blank lines"
        raise FlowMapError(f"empty flow map: no header row ({what})")
    if not points:
        raise FlowMapError("no data rows after the header", line=header_line)
    grid, warnings = _build_grid(points, header)
    u_col, dp_col, q_col = header.keys
    command_pct = np.array(grid[0], dtype=np.float64)
    if u_col == "current_ma":
        assert max_current_ma is not None  # checked with the header
        command_pct = command_pct / max_current_ma * 100.0
    return FlowMap(
        name=name,
        command_pct=command_pct,
        dp_pa=np.array(grid[1], dtype=np.float64) * _DP_COLUMNS[dp_col],
        q_m3_s=np.array(grid[2], dtype=np.float64) * _Q_COLUMNS[q_col],
        comments=tuple(comments),
        warnings=tuple(warnings),
    )


def _decode(data: bytes | str, max_bytes: int) -> _Decoded:
    """Text of the file: UTF-8 (BOM allowed), UTF-16 with a BOM, else Latin-1."""
    if isinstance(data, str):
        size = len(data.encode("utf-8", errors="surrogatepass"))
    else:
        data = bytes(data)
        size = len(data)
    if size > max_bytes:
        raise FlowMapError(f"file is {size} bytes, more than the limit of {max_bytes} bytes")
    if isinstance(data, str):
        return _Decoded(_text_checked(data.removeprefix("\ufeff")))
    if data.startswith((b"\xff\xfe", b"\xfe\xff")):
        try:
            return _Decoded(_text_checked(data.decode("utf-16").removeprefix("\ufeff")))
        except UnicodeDecodeError as exc:
            raise FlowMapError(
                f"starts with a UTF-16 byte-order mark but is not valid UTF-16 ({exc.reason} "
                f"at offset {exc.start}); save the file as UTF-8",
                line=data.count(b"\n", 0, exc.start) + 1,
            ) from None
    try:
        return _Decoded(_text_checked(data.decode("utf-8-sig")))
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        bad_byte = (line, exc.start, data[exc.start])
    text = _text_checked(data.decode("latin-1"))
    bad_lines = frozenset(
        n
        for n, raw in enumerate(_LINE_BREAK.split(text), start=1)
        if any(ord(ch) >= 0x80 for ch in raw)
    )
    return _Decoded(text, latin1=True, bad_byte=bad_byte, bad_lines=bad_lines)


def _text_checked(text: str) -> str:
    nul = text.find("\x00")
    if nul >= 0:
        raise FlowMapError(
            "contains NUL characters: not a text CSV (a UTF-16 file needs its byte-order mark)",
            line=len(_LINE_BREAK.split(text[:nul])),
        )
    return text


def _split_fields(line: str, line_no: int, delimiter: str) -> list[str]:
    if '"' not in line:
        return line.split(delimiter)
    try:
        return next(csv.reader([line], delimiter=delimiter, strict=True))
    except csv.Error as exc:
        raise FlowMapError(f"malformed CSV quoting: {exc}", line=line_no) from None


def _normalise_name(name: str) -> str:
    s = name.strip().lower().replace("δ", "d").replace("∆", "d")
    return re.sub(r"[\s_\-.]+", "", s)


def _column_key(field_text: str, line_no: int) -> str | None:
    """Canonical column of a header field (``q_lpm``, ...), None for an extra column.

    Raises FlowMapError for a known quantity with an unknown unit.
    """
    key = field_text.strip().lower()
    for options in _CANONICAL.values():
        if key in options:
            return key
    m = _UNIT_HEADER.fullmatch(field_text.strip())
    if m is None:
        return None
    name = _normalise_name(m.group("name"))
    unit = re.sub(r"\s+", "", m.group("unit")).lower()
    for what, names in _QUANTITY_NAMES.items():
        canonical = _CANONICAL[what]
        if name in names or name in {_normalise_name(c) for c in canonical}:
            column = _UNITS[what].get(unit)
            if column is None:
                known = ", ".join(sorted({u for u in _UNITS[what]}))
                raise FlowMapError(
                    f"unknown unit {m.group('unit')!r} for a {what} column; known units: {known}",
                    line=line_no,
                    column=field_text.strip(),
                )
            return column
    return None


def _split_header(line: str, line_no: int, delimiter: str | None) -> tuple[list[str], str]:
    """Header fields and the separator (given, or the one that finds the most columns)."""
    if delimiter is not None:
        return _split_fields(line, line_no, delimiter), delimiter
    best: tuple[int, int, int] | None = None
    chosen: tuple[list[str], str] = ([line], ",")
    for rank, sep in enumerate(_DELIMITERS):
        try:
            fields = _split_fields(line, line_no, sep)
        except FlowMapError:
            continue
        found = 0
        for f in fields:
            try:
                found += _column_key(f, line_no) is not None
            except FlowMapError:
                found += 1  # a recognised quantity (its unit is reported below)
        score = (found, len(fields), -rank)
        if best is None or score > best:
            best, chosen = score, (fields, sep)
    if best is None:  # the quoting is malformed under every separator
        _split_fields(line, line_no, ",")
    return chosen


def _parse_header(
    line: str, line_no: int, max_current_ma: float | None, delimiter: str | None = None
) -> _Header:
    fields, sep = _split_header(line, line_no, delimiter)
    while len(fields) > 1 and not fields[-1].strip():  # trailing separators of a spreadsheet
        fields.pop()
    keys = [_column_key(f, line_no) for f in fields]
    _by_unit_only(fields, keys)
    index: list[int] = []
    missing: list[str] = []
    for what, options in _CANONICAL.items():
        found = [n for n, key in enumerate(keys) if key in options]
        if len(found) > 1:
            listed = ", ".join(fields[n].strip() for n in found)
            raise FlowMapError(f"several {what} columns ({listed}); give exactly one", line=line_no)
        if found:
            index.append(found[0])
        else:
            missing.append(f"{what} ({' or '.join(options)})")
    if missing:
        raise FlowMapError(
            f"missing required column(s): {', '.join(missing)}; "
            f"the header has {', '.join(repr(f.strip()) for f in fields)} "
            "(fields separated by commas, semicolons or tabs; units may be given in brackets, "
            "e.g. 'Q [l/min]')",
            line=line_no,
        )
    u_i, dp_i, q_i = index
    names = (fields[u_i].strip(), fields[dp_i].strip(), fields[q_i].strip())
    canon = (str(keys[u_i]), str(keys[dp_i]), str(keys[q_i]))
    if canon[0] == "current_ma" and not (
        max_current_ma is not None and math.isfinite(max_current_ma) and max_current_ma > 0.0
    ):
        raise FlowMapError(
            "commands given as current need the maximum coil current (max_current_ma > 0), "
            f"got {max_current_ma!r}",
            line=line_no,
            column=names[0],
        )
    return _Header(len(fields), (u_i, dp_i, q_i), names, canon, sep)


def _by_unit_only(fields: list[str], keys: list[str | None]) -> None:
    """Fill in a missing quantity from the one unnamed column carrying its unit, in place.

    ``Druck [bar]`` or ``Durchfluss [l/min]`` name no known quantity, but their units do.
    """
    for what, options in _CANONICAL.items():
        if any(key in options for key in keys):
            continue
        candidates = []
        for n, (text, key) in enumerate(zip(fields, keys)):
            m = _UNIT_HEADER.fullmatch(text.strip())
            if key is None and m is not None:
                unit = re.sub(r"\s+", "", m.group("unit")).lower()
                if unit in _UNITS[what]:
                    candidates.append((n, _UNITS[what][unit]))
        if len(candidates) == 1:
            n, column = candidates[0]
            keys[n] = column


def _parse_number(text: str, line_no: int, column: str, decimal_comma: bool = False) -> float:
    s = text.strip()
    if decimal_comma and "," in s and _DECIMAL_COMMA.fullmatch(s) is not None:
        s = s.replace(",", ".")
    if _NUMBER.fullmatch(s) is None:
        try:
            value = float(s)
        except ValueError:
            value = 0.0  # not a number at all; reported below
        else:
            if not math.isfinite(value):
                raise FlowMapError(f"non-finite number {s!r}", line=line_no, column=column)
        hint = ""
        if "," in s and not decimal_comma:
            hint = " (a decimal comma is read only in ';'-separated files)"
        elif "," in s and "." in s:
            hint = " (thousands separators are not supported)"
        raise FlowMapError(f"not a number: {s!r}{hint}", line=line_no, column=column)
    value = float(s)
    if not math.isfinite(value):
        raise FlowMapError(f"non-finite number {s!r}", line=line_no, column=column)
    return value + 0.0


def _parse_row(
    fields: list[str], line_no: int, header: _Header, max_current_ma: float | None
) -> _Point:
    if len(fields) > header.n_fields and not any(f.strip() for f in fields[header.n_fields :]):
        fields = fields[: header.n_fields]  # trailing empty fields of a spreadsheet export
    if len(fields) != header.n_fields:
        hint = ""
        if len(fields) > header.n_fields and header.delimiter == ",":
            hint = " (decimal commas need ';' as the separator)"
        raise FlowMapError(
            f"expected {header.n_fields} fields as in the header, got {len(fields)}{hint}",
            line=line_no,
        )
    u_name, dp_name, q_name = header.names
    comma = header.decimal_comma
    u = _parse_number(fields[header.index[0]], line_no, u_name, comma)
    dp = _parse_number(fields[header.index[1]], line_no, dp_name, comma)
    q = _parse_number(fields[header.index[2]], line_no, q_name, comma)
    u_max = 100.0 if header.keys[0] == "command_pct" else float(max_current_ma or 0.0)
    if not 0.0 <= u <= u_max:
        raise FlowMapError(f"command {u:g} is outside [0, {u_max:g}]", line=line_no, column=u_name)
    if not dp > 0.0:
        raise FlowMapError(f"pressure drop must be > 0, got {dp:g}", line=line_no, column=dp_name)
    dp_limit = _MAX_DP_PA / _DP_COLUMNS[header.keys[1]]
    if dp > dp_limit:
        raise FlowMapError(
            f"pressure drop {dp:g} is beyond the plausible maximum of {dp_limit:g} "
            f"(10000 bar); check the unit",
            line=line_no,
            column=dp_name,
        )
    if q < 0.0:
        raise FlowMapError(f"flow must be >= 0, got {q:g}", line=line_no, column=q_name)
    q_limit = _MAX_Q_M3_S / _Q_COLUMNS[header.keys[2]]
    if q > q_limit:
        raise FlowMapError(
            f"flow {q:g} is beyond the plausible maximum of {q_limit:g} (100000 L/min); "
            "check the unit",
            line=line_no,
            column=q_name,
        )
    return _Point(u, dp, q, line_no)


def _build_grid(
    points: dict[tuple[float, float], _Point], header: _Header
) -> tuple[tuple[list[float], list[float], list[list[float]]], list[str]]:
    """Arrange points on the (ΔP, command) grid and check it; returns grid and warnings."""
    u_name, dp_name, q_name = header.names
    curves: dict[float, dict[float, _Point]] = {}
    for (dp, u), point in points.items():
        curves.setdefault(dp, {})[u] = point
    dps = sorted(curves)
    commands = sorted({u for _, u in points})
    for dp in dps:
        curve = curves[dp]
        if len(curve) != len(commands):
            u_missing = next(u for u in commands if u not in curve)
            other = next(points[(d, u_missing)] for d in dps if (d, u_missing) in points)
            raise FlowMapError(
                f"not a full grid: the curve at {dp_name} = {dp:g} has no point at "
                f"{u_name} = {u_missing:g} (the curve at {dp_name} = {other.dp:g} has it, "
                f"line {other.line}); every curve needs the same commands",
                line=min(p.line for p in curve.values()),
                column=u_name,
            )
    if len(dps) < 2:
        raise FlowMapError(
            f"only {len(dps)} pressure-drop curve ({dp_name} = {dps[0]:g}); need at least 2",
            column=dp_name,
        )
    if len(commands) < 3:
        raise FlowMapError(
            f"only {len(commands)} commands per curve; need at least 3", column=u_name
        )
    rows = [[curves[dp][u] for u in commands] for dp in dps]
    warnings: list[str] = []
    for dp, row in zip(dps, rows, strict=True):
        for prev, point in itertools.pairwise(row):
            if point.q < prev.q:
                raise FlowMapError(
                    f"flow decreases with command on the curve at {dp_name} = {dp:g}: "
                    f"{q_name} = {point.q:g} at {u_name} = {point.u:g} is below "
                    f"{prev.q:g} at {u_name} = {prev.u:g} (line {prev.line})",
                    line=point.line,
                    column=q_name,
                )
        if row[0].q > 0.0:
            warnings.append(
                f"the curve at {dp_name} = {dp:g} is open at its lowest command "
                f"({q_name} = {row[0].q:g} at {u_name} = {row[0].u:g}, line {row[0].line}): "
                "the valve never closes"
            )
        elif row[-1].q == 0.0:
            warnings.append(
                f"the curve at {dp_name} = {dp:g} has zero flow at every command: "
                "the valve never opens"
            )
    for j, u in enumerate(commands):
        drops = [(a[j], b[j]) for a, b in itertools.pairwise(rows) if b[j].q < a[j].q]
        if drops:
            text = "; ".join(
                f"{a.q:g} at {dp_name} = {a.dp:g} (line {a.line}) to {b.q:g} at "
                f"{dp_name} = {b.dp:g} (line {b.line})"
                for a, b in drops
            )
            warnings.append(
                f"flow is not monotone in pressure drop at {u_name} = {u:g}: {q_name} falls "
                f"from {text}"
            )
    grid = (commands, dps, [[p.q for p in row] for row in rows])
    return grid, warnings


# --------------------------------------------------------------------------------- shipped maps


def default_flowmap_paths() -> list[Traversable]:
    """The flow-map CSVs shipped as package data (``progvalve/data/*.csv``), sorted by name."""
    root = resources.files("progvalve") / "data"
    return sorted(
        (p for p in root.iterdir() if p.is_file() and p.name.endswith(".csv")),
        key=lambda p: p.name,
    )


def load_flowmap_csv(
    path: str | os.PathLike[str] | Traversable,
    *,
    name: str | None = None,
    max_current_ma: float | None = None,
) -> FlowMap:
    """Read and parse a flow-map CSV file (SPEC §3); ``name`` defaults to the file's stem."""
    if isinstance(path, str | os.PathLike):
        path = Path(path)
    data = path.read_bytes()
    stem = path.name.rsplit(".", 1)[0] if "." in path.name else path.name
    return parse_flowmap_csv(data, name=name or stem, max_current_ma=max_current_ma)


@functools.cache
def load_default_flowmap() -> FlowMap:
    """The shipped catalogue-style map ``generic-poppet-30lpm`` (synthetic; SPEC §3).

    Rated 30 L/min at 14 bar and 100 %, cracking at 30 %, 7 curves × 21 commands. Loaded once
    from package data and shared (the map is immutable).
    """
    path = resources.files("progvalve") / "data" / f"{DEFAULT_FLOWMAP_NAME}.csv"
    return load_flowmap_csv(path, name=DEFAULT_FLOWMAP_NAME)
