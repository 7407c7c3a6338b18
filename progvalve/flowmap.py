"""Manufacturer flow maps of a cartridge valve: grid, f_m and its inverse (docs/model/flowmaps.md).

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

So f_m(ΔP, u) = K(|ΔP|, u)·g(ΔP). Each step is one kernel (:mod:`progvalve.jit`) on a
:class:`MapBank`, the tables of one or several maps (one row per valve); the plant, the
controllers and the methods of :class:`FlowMap` all call these kernels. The CSV dialects are
read by :mod:`progvalve.flowmap_csv`.
"""

from __future__ import annotations

import functools
import hashlib
import math
import os
from dataclasses import dataclass, field
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from progvalve.errors import FlowMapError
from progvalve.flowmap_csv import read_flowmap_csv
from progvalve.jit import inlined_kernel, kernel
from progvalve.units import M3_S_PER_LPM, PA_PER_BAR

__all__ = [
    "DEFAULT_FLOWMAP_NAME",
    "FlowMap",
    "MapBank",
    "command_for_flow",
    "default_flowmap_paths",
    "default_flowmap_sha256",
    "flow",
    "full_open_dp",
    "load_default_flowmap",
    "load_flowmap_csv",
    "map_bank",
    "parse_flowmap_csv",
]

DEFAULT_FLOWMAP_NAME = "generic-poppet-30lpm"
"""Name of the shipped catalogue-style map (synthetic, see its comments)."""

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
DP_SEARCH_MAX_PA = 4.0e7
"""Upper end of the full-open pressure-drop search (400 bar)."""


class MapBank(NamedTuple):
    """The tables of n flow maps, row v for valve v, padded with 0 to the largest grid.

    Per valve v: the grid sizes; grid commands ``c`` (%) and their steps ``dc``; curve pressure
    drops ``dp`` (Pa) and their steps ``ddp``; ``k[v, i, j]`` the conductance K = Q/√ΔP of
    curve i at grid command j and ``dk`` its step to the next command; the laminar half-width
    ``reg_d`` (Pa) and ``reg_c1`` = 1/(4√d). Array shapes are not part of the compiled type, so
    maps of any grid run on the same compiled code.
    """

    n_u: IntArray
    n_dp: IntArray
    c: FloatArray
    dc: FloatArray
    dp: FloatArray
    ddp: FloatArray
    k: FloatArray
    dk: FloatArray
    reg_d: FloatArray
    reg_c1: FloatArray


# -- kernels: f_m and its inverse ----------------------------------------------------------


@inlined_kernel
def bisect_right(a: FloatArray, v: int, n: int, x: float) -> int:
    """Insertion index of ``x`` after equal entries of the ascending ``a[v, :n]``."""
    lo = 0
    hi = n
    while lo < hi:
        mid = (lo + hi) // 2
        if x < a[v, mid]:
            hi = mid
        else:
            lo = mid + 1
    return lo


@inlined_kernel
def lerp(a: float, b: float, t: float) -> float:
    """(1 − t)·a + t·b: the linear interpolation used between commands and between curves."""
    return (1.0 - t) * a + t * b


@inlined_kernel
def command_segment(m: MapBank, v: int, u_pct: float) -> tuple[int, float]:
    """Command segment j and weight w in [0, 1] of u on valve v's grid (clipped; NaN kept)."""
    n_u = m.n_u[v]
    if u_pct <= m.c[v, 0]:
        return 0, 0.0
    if u_pct < m.c[v, n_u - 1]:
        j = bisect_right(m.c, v, n_u, u_pct) - 1
        return j, (u_pct - m.c[v, j]) / m.dc[v, j]
    # at or above the last command, or NaN
    return n_u - 2, 1.0 if u_pct >= m.c[v, n_u - 1] else math.nan


