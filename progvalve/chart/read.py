"""Reading a chart page: the points of each curve, in page units, axis units and SI.

:func:`read_chart` takes the file (a PDF, a PNG or a JPEG) and a :class:`ChartSpec` and
returns a :class:`ChartReading`: per curve the points found on the page and their values. A
PDF page is read from its vector paths when it has them (exactly: every vertex of the
curve's path), else rendered at ``spec.dpi`` and traced as a raster, column by column
(docs/chart-digitising.md, §Vector charts and §Raster charts).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from progvalve.chart import pdf, raster
from progvalve.chart.spec import ChartSpec, CurveSpec, PageAxes, color_hex
from progvalve.chart.trace import NotAFunctionError, Piece, merge, select
from progvalve.errors import ChartError

__all__ = ["DEFAULT_MAX_PIXELS", "ChartReading", "CurvePoints", "file_type", "read_chart"]

FloatArray = NDArray[np.float64]
FileType = Literal["pdf", "png", "jpeg"]
DEFAULT_MAX_PIXELS = 25_000_000
"""Largest raster traced (an A4 page at 600 dpi is 35 million pixels)."""
MIN_VECTOR_PATHS = 5
"""A PDF page with fewer stroked paths is read as a raster in ``auto`` mode."""
VECTOR_RESOLUTION_PT = 0.1
"""Reading resolution of a vector path, points."""
POINT_RADIUS_PT = 10.0
"""Largest distance from a pick point to the curve on a vector page, points."""
COMMAND_MARGIN = 0.005
"""Fraction of the full command beyond 0–100 % still read (the reference points' accuracy)."""


@dataclass(frozen=True)
class CurvePoints:
    """The points one curve gave, in page order (x ascending).

    Attributes
    ----------
    index:
        Position of the curve in ``spec.curves``.
    color:
        The colour traced, ``#rrggbb``.
    method:
        ``vector`` (path vertices), ``raster`` (weighted centres of the columns) or
        ``tracked`` (a raster followed from the pick point).
    page_xy:
        Page positions (n, 2).
    x_axis, y_axis:
        Their values in the axes' units (spec.x.unit, spec.y.unit), shape (n,).
    command_pct, dp_pa, q_m3_s:
        The same points in SI, (n,) each; the fixed quantity is constant.
    q_res_m3_s:
        Reading resolution of the flow at each point (a pixel, or 0.1 pt), (n,).
    columns, columns_without_trace:
        Raster: columns the curve spans and those of them without a trace (0 for vector).
    gaps:
        Raster: the longest stretches without a trace, as page x ranges (at most three).
    marks:
        Other pieces of the colour left out (legend handles, labels).
    """

    index: int
    color: str
    method: Literal["vector", "raster", "tracked"]
    page_xy: FloatArray
    x_axis: FloatArray
    y_axis: FloatArray
    command_pct: FloatArray
    dp_pa: FloatArray
    q_m3_s: FloatArray
    q_res_m3_s: FloatArray
    columns: int = 0
    columns_without_trace: int = 0
    gaps: tuple[tuple[float, float], ...] = ()
    marks: int = 0


@dataclass(frozen=True)
class ChartReading:
    """What was read from a chart page: the file, the page, how it was read, the curves."""

    file_type: FileType
    page: int
    n_pages: int
    page_size: tuple[float, float]
    page_unit: Literal["pt", "px"]
    mode: Literal["vector", "raster"]
    dpi: float | None
    curves: tuple[CurvePoints, ...]
    notes: tuple[str, ...] = field(default=())


def file_type(data: bytes) -> FileType:
    """``pdf``, ``png`` or ``jpeg`` from the file's first bytes.

    Raises
    ------
    ChartError
        Anything else (``file``).
    """
    head = data[:1024]
    if b"%PDF-" in head:
        return "pdf"
    if head.startswith(b"\x89PNG\r\n\x1a\n"):
        return "png"
    if head.startswith(b"\xff\xd8\xff"):
        return "jpeg"
    raise ChartError(
        "not a PDF, PNG or JPEG file (its first bytes are none of theirs)", field="file"
    )


def read_chart(
    data: bytes, spec: ChartSpec, *, max_pixels: int = DEFAULT_MAX_PIXELS
) -> ChartReading:
    """The points of every curve of ``spec`` on its page of ``data``.

    Raises
    ------
    ChartError
        Naming the field: the file (unreadable), the page, an axis reference off the page, a
        curve's pick (nothing of its colour, nothing near its point, its colour on two curves,
        not a function of x).
    """
    kind = file_type(data)
    axes = spec.axes()
    if kind == "pdf" and spec.mode != "raster":
        page, paths = pdf.read_paths(data, spec.page)
        if spec.mode == "vector" or len(paths) >= MIN_VECTOR_PATHS:
            _check_refs(spec, (page.width_pt, page.height_pt))
            curves = tuple(
                _vector_curve(i, c, paths, spec, axes) for i, c in enumerate(spec.curves)
            )
            return ChartReading(
                "pdf", spec.page, page.n_pages, (page.width_pt, page.height_pt), "pt",
                "vector", None, curves,
            )  # fmt: skip
    if kind == "pdf":
        page, img, scale = pdf.render_page(data, spec.page, spec.dpi, max_pixels)
        size, unit, n_pages, dpi = (page.width_pt, page.height_pt), "pt", page.n_pages, spec.dpi
    else:
        if spec.page != 1:
            raise ChartError(f"an image has one page, not {spec.page}", field="spec.page")
        img, kind = raster.load_image(data, max_pixels)
        scale, n_pages, dpi = 1.0, 1, None
        size, unit = (float(img.shape[1]), float(img.shape[0])), "px"
    _check_refs(spec, size)
    bg = raster.background(img)
    valid = _valid_region(axes, spec, img.shape[:2], scale)
    curves = tuple(
        _raster_curve(i, c, img, bg, valid, scale, spec, axes, jpeg=kind == "jpeg")
        for i, c in enumerate(spec.curves)
    )
    return ChartReading(kind, spec.page, n_pages, size, unit, "raster", dpi, curves)  # type: ignore[arg-type]


def _check_refs(spec: ChartSpec, size: tuple[float, float]) -> None:
    w, h = size
    slack = 0.01 * max(w, h)
    for name, axis in (("x", spec.x), ("y", spec.y)):
        for i, r in enumerate(axis.ref):
            x, y = r.at
            if not (-slack <= x <= w + slack and -slack <= y <= h + slack):
                raise ChartError(
                    f"({x:g}, {y:g}) is off the page, which is {w:g} × {h:g}",
                    field=f"spec.{name}.ref[{i}].at",
                )
    for i, c in enumerate(spec.curves):
        if c.pick.point is not None:
            x, y = c.pick.point
            if not (-slack <= x <= w + slack and -slack <= y <= h + slack):
                raise ChartError(
                    f"({x:g}, {y:g}) is off the page, which is {w:g} × {h:g}",
                    field=f"spec.curves[{i}].pick.point",
                    curve=i,
                )


def _value_ok(axes: PageAxes, spec: ChartSpec, u: FloatArray, w: FloatArray) -> NDArray[np.bool_]:
    """Which axis coordinates (u, w) lie where a curve can be: a command within 0–100 % (and
    a margin), a Δp and a flow not below zero by more than a margin of the reference span."""
    ok = np.isfinite(u) & np.isfinite(w)
    for axis, c in ((spec.x, u), (spec.y, w)):
        if axis.scale == "log":
            continue
        v1, v2 = (r.value for r in axis.ref)
        margin = COMMAND_MARGIN * abs(v2 - v1)
        if axis.quantity == "command":
            full = 100.0 if axis.unit == "pct" else float(axis.max_current_ma or 0.0)
            ok &= (c >= -COMMAND_MARGIN * full) & (c <= (1.0 + COMMAND_MARGIN) * full)
        else:
            ok &= c >= -margin
    return ok


def _valid_region(
    axes: PageAxes, spec: ChartSpec, shape: tuple[int, int], scale: float
) -> NDArray[np.bool_]:
    h, w = shape
    xs = (np.arange(w) + 0.5) / scale
    out = np.empty((h, w), dtype=bool)
    step = max(1, 2_000_000 // max(1, w))
    for r0 in range(0, h, step):
        ys = (np.arange(r0, min(h, r0 + step)) + 0.5) / scale
        gx, gy = np.meshgrid(xs, ys)
        u, v = axes.coords(np.stack([gx.ravel(), gy.ravel()], axis=1))
        out[r0 : r0 + step] = _value_ok(axes, spec, u, v).reshape(gx.shape)
    return out


# -- vector ------------------------------------------------------------------------------------


def _vector_pieces(paths: list[pdf.StrokedPath], spec: ChartSpec, axes: PageAxes) -> list[Piece]:
    """Function-of-x pieces of the paths (clipped to where a curve can be), or pieces marked
    not a function where a path turns back in x by more than its line width."""
    out: list[Piece] = []
    for p in paths:
        u, w = axes.coords(p.pts)
        ok = _value_ok(axes, spec, u, w)
        # split where the path leaves the chart's value range
        edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.view(np.int8), [0]])))
        for a, b in zip(edges[0::2], edges[1::2]):
            pts = p.pts[a:b]
            if len(pts) < 2:
                continue
            if pts[-1, 0] < pts[0, 0]:
                pts = pts[::-1]
            back_tol = max(VECTOR_RESOLUTION_PT, 0.5 * p.width_pt)
            running = np.maximum.accumulate(pts[:, 0])
            back = running - pts[:, 0]
            if (back > back_tol).any():
                bad_pts = pts[back > back_tol]
                out.append(
                    Piece(
                        np.zeros(0),
                        np.zeros(0),
                        pts,
                        (
                            float(bad_pts[:, 0].min()),
                            float(pts[:, 1].min()),
                            float(running[back > back_tol].max()),
                            float(pts[:, 1].max()),
                        ),
                    )
                )
                continue
            keep = pts[:, 0] >= running - 1e-9
            out.append(Piece(pts[keep, 0], pts[keep, 1], pts))
    return out


