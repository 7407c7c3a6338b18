"""Raster charts: PNG and JPEG images (Pillow), and rendered PDF pages, traced by colour.

A pixel p belongs to a curve of colour C on a background B when it is a blend of the two
(anti-aliasing, a faded scan): with α = (p − B)·(C − B)/|C − B|², the distance of p from
B + α(C − B) is at most α times the tolerance and α ≥ :data:`ALPHA_MIN` (a faint blend is
close to every light colour, so it must lie closer to the line); α is the pixel's weight
(docs/chart-digitising.md, §Raster charts). The matching pixels fall into connected blobs
(the pieces of :mod:`progvalve.chart.trace`); in each column a blob's runs of pixels separated
by no more than a line width are one run, whose weighted centre is the curve's y there.

Pillow and scipy are imported inside the functions that use them.
"""

from __future__ import annotations

import io
import itertools
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from progvalve.chart.trace import Piece
from progvalve.errors import ChartError

__all__ = [
    "ALPHA_MIN",
    "Blobs",
    "background",
    "blobs",
    "load_image",
    "match",
    "sample_color",
    "track",
]

FloatArray = NDArray[np.float64]
ALPHA_MIN = 0.3
"""Smallest blend weight of a pixel counted as the curve's."""
MAX_DISTANCE_POINTS = 4000
"""Pixels of a blob kept for the distance to a pick point."""


def load_image(data: bytes, max_pixels: int) -> tuple[NDArray[np.uint8], Literal["png", "jpeg"]]:
    """RGB pixels (h, w, 3) of a PNG or JPEG, turned upright by its EXIF orientation, and its
    format (``png`` or ``jpeg``); transparency is composed on white.

    Raises
    ------
    ChartError
        Not a readable PNG or JPEG, or more than ``max_pixels`` pixels (``file``).
    """
    from PIL import Image, ImageOps, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data), formats=["PNG", "JPEG"]) as im:
            w, h = im.size
            if w * h > max_pixels:
                raise ChartError(
                    f"the image is {w}×{h} = {w * h} pixels, more than the limit of {max_pixels}",
                    field="file",
                )
            fmt: Literal["png", "jpeg"] = "png" if im.format == "PNG" else "jpeg"
            im.load()
            upright = ImageOps.exif_transpose(im) or im
            if upright.mode in ("RGBA", "LA", "PA") or (
                upright.mode == "P" and "transparency" in upright.info
            ):
                rgba = upright.convert("RGBA")
                white = Image.new("RGBA", rgba.size, (255, 255, 255, 255))
                rgb = Image.alpha_composite(white, rgba).convert("RGB")
            else:
                rgb = upright.convert("RGB")
            return np.asarray(rgb, dtype=np.uint8).copy(), fmt
    except ChartError:
        raise
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as exc:
        raise ChartError(f"not a readable PNG or JPEG ({exc})"[:300], field="file") from None
    except Image.DecompressionBombError as exc:
        raise ChartError(str(exc)[:300], field="file") from None


