"""From the points of a chart's curves to a catalogue flow map, through the CSV validation.

The curves are resampled onto common x values, written as the long-format CSV of
docs/model/flowmaps.md, §CSV format (``command_pct,dp_bar,q_lpm``) and parsed by
:func:`progvalve.flowmap.parse_flowmap_csv`, so a chart's map passes exactly the checks of
an uploaded file (full grid, flow non-decreasing in command, limits) and carries the same
warnings. A refusal of the parser is reported against the chart's curve
(docs/chart-digitising.md, §From curves to a map):

* flow against command (curves at fixed Δp): each curve is sampled at the grid commands;
  below its first point a curve is closed (zero flow) unless ``closed_below`` is false — a
  curve whose first point is above zero (its start hidden under another curve) is extended
  down to zero flow along its first slope; a curve ending within 2 % of 0 or 100 % is
  extended to it along its end slope;
* flow against Δp (curves at fixed commands): each curve is sampled at common Δp values and
  the table is transposed, so that the map's curves are these Δp values and its commands the
  curves' commands (plus a zero-flow command at ``cracking`` if given).

Tracing noise within twice the reading resolution (a pixel, 0.1 pt) is taken out
before the check: a flow within it of zero is zero, and a fall of flow with command within it
is levelled; a larger fall is left for the check to refuse. Clicked references may put the
axis a little off: a flow below zero by at most 1 % of the y axis's reference span, and the
points a curve starts with while within that of zero, are zero flow.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from progvalve.chart.read import ChartReading
from progvalve.chart.spec import UNIT_LABELS, ChartSpec
from progvalve.errors import ChartError, FlowMapError
from progvalve.flowmap import FlowMap, parse_flowmap_csv
from progvalve.units import M3_S_PER_LPM, PA_PER_BAR

__all__ = [
    "DEFAULT_COMMAND_STEP_PCT",
    "DEFAULT_DP_VALUES",
    "ChartMap",
    "chart_flowmap",
]

FloatArray = NDArray[np.float64]
DEFAULT_COMMAND_STEP_PCT = 2.5
"""Default spacing of the grid commands of a chart of flow against command, %."""
DEFAULT_DP_VALUES = 12
"""Default number of Δp values of a chart of flow against Δp."""
ZERO_BAND = 0.01
"""Fraction of the y axis's reference span within which a flow reads as zero."""
END_SNAP_PCT = 2.0
"""A curve ending this close to 0 or 100 % command is extended to it."""


@dataclass(frozen=True)
class ChartMap:
    """The map a chart makes, and the CSV it was validated as.

    ``x_grid`` are the resampled x values in the x axis's unit; ``notes`` what the reading
    found (gaps, levelled noise, a start hidden under another curve); ``flowmap.warnings``
    holds the parser's warnings and then the notes.
    """

    flowmap: FlowMap
    csv: str
    x_grid: tuple[float, ...]
    notes: tuple[str, ...]


def _zero_band(spec: ChartSpec) -> float:
    """How far (m³/s) a reading of zero flow may be off zero: 1 % of the y axis's reference
    span on a linear axis (clicked references are that uncertain), 0 on a log one."""
    if spec.y.scale == "log":
        return 0.0
    v1, v2 = (r.value for r in spec.y.ref)
    return ZERO_BAND * float(spec.y.to_si(abs(v2 - v1)))


def _clean(
    q: FloatArray, res: FloatArray, monotone: bool, band: float = 0.0
) -> tuple[FloatArray, int]:
    """Readings of zero flow → 0, and (if ``monotone``) falls within twice the resolution
    ``res`` levelled; returns the flow and how many points were levelled.

    Zero are: a flow within twice its resolution of zero; a flow below zero by at most
    ``band`` (no flow is negative: the references are off); and (if ``monotone``) the points
    a curve starts with while they stay within ``band`` of zero (the closed valve, read a
    reference's error above or below the axis, or along a slightly tilted one).
    """
    zero = (np.abs(q) <= 2.0 * res) | ((q < 0.0) & (q >= -band))
    if monotone:
        zero |= np.logical_and.accumulate(np.abs(q) <= band)
    q = np.where(zero, 0.0, q)
    levelled = 0
    if monotone and q.size:
        top = np.maximum.accumulate(q)
        small = (top - q > 0.0) & (top - q <= 2.0 * res)
        levelled = int(small.sum())
        q = np.where(small, top, q)
    return q, levelled