@inlined_kernel
def command_segment_near(m: MapBank, v: int, u_pct: float, j0: int) -> tuple[int, float]:
    """:func:`command_segment`, trying segment ``j0`` first (where the last lookup found it).

    The segment with c[j] ≤ u < c[j + 1] is unique, so the result is the same; ``j0`` outside
    0 … n_u − 2 (e.g. −1, none yet) is not tried. For an opening that moves within a sample,
    whose lookups mostly stay in one segment.
    """
    if 0 <= j0 < m.n_u[v] - 1 and m.c[v, j0] <= u_pct < m.c[v, j0 + 1]:
        return j0, (u_pct - m.c[v, j0]) / m.dc[v, j0]
    return command_segment(m, v, u_pct)


@inlined_kernel
def dp_segment(m: MapBank, v: int, a: float) -> tuple[int, float]:
    """Curve segment i and weight t in [0, 1] of |ΔP| = a (clipped to the curves; NaN → last)."""
    n_dp = m.n_dp[v]
    if a <= m.dp[v, 0]:
        return 0, 0.0
    if a < m.dp[v, n_dp - 1]:
        i = bisect_right(m.dp, v, n_dp, a) - 1
        return i, (a - m.dp[v, i]) / m.ddp[v, i]
    return n_dp - 2, 1.0


@inlined_kernel
def curve_conductance(m: MapBank, v: int, i: int, j: int, w: float) -> float:
    """K of curve i at command weight (j, w), linear in u, capped at the next grid node."""
    kk = m.k[v, i, j] + w * m.dk[v, i, j]
    nxt = m.k[v, i, j + 1]
    out: float = nxt if kk > nxt else kk
    return out


@inlined_kernel
def sqrt_reg(m: MapBank, v: int, a: float) -> float:
    """g(a) for a = |ΔP| ≥ 0: √a above the laminar half-width d, the odd cubic below it."""
    d = m.reg_d[v]
    if a >= d:
        return math.sqrt(a)
    r = a / d
    g: float = a * m.reg_c1[v] * (5.0 - r * r)
    return g


@inlined_kernel
def dp_segment_near(m: MapBank, v: int, a: float, i0: int) -> tuple[int, float]:
    """:func:`dp_segment`, trying segment ``i0`` first (where the last lookup found it).

    The segment with dp[i] ≤ a < dp[i + 1] is unique, so the result is the same; within a
    sample the pressure drops barely move, so the search is mostly skipped.
    """
    if m.dp[v, i0] <= a < m.dp[v, i0 + 1]:
        return i0, (a - m.dp[v, i0]) / m.ddp[v, i0]
    return dp_segment(m, v, a)


@inlined_kernel
def flow_between(m: MapBank, v: int, ka: float, kb: float, t: float, dp_pa: float) -> float:
    """f_m(ΔP, u) = K(|ΔP|, u)·g(ΔP) from the conductances ka, kb of the two curves around
    |ΔP| at the command and the weight t between them (:func:`dp_segment`)."""
    a = -dp_pa if dp_pa < 0.0 else dp_pa
    q = lerp(ka, kb, t) * sqrt_reg(m, v, a)
    out: float = -q if dp_pa < 0.0 else q
    return out


@inlined_kernel
def flow_at(m: MapBank, v: int, j: int, w: float, dp_pa: float) -> float:
    """f_m(ΔP, u) with the command given as its segment (j, w) (:func:`command_segment`)."""
    i, t = dp_segment(m, v, -dp_pa if dp_pa < 0.0 else dp_pa)
    ka = curve_conductance(m, v, i, j, w)
    kb = curve_conductance(m, v, i + 1, j, w)
    return flow_between(m, v, ka, kb, t, dp_pa)


@kernel
def flow(m: MapBank, v: int, dp_pa: float, u_pct: float) -> float:
    """Interpolated flow f_m(ΔP, u) of valve v, m³/s; negative ΔP gives reverse flow."""
    j, w = command_segment(m, v, u_pct)
    return flow_at(m, v, j, w, dp_pa)