def _color_distance(a: tuple[float, float, float], b: tuple[float, float, float]) -> float:
    return float(np.sqrt(sum((x - y) ** 2 for x, y in zip(a, b))))


def _vector_curve(
    i: int, c: CurveSpec, paths: list[pdf.StrokedPath], spec: ChartSpec, axes: PageAxes
) -> CurvePoints:
    field = f"spec.curves[{i}].pick"
    pick = c.pick
    if pick.color is not None:
        near = [(p, _color_distance(p.color, pick.color)) for p in paths]
        tol = pick.tolerance_for(jpeg=False)
        near = [(p, d) for p, d in near if d <= tol]
        if not near:
            raise ChartError(
                f"no line of colour {color_hex(pick.color)} on page {spec.page} (within "
                f"{tol:g} of it); the page's line colours are "
                f"{_colours(paths)}",
                field=f"{field}.color",
                curve=i,
            )
        if pick.point is None:  # the nearest colour present, not every similar one
            best = min(d for _, d in near)
            near = [(p, d) for p, d in near if d <= best + 1.0]
        candidates = [p for p, _ in near]
    else:
        candidates = paths
    if pick.point is not None and pick.color is None:
        # the nearest path of any colour decides the colour; then all paths of that colour
        nearest = _nearest_path(candidates, pick.point, POINT_RADIUS_PT)
        close = nearest is not None and _path_distance(nearest, pick.point) <= POINT_RADIUS_PT
        if nearest is None or not close or _straight(nearest):
            but = " but straight grid or axis lines" if close else ""
            raise ChartError(
                f"no curve within {POINT_RADIUS_PT:g} pt of the point "
                f"({pick.point[0]:.1f}, {pick.point[1]:.1f}){but}; click on the curve",
                field=f"{field}.point",
                curve=i,
                region=_around(pick.point, POINT_RADIUS_PT),
            )
        candidates = [p for p in paths if _color_distance(p.color, nearest.color) <= 1.0]
        color = nearest.color
    else:
        color = candidates[0].color if candidates else (0.0, 0.0, 0.0)
    width = float(np.median([p.width_pt for p in candidates])) if candidates else 1.0
    join = max(3.0 * width, 2.0)
    what = f"colour {color_hex(color)}"
    pieces = _vector_pieces(candidates, spec, axes)
    try:
        sel = select(
            pieces,
            point=pick.point,
            radius=POINT_RADIUS_PT,
            join=join,
            near=max(1.5 * width, 1.0),
            stretch=max(6.0 * width, 4.0),
            curve=i,
            what=what,
            field=field,
        )
    except NotAFunctionError as exc:
        raise ChartError(exc.message, field=exc.field, curve=i, region=exc.region) from None
    x, y = merge(sel.pieces)
    return _points(
        i, c, color_hex(color), "vector", x, y, axes, VECTOR_RESOLUTION_PT, marks=sel.marks
    )