def background(img: NDArray[np.uint8]) -> FloatArray:
    """The page colour: the most frequent colour (on a 16-level grid per channel), averaged."""
    sub = img[:: max(1, img.shape[0] // 400), :: max(1, img.shape[1] // 400)].reshape(-1, 3)
    keys = (sub[:, 0] >> 4).astype(np.int32) * 256 + (sub[:, 1] >> 4) * 16 + (sub[:, 2] >> 4)
    mode = np.bincount(keys).argmax()
    out: FloatArray = sub[keys == mode].astype(np.float64).mean(axis=0)
    return out


def match(
    img: NDArray[np.uint8], color: FloatArray, bg: FloatArray, tol: float
) -> NDArray[np.float32]:
    """Weight of each pixel as a blend of ``color`` over ``bg`` (0 where it is none), (h, w):
    its α times how well it fits the blend, 1 − (distance / reach)², at least 0.05.

    Raises
    ------
    ChartError
        (without a field; the caller adds it) if the colour is the background's.
    """
    d = (color - bg).astype(np.float32)
    dd = float(d @ d)
    if dd < 30.0**2:
        raise ValueError("the colour is the page's background colour")
    out = np.zeros(img.shape[:2], dtype=np.float32)
    step = max(1, 4_000_000 // max(1, img.shape[1]))
    b = bg.astype(np.float32)
    for r0 in range(0, img.shape[0], step):
        p = img[r0 : r0 + step].astype(np.float32) - b
        alpha = (p @ d) / dd
        resid = p - alpha[..., None] * d
        reach = tol * np.clip(alpha, 0.0, 1.0)  # a faint blend must be closer to the line
        r2 = np.einsum("...k,...k->...", resid, resid)
        ok = (r2 <= reach * reach) & (alpha >= ALPHA_MIN) & (alpha <= 1.6)
        # the weight: how much of the pixel is the line, and how well it matches the colour
        fit = 1.0 - r2 / np.maximum(reach * reach, 1e-6)
        out[r0 : r0 + step] = np.where(ok, np.minimum(alpha, 1.0) * np.maximum(fit, 0.05), 0.0)
    return out


def sample_color(
    img: NDArray[np.uint8], at_px: tuple[float, float], bg: FloatArray, radius_px: float
) -> FloatArray | None:
    """The colour of the line at a pixel position: of the pixels within ``radius_px``, the
    one farthest from the background (None if none differs from it by 40 or more)."""
    h, w = img.shape[:2]
    x, y = at_px
    r = max(1.0, radius_px)
    c0, c1 = max(0, int(x - r)), min(w, int(x + r) + 1)
    r0, r1 = max(0, int(y - r)), min(h, int(y + r) + 1)
    if c0 >= c1 or r0 >= r1:
        return None
    win = img[r0:r1, c0:c1].astype(np.float64)
    yy, xx = np.mgrid[r0:r1, c0:c1]
    inside = (xx + 0.5 - x) ** 2 + (yy + 0.5 - y) ** 2 <= r * r
    dist = np.sqrt(((win - bg) ** 2).sum(axis=2))
    dist[~inside] = -1.0
    k = np.unravel_index(int(np.argmax(dist)), dist.shape)
    if dist[k] < 40.0:
        return None
    out: FloatArray = win[k]
    return out


@dataclass(frozen=True)
class Blobs:
    """The pieces of a colour on a raster, in page units, and the line width (pixels)."""

    pieces: list[Piece]
    line_px: float


def _runs(
    mask: NDArray[np.bool_], weight: NDArray[np.float32], gap_px: float
) -> tuple[NDArray[np.int64], FloatArray, FloatArray, NDArray[np.int64], NDArray[np.int64]]:
    """Runs of ``mask`` down each column, runs at most ``gap_px`` apart merged: per run its
    column, weighted centre row (pixel centres at +0.5), total weight, first and last row."""
    h = mask.shape[0]
    m = np.ascontiguousarray(mask.T)  # (w, h): one row per column
    pad = np.zeros((m.shape[0], 1), dtype=np.int8)
    d = np.diff(np.concatenate([pad, m.view(np.int8), pad], axis=1), axis=1)
    cs, rs = np.nonzero(d == 1)  # run starts (column, row), sorted by column then row
    _, re_ = np.nonzero(d == -1)  # run ends (exclusive), in the same order
    del d
    if cs.size == 0:
        empty = np.zeros(0)
        return cs, empty, empty, cs, cs
    # sums of w and w·row over each run [start, end) of the flattened columns
    wt = np.append(np.ascontiguousarray(weight.T).ravel(), np.float32(0.0))
    idx = np.empty(2 * cs.size, dtype=np.int64)
    idx[0::2] = cs * h + rs
    idx[1::2] = cs * h + re_
    sw = np.add.reduceat(wt, idx, dtype=np.float64)[0::2]
    rows = np.tile(np.arange(h, dtype=np.float32) + np.float32(0.5), m.shape[0])
    swr = np.add.reduceat(np.append(wt[:-1] * rows, np.float32(0.0)), idx, dtype=np.float64)
    swr = swr[0::2]
    new = np.ones(cs.size, dtype=bool)
    new[1:] = (cs[1:] != cs[:-1]) | (rs[1:] - re_[:-1] > gap_px)
    starts = np.flatnonzero(new)
    col = cs[starts]
    tot = np.add.reduceat(sw, starts)
    centre = np.add.reduceat(swr, starts) / np.maximum(tot, 1e-12)
    first = rs[starts]
    last = np.maximum.reduceat(re_, starts) - 1
    return col, centre, tot, first, last


def _stretches(cols: NDArray[np.int64], min_len: int) -> list[tuple[int, int]]:
    """Runs of consecutive column numbers at least ``min_len`` long, as (first, last)."""
    if cols.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(cols) > 1)
    firsts = np.concatenate([[0], breaks + 1])
    lasts = np.concatenate([breaks, [cols.size - 1]])
    return [
        (int(cols[a]), int(cols[b]))
        for a, b in zip(firsts, lasts)
        if cols[b] - cols[a] + 1 >= min_len
    ]


def blobs(weight: NDArray[np.float32], scale: float, min_pixels: int = 4) -> Blobs:
    """The connected blobs of matching pixels as pieces (page units = pixels / ``scale``).

    A blob whose columns hold several runs (further apart than a line width) over at least
    :func:`stretch_px` consecutive columns is not a function of x; its ``bad`` region says
    where. Columns of a shorter such stretch are left out of the trace, and so are columns
    whose run is much taller than a line of the local slope (a label touching the curve); a
    trace that jumps further than a line can is cut into pieces there.
    """
    from scipy import ndimage

    mask = weight > 0.0
    labels, n = ndimage.label(mask, structure=np.ones((3, 3), dtype=bool))
    if n == 0:
        return Blobs([], 1.0)
    # line width: the median run height of the colour (steep parts are few), on at most
    # about 1000 columns
    every = max(1, mask.shape[1] // 1000)
    _, _, _, first, last = _runs(mask[:, ::every], weight[:, ::every], 1.0)
    line_px = float(max(1.0, np.median(last - first + 1))) if first.size else 1.0
    gap = max(2.0, 1.5 * line_px)
    min_stretch = stretch_px(line_px)
    pieces: list[Piece] = []
    for k, sl in enumerate(ndimage.find_objects(labels), start=1):
        if sl is None:
            continue
        sub = labels[sl] == k
        if int(sub.sum()) < min_pixels:
            continue
        r_off, c_off = sl[0].start, sl[1].start
        col, centre, tot, first, last = _runs(
            sub, np.where(sub, weight[sl], 0.0).astype(np.float32), gap
        )
        counts = np.bincount(col)
        multi = np.flatnonzero(counts >= 2)
        bad_stretches = _stretches(multi, min_stretch)
        yy, xx = np.nonzero(sub)
        keep = np.linspace(0, yy.size - 1, min(yy.size, MAX_DISTANCE_POINTS)).astype(np.int64)
        pts = np.stack([xx[keep] + c_off + 0.5, yy[keep] + r_off + 0.5], axis=1) / scale
        if bad_stretches:
            a, b = max(bad_stretches, key=lambda s: s[1] - s[0])
            rows = yy[(xx >= a) & (xx <= b)]
            bad = (
                float(a + c_off) / scale,
                float(rows.min() + r_off) / scale,
                float(b + c_off + 1) / scale,
                float(rows.max() + r_off + 1) / scale,
            )
            pieces.append(Piece(np.zeros(0), np.zeros(0), pts, bad))
            continue
        single = counts[col] == 1
        c1, y1 = col[single], centre[single]
        fit = (tot / (last - first + 1))[single]  # mean weight of the column's run
        tall = _too_tall((last - first + 1)[single], line_px)
        c1, y1, fit = c1[~tall], y1[~tall], fit[~tall]
        for part in _jumps(c1, y1, line_px):
            x = (c1[part] + c_off + 0.5) / scale
            y = (y1[part] + r_off) / scale
            if x.size:
                pieces.append(Piece(x, y, np.stack([x, y], axis=1), fit=float(fit[part].mean())))
    return Blobs(pieces, line_px)


def _jumps(col: NDArray[np.int64], centre: FloatArray, line_px: float) -> list[slice]:
    """A blob's trace cut where it jumps further than a line of its slope can: two lines of
    near colours touching (a JPEG's smeared colours bridge them) are two pieces."""
    if col.size < 2:
        return [slice(0, col.size)]
    dc = np.diff(col).astype(np.float64)
    dy = np.abs(np.diff(centre))
    slope = float(np.median(dy / dc))
    limit = max(4.0, 3.0 * line_px) + 2.0 * slope * dc
    cuts = (np.flatnonzero(dy > limit) + 1).tolist()
    bounds = [0, *cuts, col.size]
    return [slice(a, b) for a, b in itertools.pairwise(bounds)]


def _too_tall(height: NDArray[np.int64] | FloatArray, line_px: float) -> NDArray[np.bool_]:
    """Columns whose run is taller than those around it by more than a line width: a label or
    a mark of the same colour touching the curve there (its centre would be off the line).
    The run height of a line changes smoothly with its slope, so a low quantile (30 %) of the
    heights over 31 columns is about what the column should have, even beside a label."""
    k = 31
    if height.size < k:
        return np.zeros(height.size, dtype=bool)
    pad = np.pad(height.astype(np.float64), k // 2, mode="edge")
    local = np.percentile(np.lib.stride_tricks.sliding_window_view(pad, k), 30.0, axis=1)
    out: NDArray[np.bool_] = height > local + max(2.0, line_px)
    return out


def stretch_px(line_px: float) -> int:
    """Consecutive columns with several runs from which a blob is not a function of x."""
    return int(max(8.0, 4.0 * line_px))


def track(
    weight: NDArray[np.float32],
    start_px: tuple[float, float],
    line_px: float,
    scale: float,
    max_gap_cols: int,
) -> Piece | None:
    """Follow a line column by column from a pixel position, left and right.

    In each column the run nearest the position predicted from the last columns (slope over
    the last few traced columns) is taken if it is within reach; runs much taller than a line
    of that slope (a vertical line of the same colour) are passed over. The trace ends after
    ``max_gap_cols`` columns without a run. None if nothing is within reach of the start.
    """
    mask = weight > 0.0
    col, centre, _, first, last = _runs(mask, weight, max(2.0, 1.5 * line_px))
    if col.size == 0:
        return None
    order = np.argsort(col, kind="stable")
    col, centre, first, last = col[order], centre[order], first[order], last[order]
    bounds = np.searchsorted(col, np.arange(weight.shape[1] + 1))
    reach = max(3.0, 2.0 * line_px)

    def runs_at(c: int) -> tuple[FloatArray, FloatArray]:
        a, b = bounds[c], bounds[c + 1]
        return centre[a:b], (last[a:b] - first[a:b] + 1).astype(np.float64)

    c0 = int(min(max(start_px[0], 0), weight.shape[1] - 1))
    ys, hs = runs_at(c0)
    if ys.size == 0 or np.abs(ys - start_px[1]).min() > 2 * reach:
        return None
    y0 = float(ys[np.argmin(np.abs(ys - start_px[1]))])
    traced: dict[int, float] = {c0: y0}
    heights: dict[int, float] = {c0: float(hs[np.argmin(np.abs(ys - start_px[1]))])}
    for step in (1, -1):
        hist = [(c0, y0)]
        c, missed = c0 + step, 0
        while 0 <= c < weight.shape[1] and missed < max_gap_cols:
            (ca, ya), (cb, yb) = hist[max(0, len(hist) - 6)], hist[-1]
            slope = (yb - ya) / (cb - ca) if cb != ca else 0.0
            pred = yb + slope * (c - cb)
            ys, hs = runs_at(c)
            ok = (np.abs(ys - pred) <= reach + abs(slope) * abs(c - cb)) & (
                hs <= 3.0 * line_px + 2.0 * abs(slope) + 2.0
            )
            if ok.any():
                k = int(np.argmin(np.where(ok, np.abs(ys - pred), np.inf)))
                traced[c] = float(ys[k])
                heights[c] = float(hs[k])
                hist.append((c, float(ys[k])))
                missed = 0
            else:
                missed += 1
            c += step
    cols = np.array(sorted(traced), dtype=np.int64)
    ok = ~_too_tall(np.array([heights[int(c)] for c in cols]), line_px)
    x = (cols[ok] + 0.5) / scale
    y = np.array([traced[int(c)] for c in cols[ok]]) / scale
    return Piece(x, y, np.stack([x, y], axis=1))