def _dedupe(x: FloatArray, *ys: FloatArray) -> tuple[FloatArray, ...]:
    """Sorted by x, the values at a repeated x averaged."""
    ux, inv = np.unique(x, return_inverse=True)
    n = np.bincount(inv)
    return (ux, *(np.bincount(inv, weights=y) / n for y in ys))


def _label(spec: ChartSpec, i: int) -> str:
    c = spec.curves[i]
    return f"curve {i} ({c.label or c.held_at})"


def _common_range(
    spans: list[tuple[float, float]], spec: ChartSpec, unit: str, notes: list[str]
) -> tuple[float, float]:
    """The x range every curve covers; a note names the curves that make it narrower than
    the widest curve (by more than 2 % of its span)."""
    lo = max(a for a, _ in spans)
    hi = min(b for _, b in spans)
    wide = (min(a for a, _ in spans), max(b for _, b in spans))
    slack = 0.02 * (wide[1] - wide[0])
    if hi > lo:
        for i, (a, b) in enumerate(spans):
            ends = [f"begins at {a:.4g}" if a > wide[0] + slack and a == lo else "",
                    f"ends at {b:.4g}" if b < wide[1] - slack and b == hi else ""]  # fmt: skip
            said = " and ".join(e for e in ends if e)
            if said:
                notes.append(
                    f"{_label(spec, i)} {said} {unit}: the map covers only {lo:.4g}–{hi:.4g} "
                    f"{unit}, where every curve has points (the widest reaches "
                    f"{wide[0]:.4g}–{wide[1]:.4g} {unit}); check the curve on the page"
                )
    if not hi > lo:
        listed = "; ".join(
            f"{_label(spec, i)} {a:.4g}–{b:.4g} {unit}" for i, (a, b) in enumerate(spans)
        )
        raise ChartError(
            f"the curves share no common range of the x axis to sample: {listed}",
            field="spec.curves",
        )
    return lo, hi


def _grid(lo: float, hi: float, step: float) -> FloatArray:
    inner = np.arange(np.ceil(lo / step - 1e-9) * step, hi, step)
    g = np.unique(np.concatenate([[lo], inner, [hi]]))
    keep = np.concatenate([[True], np.diff(g) > 1e-6 * max(1.0, hi - lo)])
    out: FloatArray = g[keep]
    return out