def _colours(paths: list[pdf.StrokedPath]) -> str:
    found: dict[str, int] = {}
    for p in paths:
        h = color_hex(p.color)
        found[h] = found.get(h, 0) + 1
    listed = sorted(found, key=lambda h: -found[h])
    more = f" and {len(listed) - 12} more" if len(listed) > 12 else ""
    return (", ".join(listed[:12]) + more) if listed else "none (no stroked paths)"


def _path_distance(p: pdf.StrokedPath, point: tuple[float, float]) -> float:
    """Distance from a point to a polyline (its segments)."""
    a, b = p.pts[:-1], p.pts[1:]
    q = np.asarray(point, dtype=np.float64)
    ab = b - a
    ll = (ab * ab).sum(axis=1)
    t = np.clip(((q - a) * ab).sum(axis=1) / np.where(ll > 0, ll, 1.0), 0.0, 1.0)
    d = a + t[:, None] * ab - q
    return float(np.sqrt((d * d).sum(axis=1)).min()) if len(a) else float("inf")


def _straight(p: pdf.StrokedPath) -> bool:
    """True for a horizontal or vertical straight segment: a grid line, tick, spine or
    legend handle rather than a curve."""
    d = p.pts.max(axis=0) - p.pts.min(axis=0)
    return bool(min(d) <= 0.01 * max(max(d), 1e-9))


