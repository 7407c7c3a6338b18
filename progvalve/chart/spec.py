"""What a chart shows and how to read it: axes, reference points, scales and curves.

:func:`chart_spec` reads the JSON object of docs/chart-digitising.md, §The chart spec into a
frozen :class:`ChartSpec`, refusing anything that cannot work with a
:class:`~progvalve.errors.ChartError` naming the field (``spec.x.ref[1].value``). Units are
the chart's (``pct``/``ma``, ``bar``/``psi``/``mpa``, ``lpm``/``gpm``) and are converted to SI
here, at the edge. :class:`PageAxes` maps page positions to axis values and back
(docs/chart-digitising.md, §Axes and reference points).
"""

from __future__ import annotations

import itertools
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from progvalve.errors import ChartError
from progvalve.units import M3_S_PER_GPM, M3_S_PER_LPM, PA_PER_BAR, PA_PER_MPA, PA_PER_PSI

__all__ = [
    "MAX_CURVES",
    "Axis",
    "AxisRef",
    "ChartSpec",
    "CurveSpec",
    "PageAxes",
    "Pick",
    "chart_spec",
    "color_hex",
]

FloatArray = NDArray[np.float64]
Quantity = Literal["command", "dp", "flow"]
Scale = Literal["linear", "log"]
Mode = Literal["auto", "vector", "raster"]
RGB = tuple[float, float, float]

MAX_CURVES = 24
"""Most curves one chart may name."""
MAX_GRID_VALUES = 400
"""Most resampling values of the x axis."""
DEFAULT_TOLERANCE = 40.0
"""Default colour tolerance: RGB distance (0–255 per channel) from the curve's colour blended
with the background (docs/chart-digitising.md, §Raster charts), and from a vector path's."""
JPEG_TOLERANCE = 70.0
"""Default colour tolerance of a JPEG, whose colours are smeared over 2 × 2 pixels."""
DEFAULT_DPI = 200.0
"""Resolution at which a scanned PDF page is rendered for tracing."""

UNITS: dict[str, dict[str, float]] = {
    "command": {"pct": 1.0, "ma": math.nan},  # mA: ×100/max_current_ma
    "dp": {"bar": PA_PER_BAR, "psi": PA_PER_PSI, "mpa": PA_PER_MPA},
    "flow": {"lpm": M3_S_PER_LPM, "gpm": M3_S_PER_GPM},
}
"""Per quantity, its units and the factor to SI (command: % of full command)."""
UNIT_LABELS = {
    "pct": "%",
    "ma": "mA",
    "bar": "bar",
    "psi": "psi",
    "mpa": "MPa",
    "lpm": "L/min",
    "gpm": "gpm",
}
QUANTITY_LABELS = {"command": "command", "dp": "Δp", "flow": "flow"}


@dataclass(frozen=True)
class AxisRef:
    """A reference point of an axis: where on the page (``at``) the axis reads ``value``."""

    at: tuple[float, float]
    value: float


@dataclass(frozen=True)
class Axis:
    """One axis of the chart, in the chart's unit.

    ``quantity`` is ``command`` or ``dp`` for x, ``flow`` for y; ``scale`` linear or log;
    ``max_current_ma`` is the full-scale coil current of a command in mA.
    """

    quantity: Quantity
    unit: str
    scale: Scale
    ref: tuple[AxisRef, AxisRef]
    max_current_ma: float | None = None

    def to_si(self, value: ArrayLike) -> FloatArray:
        """Axis values → SI: command in %, Δp in Pa, flow in m³/s (float64 array)."""
        return _to_si(self.quantity, self.unit, value, self.max_current_ma)

    def coord(self, value: ArrayLike) -> FloatArray:
        """The axis coordinate of a value: the value itself, or log10 of it on a log axis."""
        v = np.asarray(value, dtype=np.float64)
        if self.scale == "log":
            with np.errstate(divide="ignore", invalid="ignore"):
                out: FloatArray = np.log10(v)
            return out
        return v

    def value(self, coord: ArrayLike) -> FloatArray:
        """Inverse of :meth:`coord`."""
        c = np.asarray(coord, dtype=np.float64)
        return np.power(10.0, c) if self.scale == "log" else c

    @property
    def label(self) -> str:
        """E.g. ``command (%)`` or ``Δp (bar, log)``."""
        log = ", log" if self.scale == "log" else ""
        return f"{QUANTITY_LABELS[self.quantity]} ({UNIT_LABELS[self.unit]}{log})"