def _against_command(reading: ChartReading, spec: ChartSpec) -> tuple[
    FloatArray, FloatArray, NDArray[np.float64], FloatArray, list[str]
]:  # fmt: skip
    """Grid commands (%), Δp of the curves (Pa), flow (n_dp, n_u), grid in x units, notes."""
    notes: list[str] = []
    curves = []
    for c in reading.curves:
        u, q, res = _dedupe(c.command_pct, c.q_m3_s, c.q_res_m3_s)
        u_read, res_read = u, res
        q, levelled = _clean(q, res, monotone=True, band=_zero_band(spec))
        if levelled:
            notes.append(
                f"{_label(spec, c.index)}: {levelled} point(s) where the trace fell by less than "
                "twice its reading resolution were levelled"
            )
        u, q = _within_command(u, q)
        if u.size < 2:
            raise ChartError(
                f"{_label(spec, c.index)} gave {u.size} point(s) within 0–100 %; a curve "
                "needs at least two",
                field=f"spec.curves[{c.index}].pick",
                curve=c.index,
            )
        if u[-1] < 100.0 and 100.0 - u[-1] <= END_SNAP_PCT:
            slope = _slope(u, q, right=True)
            u, q = np.append(u, 100.0), np.append(q, max(0.0, q[-1] + slope * (100.0 - u[-1])))
        if u[0] > 0.0:
            if spec.closed_below:
                lead = [0.0]
                if q[0] > 0.0:  # hidden below another curve, or drawn from an open point
                    slope = _slope(u, q, right=False)
                    crack = u[0] - q[0] / slope if slope > 0.0 else u[0]
                    crack = min(max(crack, 0.0), u[0]) * (1.0 - 1e-9)
                    lead = [0.0, crack] if crack > 0.0 else [0.0]
                    if q[0] > 0.05 * float(q.max()):
                        notes.append(
                            f"{_label(spec, c.index)} begins at {u[0]:.3g} % with "
                            f"{q[0] / M3_S_PER_LPM:.3g} L/min; it is taken to open at "
                            f"{crack:.3g} % along its first slope, closed below"
                        )
                u = np.concatenate([lead, u])
                q = np.concatenate([np.zeros(len(lead)), q])
            elif u[0] <= END_SNAP_PCT:
                slope = _slope(u, q, right=False)
                u, q = np.insert(u, 0, 0.0), np.insert(q, 0, max(0.0, q[0] - slope * u[0]))
        curves.append((c, u, q, np.interp(u, u_read, res_read)))
    x = spec.x
    to_pct = 1.0 if x.unit == "pct" else 100.0 / float(x.max_current_ma or 1.0)
    spans = [(float(u[0]) / to_pct, float(u[-1]) / to_pct) for _, u, _, _ in curves]
    lo, hi = _common_range(spans, spec, UNIT_LABELS[x.unit], notes)
    if spec.grid_values is not None:
        grid_x = np.array(spec.grid_values)
        _inside(grid_x, lo, hi, UNIT_LABELS[x.unit])
    else:
        step = spec.grid_step or DEFAULT_COMMAND_STEP_PCT / to_pct
        grid_x = _grid(lo, hi, step)
    grid_pct = np.clip(grid_x * to_pct, 0.0, 100.0)
    order = np.argsort([spec.curves[c.index].fixed_si for c, *_ in curves])
    dp = np.array([spec.curves[curves[k][0].index].fixed_si for k in order])
    band = _zero_band(spec)
    q = np.array(
        [_sample(grid_pct, u, qk, res, band) for _, u, qk, res in (curves[k] for k in order)]
    )
    return grid_pct, dp, q, grid_x, notes


def _sample(
    x: FloatArray, xp: FloatArray, q: FloatArray, res: FloatArray, band: float
) -> FloatArray:
    """A curve at ``x``, with a flow within twice its resolution of zero, or below zero by at
    most ``band``, taken as zero (a vertex of a closed stretch a rounding away from a grid
    value)."""
    out = np.interp(x, xp, q)
    zero = (np.abs(out) <= 2.0 * np.interp(x, xp, res)) | ((out < 0.0) & (out >= -band))
    within: FloatArray = np.where(zero, 0.0, out)
    return within