def _nearest_path(
    paths: list[pdf.StrokedPath], point: tuple[float, float], radius: float
) -> pdf.StrokedPath | None:
    """The path nearest the point; within ``radius``, a curve before a straight horizontal or
    vertical line (a grid line through the point)."""
    if not paths:
        return None
    dist = [_path_distance(p, point) for p in paths]
    return min(zip(paths, dist), key=lambda pd: (pd[1] > radius or _straight(pd[0]), pd[1]))[0]


# -- raster ------------------------------------------------------------------------------------


def _raster_curve(
    i: int,
    c: CurveSpec,
    img: NDArray[np.uint8],
    bg: FloatArray,
    valid: NDArray[np.bool_],
    scale: float,
    spec: ChartSpec,
    axes: PageAxes,
    *,
    jpeg: bool,
) -> CurvePoints:
    field = f"spec.curves[{i}].pick"
    pick = c.pick
    if pick.color is not None:
        color = np.array(pick.color, dtype=np.float64)
    else:
        assert pick.point is not None  # the spec has one or the other
        at_px = (pick.point[0] * scale, pick.point[1] * scale)
        sampled = raster.sample_color(img, at_px, bg, max(3.0, 1.5 * scale))
        if sampled is None:
            raise ChartError(
                f"no line at the point ({pick.point[0]:.1f}, {pick.point[1]:.1f}): only the "
                "page's background colour there",
                field=f"{field}.point",
                curve=i,
                region=_around(pick.point, 3.0 / scale * 3),
            )
        color = sampled
    what = f"colour {color_hex(color)}"
    try:
        weight = raster.match(img, color, bg, pick.tolerance_for(jpeg=jpeg))
    except ValueError:
        raise ChartError(
            f"{what} is the page's background colour ({color_hex(bg)})",
            field=f"{field}.color",
            curve=i,
        ) from None
    weight[~valid] = 0.0
    found = raster.blobs(weight, scale)
    line_px = found.line_px
    join = max(12.0, 4.0 * line_px) / scale
    near = max(3.0, 1.5 * line_px) / scale
    stretch = raster.stretch_px(line_px) / scale
    method: Literal["raster", "tracked"] = "raster"
    try:
        sel = select(
            found.pieces,
            point=pick.point,
            radius=max(8.0, 3.0 * line_px) / scale,
            join=join,
            near=near,
            stretch=stretch,
            curve=i,
            what=what,
            field=field if pick.point is not None else f"{field}.color",
        )
        x, y = merge(sel.pieces)
        marks = sel.marks
    except NotAFunctionError as exc:
        if pick.point is None:
            region = exc.region or (0.0, 0.0, 0.0, 0.0)
            a, b = round(region[0] * scale), round(region[2] * scale) - 1
            raise ChartError(
                f"{exc.message} (image columns {a}–{b}); pick it by a point on it, which "
                "follows one line",
                field=exc.field,
                curve=i,
                region=exc.region,
            ) from None
        at_px = (pick.point[0] * scale, pick.point[1] * scale)
        tracked = raster.track(
            weight, at_px, line_px, scale, max_gap_cols=int(max(15.0, 0.03 * img.shape[1]))
        )
        if tracked is None:
            raise ChartError(
                f"nothing of {what} to follow at the point", field=f"{field}.point", curve=i
            ) from None
        x, y, marks, method = tracked.x, tracked.y, 0, "tracked"
    cols = np.round(x * scale - 0.5).astype(np.int64)
    span = int(cols.max() - cols.min() + 1) if cols.size else 0
    missing = np.setdiff1d(np.arange(cols.min(), cols.max() + 1), cols) if cols.size else cols
    gaps = _gaps(missing, scale)
    pts = _points(
        i, c, color_hex(color), method, x, y, axes, 1.0 / scale, marks=marks,
        columns=span, without=int(missing.size), gaps=gaps,
    )  # fmt: skip
    return pts