@dataclass(frozen=True)
class Pick:
    """How a curve is found: by its colour, by a point on it, or both.

    ``color`` is RGB, 0–255 per channel; ``point`` a page position; ``tolerance`` the colour
    distance accepted (RGB units; None: :data:`DEFAULT_TOLERANCE`, for a JPEG
    :data:`JPEG_TOLERANCE`).
    """

    color: RGB | None
    point: tuple[float, float] | None
    tolerance: float | None = None

    def tolerance_for(self, jpeg: bool) -> float:
        """The colour tolerance for a file of this kind."""
        if self.tolerance is not None:
            return self.tolerance
        return JPEG_TOLERANCE if jpeg else DEFAULT_TOLERANCE

    def describe(self) -> str:
        """E.g. ``colour #d62728`` or ``the point (120.5, 88.0)``."""
        parts = []
        if self.color is not None:
            parts.append(f"colour {color_hex(self.color)}")
        if self.point is not None:
            parts.append(f"the point ({self.point[0]:.1f}, {self.point[1]:.1f})")
        return " at ".join(parts)


@dataclass(frozen=True)
class CurveSpec:
    """A curve of the chart, held at a fixed value of the other quantity.

    ``quantity`` is ``dp`` on a chart of flow against command, ``command`` on a chart of flow
    against Δp; ``value`` is in ``unit``; ``fixed_si`` in Pa or % respectively.
    """

    quantity: Quantity
    value: float
    unit: str
    fixed_si: float
    pick: Pick
    label: str | None = None

    @property
    def held_at(self) -> str:
        """E.g. ``Δp 14 bar`` or ``command 60 %``."""
        return f"{QUANTITY_LABELS[self.quantity]} {self.value:g} {UNIT_LABELS[self.unit]}"


@dataclass(frozen=True)
class ChartSpec:
    """A chart page and how to read it (docs/chart-digitising.md, §The chart spec).

    Attributes
    ----------
    page:
        1-based page of a PDF (1 for an image).
    x, y:
        The axes; ``x.quantity`` is ``command`` or ``dp``, ``y.quantity`` is ``flow``.
    curves:
        The curves to read, each held at a fixed value of the quantity not on x.
    mode:
        ``auto`` (a PDF page's vector paths if it has any, else its rendering), ``vector`` or
        ``raster``.
    dpi:
        Resolution of the rendering of a PDF page read as a raster.
    grid_step, grid_values:
        Resampling of the x axis, in the x axis's unit: every ``grid_step``, or exactly
        ``grid_values``; None: the defaults of :mod:`progvalve.chart.build`.
    closed_below:
        Flow against command: each curve is closed (zero flow) below its first point.
    cracking_pct:
        Flow against Δp: the command (%) at and below which the valve passes no flow; a
        zero-flow column is added there (None: none).
    """

    page: int
    x: Axis
    y: Axis
    curves: tuple[CurveSpec, ...]
    mode: Mode = "auto"
    dpi: float = DEFAULT_DPI
    grid_step: float | None = None
    grid_values: tuple[float, ...] | None = None
    closed_below: bool = True
    cracking_pct: float | None = None
    source: Mapping[str, Any] | None = None
    """The JSON object this spec was read from (kept for provenance)."""

    @property
    def against(self) -> Literal["command", "dp"]:
        """What the flow is plotted against."""
        return "command" if self.x.quantity == "command" else "dp"

    def axes(self) -> PageAxes:
        """The page-to-value map of the two axes."""
        return PageAxes(self.x, self.y)


# -- reading the JSON object -----------------------------------------------------------------