@kernel
def flow_and_slope(m: MapBank, v: int, dp_pa: float, u_pct: float) -> tuple[float, float]:
    """f_m(ΔP, u) of valve v and its slope ∂f_m/∂u in m³/s per % (docs/model/flowmaps.md).

    The map is linear in u between grid commands, so the slope is that of the segment u lies
    in (the upper one at a grid command, 0 above the last); below the cracking point both are
    0.
    """
    j, w = command_segment(m, v, u_pct)
    a = -dp_pa if dp_pa < 0.0 else dp_pa
    i, t = dp_segment(m, v, a)
    ka = curve_conductance(m, v, i, j, w)
    kb = curve_conductance(m, v, i + 1, j, w)
    f = flow_between(m, v, ka, kb, t, dp_pa)
    if u_pct >= m.c[v, m.n_u[v] - 1] or u_pct < m.c[v, 0]:
        return f, 0.0
    slope_k = lerp(m.dk[v, i, j], m.dk[v, i + 1, j], t) / m.dc[v, j]
    slope: float = flow_between(m, v, slope_k, slope_k, 0.0, dp_pa)
    return f, slope


@kernel
def command_for_flow(m: MapBank, v: int, q_m3_s: float, dp_pa: float) -> float:
    """Inverse map u = f_m⁻¹(Q, ΔP) of valve v, %.

    The smallest command whose flow reaches Q at ΔP, solved on the blended curve (piecewise
    linear in u at fixed ΔP). 0.0 where the valve cannot pass that flow (Q = 0, ΔP = 0, or
    Q and ΔP of opposite signs); 100.0 above the flow at 100 %; NaN for a NaN input.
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
    g = sqrt_reg(m, v, a)
    if not g > 0.0:
        return 0.0
    kt = qa / g
    i, t = dp_segment(m, v, a)
    n_u = m.n_u[v]
    if lerp(m.k[v, i, n_u - 1], m.k[v, i + 1, n_u - 1], t) < kt:
        return 100.0
    lo = 0
    hi = n_u - 1
    while lo < hi:  # smallest grid command whose blended conductance reaches kt
        mid = (lo + hi) >> 1
        if lerp(m.k[v, i, mid], m.k[v, i + 1, mid], t) < kt:
            lo = mid + 1
        else:
            hi = mid
    if lo == 0:
        return 0.0
    k0 = lerp(m.k[v, i, lo - 1], m.k[v, i + 1, lo - 1], t)
    k1 = lerp(m.k[v, i, lo], m.k[v, i + 1, lo], t)
    u: float = m.c[v, lo - 1] + (kt - k0) / (k1 - k0) * m.dc[v, lo - 1]
    return u


@inlined_kernel
def full_open_flow_slope(m: MapBank, v: int, a: float) -> tuple[float, float]:
    """f_m(ΔP, 100 %) and ∂f_m/∂ΔP at ΔP = a ≥ 0 (the Newton step of :func:`full_open_dp`).

    The flow is :func:`flow_between` on the curves at 100 % (equal to ``flow(m, v, a, 100)``).
    """
    n_u = m.n_u[v]
    i, t = dp_segment(m, v, a)
    ka = curve_conductance(m, v, i, n_u - 2, 1.0)
    kb = curve_conductance(m, v, i + 1, n_u - 2, 1.0)
    f = flow_between(m, v, ka, kb, t, a)
    inside = m.dp[v, 0] < a < m.dp[v, m.n_dp[v] - 1]
    dk = (kb - ka) / m.ddp[v, i] if inside else 0.0
    d = m.reg_d[v]
    if a >= d:
        g = math.sqrt(a)
        dg = 0.5 / g
    else:
        r = a / d
        g = a * m.reg_c1[v] * (5.0 - r * r)
        dg = m.reg_c1[v] * (5.0 - 3.0 * r * r)
    return f, dk * g + lerp(ka, kb, t) * dg


@inlined_kernel
def full_open_dp(m: MapBank, v: int, q_m3_s: float, guess_pa: float = 0.0) -> float:
    """Pressure drop at which valve v fully open passes ``q_m3_s`` (Pa; inf if never, ≤ 40 MPa).

    The root of f_m(ΔP, 100 %) = Q by Newton's method safeguarded by a bracket: a step that
    leaves the bracket [f < Q, f ≥ Q] is replaced by bisection, so it converges on any map,
    monotone or not, and to rounding in a few evaluations on a monotone one. ``guess_pa`` > 0
    starts it there (e.g. the previous sample's root), else from the first curve's K.
    """
    if q_m3_s <= 0.0:
        return 0.0
    hi = DP_SEARCH_MAX_PA
    if not flow(m, v, hi, 100.0) >= q_m3_s:
        return math.inf if q_m3_s == q_m3_s else math.nan
    lo = 0.0
    k0 = curve_conductance(m, v, 0, m.n_u[v] - 2, 1.0)
    a = guess_pa
    if not lo < a < hi:
        a = (q_m3_s / k0) * (q_m3_s / k0) if k0 > 0.0 else 0.5 * hi
    if not lo < a < hi:
        a = 0.5 * (lo + hi)
    for _ in range(200):
        f, slope = full_open_flow_slope(m, v, a)
        if f >= q_m3_s:
            hi = a
        else:
            lo = a
        a_new = a - (f - q_m3_s) / slope if slope > 0.0 else -1.0
        if not lo < a_new < hi:
            a_new = 0.5 * (lo + hi)
        if abs(a_new - a) <= 1.0e-13 * a or hi - lo <= 1.0e-13 * hi:
            return a_new
        a = a_new
    return hi


@kernel
def flow_many(m: MapBank, v: int, dp_pa: FloatArray, u_pct: FloatArray, out: FloatArray) -> None:
    """``out[n] = f_m(dp_pa[n], u_pct[n])`` of valve v (flat arrays)."""
    for n in range(out.shape[0]):
        out[n] = flow(m, v, dp_pa[n], u_pct[n])


@kernel
def command_for_flow_many(
    m: MapBank, v: int, q_m3_s: FloatArray, dp_pa: FloatArray, out: FloatArray
) -> None:
    """``out[n] = f_m⁻¹(q_m3_s[n], dp_pa[n])`` of valve v (flat arrays)."""
    for n in range(out.shape[0]):
        out[n] = command_for_flow(m, v, q_m3_s[n], dp_pa[n])


# -- tables ---------------------------------------------------------------------------------


def _bank(maps: tuple[FlowMap, ...]) -> MapBank:
    nv = len(maps)
    nu = max(fm.command_pct.size for fm in maps)
    nd = max(fm.dp_pa.size for fm in maps)
    t = MapBank(
        n_u=np.zeros(nv, dtype=np.int64),
        n_dp=np.zeros(nv, dtype=np.int64),
        c=np.zeros((nv, nu)),
        dc=np.zeros((nv, nu)),
        dp=np.zeros((nv, nd)),
        ddp=np.zeros((nv, nd)),
        k=np.zeros((nv, nd, nu)),
        dk=np.zeros((nv, nd, nu)),
        reg_d=np.zeros(nv),
        reg_c1=np.zeros(nv),
    )
    for v, fm in enumerate(maps):
        n_u, n_dp = fm.command_pct.size, fm.dp_pa.size
        t.n_u[v] = n_u
        t.n_dp[v] = n_dp
        t.c[v, :n_u] = fm.command_pct
        t.dc[v, : n_u - 1] = np.diff(fm.command_pct)
        t.dp[v, :n_dp] = fm.dp_pa
        t.ddp[v, : n_dp - 1] = np.diff(fm.dp_pa)
        kv = fm.q_m3_s / np.sqrt(fm.dp_pa)[:, None]  # K = Q/√ΔP
        t.k[v, :n_dp, :n_u] = kv
        t.dk[v, :n_dp, : n_u - 1] = np.diff(kv, axis=1)
        t.reg_d[v] = fm.dp_reg_pa
        t.reg_c1[v] = 0.25 / math.sqrt(fm.dp_reg_pa)
    return t


@functools.lru_cache(maxsize=64)
def map_bank(maps: tuple[FlowMap, ...]) -> MapBank:
    """The tables of ``maps`` (row v = ``maps[v]``), built once per tuple of map objects."""
    return _bank(maps)


# -- the map object ------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class FlowMap:
    """A catalogue flow map Q = f_m(ΔP, u) on a full grid, in SI units (docs/model/flowmaps.md).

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
    bank:
        The map's tables as a one-row :class:`MapBank` for the kernels.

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
    bank: MapBank = field(init=False, repr=False)

    def __post_init__(self) -> None:
        c, dp, q = _checked_grid(self.command_pct, self.dp_pa, self.q_m3_s)
        reg = float(self.dp_reg_pa)
        if not (math.isfinite(reg) and reg > 0.0):
            raise FlowMapError(f"must be > 0, got {self.dp_reg_pa!r}", column="dp_reg_pa")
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
        }
        for key, value in values.items():
            if isinstance(value, np.ndarray):
                value.flags.writeable = False
            object.__setattr__(self, key, value)
        object.__setattr__(self, "bank", _bank((self,)))

    def __repr__(self) -> str:
        return (
            f"FlowMap(name={self.name!r}, n_dp={self.dp_pa.size}, n_u={self.command_pct.size}, "
            f"dp={self.dp_pa[0] / PA_PER_BAR:g}..{self.dp_pa[-1] / PA_PER_BAR:g} bar, "
            f"q_max={self.q_m3_s.max() / M3_S_PER_LPM:g} L/min, warnings={len(self.warnings)})"
        )

    @property
    def cracking_command_pct(self) -> float:
        """Largest command, %, closed at every ΔP: the minimum of ``cracking_pct``."""
        return float(self.cracking_pct.min())

    @property
    def cracking_pct_max(self) -> float:
        """Command, %, above which every curve is open: the maximum of ``cracking_pct``."""
        return float(self.cracking_pct.max())

    def flow(self, dp_pa: ArrayLike, u_pct: ArrayLike) -> FloatArray:
        """Interpolated flow f_m(ΔP, u), m³/s, of the broadcast shape (0-d for scalars).

        ``dp_pa`` in Pa (negative gives reverse flow), ``u_pct`` in % (clipped to the grid).
        """
        dp, u = np.broadcast_arrays(
            np.asarray(dp_pa, dtype=np.float64), np.asarray(u_pct, dtype=np.float64)
        )
        out = np.empty(dp.shape)
        flow_many(
            self.bank,
            0,
            np.ascontiguousarray(dp).ravel(),
            np.ascontiguousarray(u).ravel(),
            out.reshape(-1),
        )
        return out

    def flow_scalar(self, dp_pa: float, u_pct: float) -> float:
        """f_m(ΔP, u), m³/s, for one pair (the kernel :func:`flow`)."""
        return float(flow(self.bank, 0, float(dp_pa), float(u_pct)))

    def max_flow(self, dp_pa: ArrayLike) -> FloatArray:
        """Flow at 100 % command, m³/s, at pressure drop ``dp_pa`` (Pa, any shape)."""
        return self.flow(dp_pa, 100.0)

    def max_flow_scalar(self, dp_pa: float) -> float:
        """Flow at 100 % command, m³/s, at pressure drop ``dp_pa`` (Pa)."""
        return self.flow_scalar(dp_pa, 100.0)

    def command_for_flow(self, q_m3_s: ArrayLike, dp_pa: ArrayLike) -> FloatArray:
        """Inverse map u = f_m⁻¹(Q, ΔP), %, of the broadcast shape (:func:`command_for_flow`).

        ``flow(dp, command_for_flow(q, dp)) == q`` to rounding for 0 < |q| < max flow with q
        and ΔP of the same sign; 0.0 where the valve cannot pass the flow, 100.0 above the
        flow at 100 %, NaN where an input is NaN.
        """
        q, dp = np.broadcast_arrays(
            np.asarray(q_m3_s, dtype=np.float64), np.asarray(dp_pa, dtype=np.float64)
        )
        out = np.empty(q.shape)
        command_for_flow_many(
            self.bank,
            0,
            np.ascontiguousarray(q).ravel(),
            np.ascontiguousarray(dp).ravel(),
            out.reshape(-1),
        )
        return out

    def command_for_flow_scalar(self, q_m3_s: float, dp_pa: float) -> float:
        """Inverse map u = f_m⁻¹(Q, ΔP), %, for one pair (the kernel :func:`command_for_flow`)."""
        return float(command_for_flow(self.bank, 0, float(q_m3_s), float(dp_pa)))

    def full_open_dp_pa(self, q_m3_s: float) -> float:
        """Pressure drop at which the fully open valve passes ``q_m3_s`` (:func:`full_open_dp`)."""
        return float(full_open_dp(self.bank, 0, float(q_m3_s)))

    def to_csv(self) -> str:
        """The map as CSV text, ``command_pct,dp_bar,q_lpm``, comments first.

        Numbers carry 15 significant digits, so :func:`parse_flowmap_csv` reads back the same
        grid to rounding.
        """
        lines = [f"# {s}" if s else "#" for s in self.comments]
        lines.append("command_pct,dp_bar,q_lpm")
        for dp, row in zip(self.dp_pa.tolist(), self.q_m3_s.tolist(), strict=True):
            dp_bar = dp / PA_PER_BAR
            for u, q in zip(self.command_pct.tolist(), row, strict=True):
                lines.append(f"{u:.15g},{dp_bar:.15g},{q / M3_S_PER_LPM:.15g}")
        return "\n".join(lines) + "\n"