def _around(p: tuple[float, float], r: float) -> tuple[float, float, float, float]:
    return (p[0] - r, p[1] - r, p[0] + r, p[1] + r)


def _gaps(missing: NDArray[np.int64], scale: float) -> tuple[tuple[float, float], ...]:
    """The three longest runs of consecutive missing columns, as page x ranges."""
    if missing.size == 0:
        return ()
    breaks = np.flatnonzero(np.diff(missing) > 1)
    firsts = np.concatenate([[0], breaks + 1])
    lasts = np.concatenate([breaks, [missing.size - 1]])
    runs = sorted(zip(missing[firsts], missing[lasts]), key=lambda r: r[0] - r[1])[:3]
    return tuple((float(a) / scale, float(b + 1) / scale) for a, b in sorted(runs))


def _points(
    i: int,
    c: CurveSpec,
    color: str,
    method: Literal["vector", "raster", "tracked"],
    x: FloatArray,
    y: FloatArray,
    axes: PageAxes,
    res_page: float,
    *,
    marks: int = 0,
    columns: int = 0,
    without: int = 0,
    gaps: tuple[tuple[float, float], ...] = (),
) -> CurvePoints:
    xy = np.stack([x, y], axis=1)
    xv, yv = axes.values(xy)
    x_si = axes.x.to_si(xv)
    q = axes.y.to_si(yv)
    res = axes.y.to_si(axes.y_step(xy, res_page))
    fixed = np.full(x.shape, c.fixed_si)
    command, dp = (x_si, fixed) if axes.x.quantity == "command" else (fixed, x_si)
    order = np.argsort(xv, kind="stable")  # x page order and x value order may differ
    return CurvePoints(
        index=i,
        color=color,
        method=method,
        page_xy=xy[order],
        x_axis=xv[order],
        y_axis=yv[order],
        command_pct=command[order],
        dp_pa=dp[order],
        q_m3_s=q[order],
        q_res_m3_s=res[order],
        columns=columns,
        columns_without_trace=without,
        gaps=gaps,
        marks=marks,
    )