def chart_spec(obj: Any, *, path: str = "spec") -> ChartSpec:
    """Read and check the chart spec (a JSON object, docs/chart-digitising.md, §The chart spec).

    Raises
    ------
    ChartError
        Naming the field (``spec.curves[2].fixed.value``) and what is wrong with it.
    """
    o = _object(obj, path)
    _known(o, path, {"page", "mode", "dpi", "x", "y", "curves", "grid", "closed_below",
                     "cracking", "max_current_ma", "dry_run"})  # fmt: skip
    page = _int(o.get("page", 1), f"{path}.page", lo=1, hi=10_000)
    mode = _choice(o.get("mode", "auto"), f"{path}.mode", ("auto", "vector", "raster"))
    dpi = _number(o.get("dpi", DEFAULT_DPI), f"{path}.dpi", lo=36.0, hi=600.0)
    top_ma = o.get("max_current_ma")
    if top_ma is not None:
        top_ma = _number(top_ma, f"{path}.max_current_ma", gt=0.0, hi=1e6)
    x = _axis(o.get("x"), f"{path}.x", ("command", "dp"), top_ma)
    y = _axis(o.get("y"), f"{path}.y", ("flow",), top_ma)
    PageAxes(x, y)  # refuses coinciding references and parallel axes
    other: Quantity = "dp" if x.quantity == "command" else "command"
    ma = x.max_current_ma if x.quantity == "command" else top_ma
    raw_curves = o.get("curves")
    if not isinstance(raw_curves, list) or not raw_curves:
        raise ChartError("give at least one curve (a list of objects)", field=f"{path}.curves")
    if len(raw_curves) > MAX_CURVES:
        raise ChartError(f"{len(raw_curves)} curves; at most {MAX_CURVES}", field=f"{path}.curves")
    curves = tuple(_curve(c, f"{path}.curves[{i}]", other, ma) for i, c in enumerate(raw_curves))
    seen: dict[float, int] = {}
    for i, c in enumerate(curves):
        if c.fixed_si in seen:
            raise ChartError(
                f"curves {seen[c.fixed_si]} and {i} are both held at {c.held_at}; "
                "each curve of a chart is held at its own value",
                field=f"{path}.curves[{i}].fixed.value",
                curve=i,
            )
        seen[c.fixed_si] = i
    grid_step, grid_values = _grid(o.get("grid"), f"{path}.grid", x)
    closed = o.get("closed_below", True)
    if not isinstance(closed, bool):
        raise ChartError(f"must be true or false, got {closed!r}", field=f"{path}.closed_below")
    cracking: float | None = None
    if o.get("cracking") is not None:
        if x.quantity != "dp":
            raise ChartError(
                "a cracking command is given only for a chart of flow against Δp (on a chart "
                "against command each curve shows where it leaves zero)",
                field=f"{path}.cracking",
            )
        q, v, u = _fixed(o["cracking"], f"{path}.cracking", ("command",))
        cracking = float(_to_si(q, u, v, ma if u == "ma" else None))
        if not 0.0 <= cracking <= 100.0:
            raise ChartError(
                f"{v:g} {UNIT_LABELS[u]} is outside 0–100 % of the command",
                field=f"{path}.cracking.value",
            )
    return ChartSpec(
        page=page,
        x=x,
        y=y,
        curves=curves,
        mode=mode,  # type: ignore[arg-type]
        dpi=dpi,
        grid_step=grid_step,
        grid_values=grid_values,
        closed_below=closed,
        cracking_pct=cracking,
        source=o,
    )


def _object(v: Any, path: str) -> Mapping[str, Any]:
    if not isinstance(v, Mapping):
        raise ChartError(f"must be an object, got {_kind(v)}", field=path)
    return v


def _known(o: Mapping[str, Any], path: str, names: set[str]) -> None:
    unknown = sorted(str(k) for k in o if k not in names)
    if unknown:
        raise ChartError(
            f"unknown field(s) {', '.join(unknown)}; known: {', '.join(sorted(names))}",
            field=f"{path}.{unknown[0]}",
        )