def _checked_grid(
    command_pct: ArrayLike, dp_pa: ArrayLike, q_m3_s: ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Copies of the grid arrays as float64, validated; raises FlowMapError."""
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


# -- CSV files and the shipped maps ---------------------------------------------------------


def parse_flowmap_csv(
    data: bytes | str,
    *,
    name: str,
    max_current_ma: float | None = None,
    max_bytes: int = 2 * 1024 * 1024,
    max_rows: int = 20000,
) -> FlowMap:
    """Parse and validate a flow-map CSV into a :class:`FlowMap` (dialects:
    :func:`progvalve.flowmap_csv.read_flowmap_csv`, whose arguments these are)."""
    return read_flowmap_csv(
        data,
        name=name,
        build=FlowMap,
        max_current_ma=max_current_ma,
        max_bytes=max_bytes,
        max_rows=max_rows,
    )


def default_flowmap_paths() -> list[Traversable]:
    """The flow-map CSVs shipped as package data (:mod:`progvalve.data`), sorted by name."""
    root = resources.files("progvalve.data")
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
    """Read and parse a flow-map CSV file; ``name`` defaults to the file's stem."""
    if isinstance(path, str | os.PathLike):
        path = Path(path)
    data = path.read_bytes()
    stem = path.name.rsplit(".", 1)[0] if "." in path.name else path.name
    return parse_flowmap_csv(data, name=name or stem, max_current_ma=max_current_ma)


@functools.cache
def load_default_flowmap() -> FlowMap:
    """The shipped catalogue-style map ``generic-poppet-30lpm`` (synthetic).

    Rated 30 L/min at 14 bar and 100 %, cracking at 30 %, 7 curves × 21 commands. Loaded once
    from package data and shared (the map is immutable).
    """
    path = resources.files("progvalve.data") / f"{DEFAULT_FLOWMAP_NAME}.csv"
    return load_flowmap_csv(path, name=DEFAULT_FLOWMAP_NAME)


def default_flowmap_sha256() -> str:
    """SHA-256 of the shipped file of :func:`load_default_flowmap`: how a parameter set or a
    calibration names the library's default map."""
    path = resources.files("progvalve.data") / f"{DEFAULT_FLOWMAP_NAME}.csv"
    return hashlib.sha256(path.read_bytes()).hexdigest()