def _within_command(u: FloatArray, q: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The points within 0–100 %; a curve that crosses 0 or 100 % (its end a reference's
    error beyond the axis's end) gets a point there, on the segment that crosses it."""
    inside = (u >= 0.0) & (u <= 100.0)
    if not inside.any():
        return u[inside], q[inside]
    ends_u, ends_q = [], []
    for edge in (0.0, 100.0):
        k = int(np.searchsorted(u, edge))
        if 0 < k < u.size and u[k - 1] < edge < u[k]:
            ends_u.append(edge)
            ends_q.append(float(np.interp(edge, u[k - 1 : k + 1], q[k - 1 : k + 1])))
    uu = np.concatenate([u[inside], ends_u])
    qq = np.concatenate([q[inside], ends_q])
    order = np.argsort(uu, kind="stable")
    return uu[order], qq[order]


def _slope(x: FloatArray, y: FloatArray, right: bool) -> float:
    """dy/dx over the last (first) 5 % of x of a curve."""
    sel = x >= x[-1] - 5.0 if right else x <= x[0] + 5.0
    xs, ys = x[sel], y[sel]
    if xs.size < 2 or xs[-1] == xs[0]:
        return 0.0
    return float((ys[-1] - ys[0]) / (xs[-1] - xs[0]))


def _inside(grid: FloatArray, lo: float, hi: float, unit: str) -> None:
    for k, g in enumerate(grid):
        if not lo - 1e-9 <= g <= hi + 1e-9:
            raise ChartError(
                f"{g:g} {unit} is outside {lo:.4g}–{hi:.4g} {unit}, the range every curve covers",
                field=f"spec.grid.values[{k}]",
            )


def _against_dp(reading: ChartReading, spec: ChartSpec) -> tuple[
    FloatArray, FloatArray, NDArray[np.float64], FloatArray, list[str]
]:  # fmt: skip
    """Commands (%), grid Δp (Pa), flow (n_dp, n_u) transposed, grid in x units, notes."""
    notes: list[str] = []
    curves = []
    for c in reading.curves:
        d, q, res = _dedupe(c.dp_pa, c.q_m3_s, c.q_res_m3_s)
        q, _ = _clean(q, res, monotone=False, band=_zero_band(spec))
        if d.size < 2:
            raise ChartError(
                f"{_label(spec, c.index)} gave {d.size} point(s); a curve needs at least two",
                field=f"spec.curves[{c.index}].pick",
                curve=c.index,
            )
        curves.append((c, d, q))
    x = spec.x
    factor = float(x.to_si(1.0))
    spans = [(float(d[0]) / factor, float(d[-1]) / factor) for _, d, _ in curves]
    lo, hi = _common_range(spans, spec, UNIT_LABELS[x.unit], notes)
    if spec.grid_values is not None:
        grid_x = np.array(spec.grid_values)
        _inside(grid_x, lo, hi, UNIT_LABELS[x.unit])
    elif spec.grid_step is not None:
        grid_x = _grid(lo, hi, spec.grid_step)
    elif x.scale == "log":
        grid_x = np.geomspace(max(lo, hi / 1000.0), hi, DEFAULT_DP_VALUES)
    else:
        grid_x = np.linspace(max(lo, hi / DEFAULT_DP_VALUES), hi, DEFAULT_DP_VALUES)
    grid_x = grid_x[grid_x > 0.0]
    if grid_x.size < 2:
        raise ChartError(
            "fewer than two positive Δp values to sample; give grid.values", field="spec.grid"
        )
    grid_pa = grid_x * factor
    order = np.argsort([spec.curves[c.index].fixed_si for c, _, _ in curves])
    commands = [spec.curves[curves[k][0].index].fixed_si for k in order]
    cols = [np.interp(grid_pa, curves[k][1], curves[k][2]) for k in order]
    if spec.cracking_pct is not None:
        if spec.cracking_pct >= commands[0]:
            raise ChartError(
                f"the cracking command {spec.cracking_pct:g} % is not below the lowest curve's "
                f"command ({commands[0]:g} %)",
                field="spec.cracking.value",
            )
        zero = np.zeros(grid_pa.shape)
        lead = [0.0, spec.cracking_pct] if spec.cracking_pct > 0.0 else [0.0]
        commands = lead + commands
        cols = [zero] * len(lead) + cols
    q = np.stack(cols, axis=1)  # (n_dp, n_u): the map's curves are the Δp values
    return np.array(commands), grid_pa, q, grid_x, notes


def _gap_notes(reading: ChartReading, spec: ChartSpec) -> list[str]:
    notes = []
    for c in reading.curves:
        if c.columns and c.columns_without_trace:
            share = c.columns_without_trace / c.columns
            if share >= 0.02:
                where = ", ".join(f"x = {a:.1f}–{b:.1f}" for a, b in c.gaps)
                notes.append(
                    f"{_label(spec, c.index)}: {c.columns_without_trace} of {c.columns} columns "
                    f"had no trace ({share:.0%}; longest gaps at {where} on the page), "
                    "interpolated"
                )
    return notes


def chart_flowmap(
    reading: ChartReading, spec: ChartSpec, *, name: str, source_sha256: str | None = None
) -> ChartMap:
    """The catalogue map of a chart reading (see the module docstring).

    Parameters
    ----------
    reading:
        What :func:`progvalve.chart.read_chart` found.
    spec:
        The spec it was read with.
    name:
        Label of the map.
    source_sha256:
        SHA-256 of the chart file, written into the CSV's comments.

    Raises
    ------
    ChartError
        The curves share no range, or the map is refused by the CSV validation (naming the
        curve of the refused point).
    """
    if spec.against == "command":
        commands, dp, q, grid_x, notes = _against_command(reading, spec)
    else:
        commands, dp, q, grid_x, notes = _against_dp(reading, spec)
    notes += _gap_notes(reading, spec)
    sha = source_sha256 or hashlib.sha256(repr(reading).encode()).hexdigest()
    how = (
        "vector paths"
        if reading.mode == "vector"
        else f"a raster{f' rendered at {reading.dpi:g} dpi' if reading.dpi else ''}"
    )
    lines = [
        f"# Digitised from a {reading.file_type.upper()} chart, page {reading.page}, "
        f"read as {how}.",
        f"# Chart file SHA-256 {sha}.",
        f"# x: {spec.x.label}; y: {spec.y.label}.",
    ]
    for c in reading.curves:
        lines.append(
            f"# curve {c.index}: {spec.curves[c.index].held_at}, colour {c.color}, "
            f"{c.page_xy.shape[0]} points ({c.method})"
        )
    lines.append("command_pct,dp_bar,q_lpm")
    where: dict[int, int] = {}  # CSV line → chart curve
    for i, dp_pa in enumerate(dp):
        for j, u in enumerate(commands):
            lines.append(f"{u:.12g},{dp_pa / PA_PER_BAR:.12g},{q[i, j] / M3_S_PER_LPM:.12g}")
            where[len(lines)] = i if spec.against == "command" else j
    csv = "\n".join(lines) + "\n"
    try:
        fm = parse_flowmap_csv(csv, name=name)
    except FlowMapError as exc:
        k = where.get(exc.line or -1)
        curve = _curve_of(k, spec, dp, commands)
        msg = re.sub(r"\s*\(line \d+\)", "", exc.message)
        raise ChartError(
            f"the map from the chart is refused: {msg}"
            + (f" ({_label(spec, curve)})" if curve is not None else ""),
            field="spec.curves" if curve is None else f"spec.curves[{curve}]",
            curve=curve,
        ) from None
    warnings = (*fm.warnings, *notes)
    fm = FlowMap(
        name=fm.name,
        command_pct=fm.command_pct,
        dp_pa=fm.dp_pa,
        q_m3_s=fm.q_m3_s,
        comments=fm.comments,
        warnings=warnings,
        dp_reg_pa=fm.dp_reg_pa,
    )
    return ChartMap(fm, csv, tuple(float(g) for g in grid_x), tuple(notes))


def _curve_of(k: int | None, spec: ChartSpec, dp: FloatArray, commands: FloatArray) -> int | None:
    """The spec index of the chart curve behind row/column ``k`` of the map."""
    if k is None:
        return None
    target = float(dp[k]) if spec.against == "command" else float(commands[k])
    for i, c in enumerate(spec.curves):
        if c.fixed_si == target:
            return i
    return None