def _kind(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "a boolean"
    if isinstance(v, str):
        return f"the text {v[:40]!r}"
    if isinstance(v, list):
        return "a list"
    if isinstance(v, dict):
        return "an object"
    return type(v).__name__


def _number(
    v: Any,
    path: str,
    *,
    lo: float | None = None,
    hi: float | None = None,
    gt: float | None = None,
) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ChartError(f"must be a number, got {_kind(v)}", field=path)
    try:
        x = float(v)
    except OverflowError:
        x = math.inf
    if not math.isfinite(x):
        raise ChartError(f"must be finite, got {v!r}", field=path)
    if lo is not None and x < lo:
        raise ChartError(f"must be ≥ {lo:g}, got {x:g}", field=path)
    if gt is not None and not x > gt:
        raise ChartError(f"must be > {gt:g}, got {x:g}", field=path)
    if hi is not None and x > hi:
        raise ChartError(f"must be ≤ {hi:g}, got {x:g}", field=path)
    return x


def _int(v: Any, path: str, *, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ChartError(f"must be a whole number, got {_kind(v)}", field=path)
    if not lo <= v <= hi:
        raise ChartError(f"must be within {lo}–{hi}, got {v}", field=path)
    return int(v)


def _choice(v: Any, path: str, options: Sequence[str]) -> str:
    if not isinstance(v, str) or v.strip().lower() not in options:
        raise ChartError(f"must be one of {', '.join(options)}, got {_kind(v)}", field=path)
    return v.strip().lower()


def _point(v: Any, path: str) -> tuple[float, float]:
    if not isinstance(v, list | tuple) or len(v) != 2:
        raise ChartError(
            f"must be a page position [x, y] (two numbers), got {_kind(v)}", field=path
        )
    return (
        _number(v[0], f"{path}[0]", lo=-1e6, hi=1e6),
        _number(v[1], f"{path}[1]", lo=-1e6, hi=1e6),
    )


def _unit(v: Any, path: str, quantity: str) -> str:
    options = tuple(UNITS[quantity])
    if not isinstance(v, str) or v.strip().lower() not in options:
        raise ChartError(
            f"unknown unit {_kind(v)} for {QUANTITY_LABELS[quantity]}; known: {', '.join(options)}",
            field=path,
        )
    return v.strip().lower()


def _to_si(quantity: str, unit: str, value: ArrayLike, max_current_ma: float | None) -> FloatArray:
    v = np.asarray(value, dtype=np.float64)
    if unit == "ma":
        assert max_current_ma is not None  # checked where the unit is read
        return v / max_current_ma * 100.0
    return v * UNITS[quantity][unit]


def _axis(v: Any, path: str, quantities: Sequence[str], top_ma: float | None) -> Axis:
    o = _object(v, path)
    _known(o, path, {"quantity", "unit", "scale", "ref", "max_current_ma"})
    quantity = _choice(o.get("quantity", quantities[0]), f"{path}.quantity", quantities)
    unit = _unit(o.get("unit"), f"{path}.unit", quantity)
    scale = _choice(o.get("scale", "linear"), f"{path}.scale", ("linear", "log"))
    ma: float | None = None
    if unit == "ma":
        raw = o.get("max_current_ma", top_ma)
        if raw is None:
            raise ChartError(
                "a command in mA needs the full-scale coil current (max_current_ma > 0)",
                field=f"{path}.max_current_ma",
            )
        ma = _number(raw, f"{path}.max_current_ma", gt=0.0, hi=1e6)
    refs = o.get("ref")
    if not isinstance(refs, list) or len(refs) != 2:
        raise ChartError(
            f"give exactly two reference points [{{at, value}}, {{at, value}}], got {_kind(refs)}",
            field=f"{path}.ref",
        )
    parsed = []
    for i, r in enumerate(refs):
        ro = _object(r, f"{path}.ref[{i}]")
        _known(ro, f"{path}.ref[{i}]", {"at", "value"})
        at = _point(ro.get("at"), f"{path}.ref[{i}].at")
        value = _number(ro.get("value"), f"{path}.ref[{i}].value", lo=-1e9, hi=1e9)
        if scale == "log" and not value > 0.0:
            raise ChartError(
                f"a log axis reads only positive values, got {value:g}",
                field=f"{path}.ref[{i}].value",
            )
        parsed.append(AxisRef(at, value))
    if parsed[0].value == parsed[1].value:
        raise ChartError(
            f"the two reference values are equal ({parsed[0].value:g}); give two different "
            "values of the axis",
            field=f"{path}.ref[1].value",
        )
    return Axis(quantity, unit, scale, (parsed[0], parsed[1]), ma)  # type: ignore[arg-type]


def _fixed(v: Any, path: str, quantities: Sequence[str]) -> tuple[str, float, str]:
    o = _object(v, path)
    _known(o, path, {"quantity", "value", "unit"})
    quantity = _choice(o.get("quantity", quantities[0]), f"{path}.quantity", quantities)
    unit = _unit(o.get("unit"), f"{path}.unit", quantity)
    value = _number(o.get("value"), f"{path}.value", lo=0.0, hi=1e9)
    return quantity, value, unit


_HEX = re.compile(r"#?([0-9a-fA-F]{6}|[0-9a-fA-F]{3})")


def _color(v: Any, path: str) -> RGB:
    if isinstance(v, str) and (m := _HEX.fullmatch(v.strip())):
        h = m.group(1)
        if len(h) == 3:
            h = "".join(c * 2 for c in h)
        return (float(int(h[0:2], 16)), float(int(h[2:4], 16)), float(int(h[4:6], 16)))
    if isinstance(v, list) and len(v) == 3:
        r, g, b = (_number(c, f"{path}[{i}]", lo=0.0, hi=255.0) for i, c in enumerate(v))
        return (r, g, b)
    raise ChartError(f"must be a colour '#rrggbb' or [r, g, b] (0–255), got {_kind(v)}", field=path)


def color_hex(rgb: Sequence[float] | FloatArray) -> str:
    """``#rrggbb`` of an RGB triple (0–255, rounded and clipped)."""
    r, g, b = (min(255, max(0, round(float(c)))) for c in list(rgb)[:3])
    return f"#{r:02x}{g:02x}{b:02x}"


def _curve(v: Any, path: str, quantity: Quantity, ma: float | None) -> CurveSpec:
    o = _object(v, path)
    _known(o, path, {"fixed", "pick", "label"})
    q, value, unit = _fixed(o.get("fixed"), f"{path}.fixed", (quantity,))
    if unit == "ma" and ma is None:
        raise ChartError(
            "a command in mA needs the full-scale coil current (max_current_ma > 0 at the top "
            "of the spec)",
            field=f"{path}.fixed.unit",
        )
    fixed_si = float(_to_si(q, unit, value, ma if unit == "ma" else None))
    if q == "dp" and not fixed_si > 0.0:
        raise ChartError(f"a curve's Δp must be > 0, got {value:g}", field=f"{path}.fixed.value")
    if q == "command" and fixed_si > 100.0:
        raise ChartError(
            f"{value:g} {UNIT_LABELS[unit]} is beyond the full command (100 %)",
            field=f"{path}.fixed.value",
        )
    p = _object(o.get("pick"), f"{path}.pick")
    _known(p, f"{path}.pick", {"color", "point", "tolerance"})
    color = None if p.get("color") is None else _color(p["color"], f"{path}.pick.color")
    point = None if p.get("point") is None else _point(p["point"], f"{path}.pick.point")
    if color is None and point is None:
        raise ChartError(
            "pick the curve by its colour ('color') or by a point on it ('point')",
            field=f"{path}.pick",
        )
    tol = p.get("tolerance")
    if tol is not None:
        tol = _number(tol, f"{path}.pick.tolerance", gt=0.0, hi=200.0)
    label = o.get("label")
    if label is not None and not isinstance(label, str):
        raise ChartError(f"must be text, got {_kind(label)}", field=f"{path}.label")
    clean = None if label is None else re.sub(r"[\x00-\x1f\x7f]+", " ", label).strip()[:80]
    return CurveSpec(q, value, unit, fixed_si, Pick(color, point, tol), clean or None)  # type: ignore[arg-type]


def _grid(v: Any, path: str, x: Axis) -> tuple[float | None, tuple[float, ...] | None]:
    if v is None:
        return None, None
    o = _object(v, path)
    _known(o, path, {"step", "values"})
    if o.get("values") is not None:
        vals = o["values"]
        if not isinstance(vals, list) or not 3 <= len(vals) <= MAX_GRID_VALUES:
            raise ChartError(
                f"must be a list of 3–{MAX_GRID_VALUES} numbers, got {_kind(vals)}",
                field=f"{path}.values",
            )
        nums = tuple(_number(g, f"{path}.values[{i}]", lo=0.0, hi=1e9) for i, g in enumerate(vals))
        if any(b <= a for a, b in itertools.pairwise(nums)):
            raise ChartError("must be strictly ascending", field=f"{path}.values")
        return None, nums
    if o.get("step") is not None:
        return _number(o["step"], f"{path}.step", gt=0.0, hi=1e9), None
    return None, None


# -- the page-to-value map -------------------------------------------------------------------

MIN_AXIS_ANGLE_DEG = 10.0
"""Smallest angle between the directions of the two axes on the page."""


class PageAxes:
    """The affine map between page positions and axis coordinates of a chart.

    With the x references X1, X2 (axis coordinates U1, U2) and the y references Y1, Y2
    (W1, W2) — coordinates are values, or log10 of them on a log axis — x is constant along
    the direction of the y axis and y along that of the x axis
    (docs/chart-digitising.md, §Axes and reference points):

        u(p) = U1 + (U2 − U1)·((p − X1)·n_x)/((X2 − X1)·n_x),   n_x ⟂ (Y2 − Y1)
        w(p) = W1 + (W2 − W1)·((p − Y1)·n_y)/((Y2 − Y1)·n_y),   n_y ⟂ (X2 − X1)

    so a rotated or skewed page is read as it lies; with x references at the same height and
    y references at the same abscissa this is the usual axis-aligned reading.
    """

    def __init__(self, x: Axis, y: Axis) -> None:
        self.x = x
        self.y = y
        x1, x2 = (np.array(r.at, dtype=np.float64) for r in x.ref)
        y1, y2 = (np.array(r.at, dtype=np.float64) for r in y.ref)
        for name, a, b in (("x", x1, x2), ("y", y1, y2)):
            if float(np.hypot(*(b - a))) < 1e-6 * max(1.0, float(np.abs([a, b]).max())):
                raise ChartError(
                    f"the two reference points of the {name} axis coincide at "
                    f"({a[0]:g}, {a[1]:g}); put them apart, e.g. at the first and last labelled "
                    "ticks",
                    field=f"spec.{name}.ref",
                )
        dx, dy = x2 - x1, y2 - y1
        sin = abs(float(dx[0] * dy[1] - dx[1] * dy[0])) / float(np.hypot(*dx) * np.hypot(*dy))
        if sin < math.sin(math.radians(MIN_AXIS_ANGLE_DEG)):
            raise ChartError(
                "the x references lie along the direction of the y references: the axes would "
                f"be less than {MIN_AXIS_ANGLE_DEG:g}° apart (put the x references on a "
                "horizontal line, the y references on a vertical one)",
                field="spec.x.ref",
            )
        self._nx = np.array([dy[1], -dy[0]])
        self._ny = np.array([dx[1], -dx[0]])
        self._x1, self._y1 = x1, y1
        self._u1, self._u2 = (float(x.coord(r.value)) for r in x.ref)
        self._w1, self._w2 = (float(y.coord(r.value)) for r in y.ref)
        self._su = (self._u2 - self._u1) / float(dx @ self._nx)
        self._sw = (self._w2 - self._w1) / float(dy @ self._ny)
        self._inv = np.linalg.inv(np.array([self._nx, self._ny]))

    def coords(self, pts: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Axis coordinates (u, w) of page points, shape (n, 2) → two arrays (n,)."""
        p = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        u = self._u1 + self._su * ((p - self._x1) @ self._nx)
        w = self._w1 + self._sw * ((p - self._y1) @ self._ny)
        return u, w

    def values(self, pts: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Axis values (x, y), in the axes' units, of page points (n, 2)."""
        u, w = self.coords(pts)
        return self.x.value(u), self.y.value(w)

    def page(self, xv: ArrayLike, yv: ArrayLike) -> FloatArray:
        """Page points (n, 2) of axis values (the inverse of :meth:`values`)."""
        u = np.atleast_1d(self.x.coord(xv))
        w = np.atleast_1d(self.y.coord(yv))
        a = (u - self._u1) / self._su + self._x1 @ self._nx
        b = (w - self._w1) / self._sw + self._y1 @ self._ny
        out: FloatArray = np.stack([a, b], axis=-1) @ self._inv.T
        return out

    def y_step(self, pts: ArrayLike, d_page: float) -> FloatArray:
        """How much the y value changes over ``d_page`` page units along the y axis near each
        point (n, 2): the reading resolution of the flow there, in the y axis's unit."""
        p = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        _, y0 = self.values(p)
        ny = self._ny / float(np.hypot(*self._ny))
        _, y1 = self.values(p + d_page * ny)
        out: FloatArray = np.abs(y1 - y0)
        return out
