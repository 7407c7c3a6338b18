"""From the pieces of one colour on a page to the trace of one curve.

A *piece* is one stroked subpath of a vector page or one connected blob of matching pixels of
a raster; the pieces of a colour hold the curve and often more (legend handles, labels, a
second curve). :func:`select` keeps the curve
(docs/chart-digitising.md, §Which line is the curve):

1. the seed: the piece nearest the pick point, or without one the piece spanning the most x;
2. pieces that continue it (an end within ``join`` of an end of the trace in x, and within
   ``near`` in y along the trace's slope) join it, best fit first, until none is left — a
   curve broken by a crossing line or a dash pattern is whole again;
3. pieces that overlap the trace in x are marks and are ignored — unless, without a pick point,
   one spans a quarter of the seed's width or more over a stretch: then the colour is on two
   curves and the curve is refused;
4. a seed that is not a function of x (several separated runs in one column over a stretch)
   is refused, naming the stretch.

Positions are page units throughout.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from progvalve.errors import ChartError

__all__ = ["NotAFunctionError", "Piece", "Selection", "merge", "select"]

FloatArray = NDArray[np.float64]
Region = tuple[float, float, float, float]


@dataclass(frozen=True, eq=False)
class Piece:
    """One piece of a colour on the page.

    ``x``, ``y``: the trace, x non-decreasing (for a piece that is a function of x); ``pts``
    (n, 2): points of the piece for the distance to a pick point; ``bad``: where the piece
    is not a function of x (None if it is one); ``fit``: how well it matches the colour.
    """

    x: FloatArray
    y: FloatArray
    pts: FloatArray
    bad: Region | None = None
    fit: float = 1.0
    """How well the piece matches the colour, 0–1 (a raster blob's mean pixel weight)."""

    @property
    def function(self) -> bool:
        return self.bad is None

    @property
    def x0(self) -> float:
        return float(self.pts[:, 0].min())

    @property
    def x1(self) -> float:
        return float(self.pts[:, 0].max())

    @property
    def extent(self) -> float:
        return self.x1 - self.x0

    def distance(self, point: tuple[float, float]) -> float:
        """Distance from ``point`` to the nearest point of the piece."""
        d = self.pts - np.asarray(point, dtype=np.float64)
        return float(np.sqrt((d * d).sum(axis=1)).min())


class NotAFunctionError(ChartError):
    """The seed piece is not a function of x (``region``: where)."""


@dataclass(frozen=True)
class Selection:
    """The pieces of the curve, in x order, and how many pieces were left as marks."""

    pieces: tuple[Piece, ...]
    marks: int


def _end_slope(p: Piece, left: bool, span: float) -> float:
    """dy/dx over the last ``span`` of x at one end of a piece (0 for a single point)."""
    if p.x.size < 2:
        return 0.0
    if left:
        sel = p.x <= p.x[0] + span
        xs, ys = p.x[sel], p.y[sel]
    else:
        sel = p.x >= p.x[-1] - span
        xs, ys = p.x[sel], p.y[sel]
    if xs.size < 2 or xs[-1] - xs[0] <= 0.0:
        xs, ys = p.x[[0, -1]], p.y[[0, -1]]
        if xs[1] - xs[0] <= 0.0:
            return 0.0
    return float((ys[-1] - ys[0]) / (xs[-1] - xs[0]))


def _continues(c: Piece, chosen: list[Piece], join: float, near: float) -> bool:
    """True if one end of ``c`` continues one end of a chosen piece: at most ``join`` apart in
    x, and in y within ``near`` of the chosen piece's end carried on along its slope."""
    if not c.function or c.x.size == 0:
        return False
    for p in chosen:
        gap = c.x[0] - p.x[-1]  # c to the right of p
        if -join <= gap <= join:
            slope = _end_slope(p, left=False, span=4 * join)
            if abs(c.y[0] - (p.y[-1] + slope * gap)) <= near + abs(slope * gap):
                return True
        gap = p.x[0] - c.x[-1]  # c to the left of p
        if -join <= gap <= join:
            slope = _end_slope(p, left=True, span=4 * join)
            if abs(c.y[-1] - (p.y[0] - slope * gap)) <= near + abs(slope * gap):
                return True
    return False


def _overlap(c: Piece, chosen: list[Piece]) -> tuple[float, float, float]:
    """Length of the x-overlap of ``c`` with the chosen pieces, and where it starts and ends."""
    total, lo, hi = 0.0, np.inf, -np.inf
    for p in chosen:
        a, b = max(c.x0, p.x0), min(c.x1, p.x1)
        if b > a:
            total += b - a
            lo, hi = min(lo, a), max(hi, b)
    return total, float(lo), float(hi)


def select(
    pieces: list[Piece],
    *,
    point: tuple[float, float] | None,
    radius: float,
    join: float,
    near: float,
    stretch: float,
    curve: int,
    what: str,
    field: str,
) -> Selection:
    """The pieces of one curve among the pieces of its colour (see the module docstring).

    Parameters
    ----------
    pieces:
        The pieces of the curve's colour.
    point:
        The pick point, or None (pick by colour only).
    radius:
        Largest distance from the pick point to the curve.
    join:
        Largest gap in x between two pieces of one curve (also the overlap in x ignored).
    near:
        Largest step in y where one piece continues another (beyond the slope's).
    stretch:
        Overlap in x from which a second large piece of the colour is a second curve.
    curve, what, field:
        Index of the curve, e.g. ``"colour #d62728"``, and the spec field of its pick, for
        the errors.

    Raises
    ------
    ChartError
        Nothing of the colour on the page, nothing near the point, or the colour on several
        curves; :class:`NotAFunctionError` if the seed is not a function of x.
    """
    if not pieces:
        raise ChartError(f"no line of {what} on the page", field=field, curve=curve)
    if point is not None:
        dist = [p.distance(point) for p in pieces]
        k = int(np.argmin(dist))
        if dist[k] > radius:
            raise ChartError(
                f"no line of {what} within {radius:.3g} of the point "
                f"({point[0]:.1f}, {point[1]:.1f}); the nearest is {dist[k]:.3g} away",
                field=field,
                curve=curve,
                region=(point[0] - radius, point[1] - radius, point[0] + radius, point[1] + radius),
            )
    else:
        k = int(np.argmax([p.extent for p in pieces]))
    seed = pieces[k]
    if seed.bad is not None:
        raise NotAFunctionError(
            f"the curve picked by {what} is not a function of x: it has several separated "
            f"runs over x = {seed.bad[0]:.1f}–{seed.bad[2]:.1f} on the page",
            field=field,
            curve=curve,
            region=seed.bad,
        )
    chosen = [seed]
    # best first: the piece that fits the colour best over the longest stretch joins first,
    # so where two lines touch, the curve's own pieces are taken before the other line's
    rest = sorted(
        (p for i, p in enumerate(pieces) if i != k), key=lambda p: -(p.extent + 1e-9) * p.fit
    )
    while True:
        for c in rest:
            ov, lo, hi = _overlap(c, chosen)
            if ov > join:
                if point is None and c.extent >= 0.25 * seed.extent and ov >= stretch:
                    ys = np.concatenate([p.pts[:, 1] for p in (c, *chosen)])
                    raise ChartError(
                        f"{what} is on more than one curve over x = {lo:.1f}–{hi:.1f} on the "
                        "page; pick this curve by a point on it as well",
                        field=field,
                        curve=curve,
                        region=(lo, float(ys.min()), hi, float(ys.max())),
                    )
                continue
            if _continues(c, chosen, join, near):
                chosen.append(c)
                rest.remove(c)
                break
        else:
            break
    return Selection(tuple(sorted(chosen, key=lambda p: p.x0)), len(rest))


def merge(pieces: tuple[Piece, ...]) -> tuple[FloatArray, FloatArray]:
    """One trace (x non-decreasing) from pieces in x order; where two overlap a little, the
    points of the later one inside the earlier one's x range are dropped."""
    xs: list[FloatArray] = []
    ys: list[FloatArray] = []
    end = -np.inf
    for p in pieces:
        keep = p.x > end
        xs.append(p.x[keep])
        ys.append(p.y[keep])
        if keep.any():
            end = float(p.x[keep][-1])
    return np.concatenate(xs), np.concatenate(ys)
