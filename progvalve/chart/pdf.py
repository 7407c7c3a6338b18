"""PDF pages: their stroked vector paths (pdfplumber) and their rendering (pypdfium2).

Both libraries are imported inside the functions that need them (the ``charts`` extra).
Page positions are PDF points (1/72 in) from the top-left corner of the page as displayed
(its crop box, turned by the page's ``/Rotate``), y downwards: the same positions in the path
reader and in the rendering (docs/chart-digitising.md, §Page positions).
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from progvalve.errors import ChartError

__all__ = ["PdfPage", "StrokedPath", "pdf_page_count", "read_paths", "render_page"]

FloatArray = NDArray[np.float64]
BEZIER_STEPS = 16
"""Points per cubic Bézier segment when a curved path is flattened."""
MAX_PATH_POINTS = 2_000_000
"""Most path points read from one page."""


@dataclass(frozen=True)
class PdfPage:
    """Size of a page as displayed, in points, and the document's page count."""

    width_pt: float
    height_pt: float
    n_pages: int


@dataclass(frozen=True)
class StrokedPath:
    """One stroked subpath of a page: colour (RGB 0–255), line width (pt), points (n, 2)."""

    color: tuple[float, float, float]
    width_pt: float
    pts: FloatArray


def _out_of_memory(exc: BaseException) -> bool:
    """True if ``exc`` or what it wraps is a failed allocation (zlib says so in words)."""
    seen: BaseException | None = exc
    for _ in range(8):
        if seen is None:
            return False
        if isinstance(seen, MemoryError) or "allocate" in str(seen).lower():
            return True
        seen = seen.__cause__ or seen.__context__
    return False


def _open_error(exc: Exception) -> ChartError:
    """The refusal of a file a PDF library failed on; a failed allocation is a MemoryError
    (the caller's memory limit was reached, not a broken file)."""
    if _out_of_memory(exc):
        raise MemoryError(str(exc)) from exc
    return ChartError(f"not a readable PDF ({type(exc).__name__}: {exc})"[:300], field="file")


def _page_index(page: int, n_pages: int) -> int:
    if not 1 <= page <= n_pages:
        raise ChartError(
            f"page {page} does not exist: the PDF has {n_pages} page(s)", field="spec.page"
        )
    return page - 1


def pdf_page_count(data: bytes) -> int:
    """Number of pages of a PDF (pypdfium2)."""
    import pypdfium2 as pdfium

    try:
        doc = pdfium.PdfDocument(data)
    except Exception as exc:  # PdfiumError and friends: a broken or encrypted file
        raise _open_error(exc) from None
    try:
        return len(doc)
    finally:
        doc.close()


def _rgb(color: Any) -> tuple[float, float, float] | None:
    """A PDF colour (grey, RGB or CMYK components 0–1) as RGB 0–255; None for a pattern."""
    if color is None:
        return (0.0, 0.0, 0.0)  # the initial stroke colour is black
    if isinstance(color, int | float):
        color = (color,)
    if not isinstance(color, tuple | list) or not all(isinstance(c, int | float) for c in color):
        return None
    c = [min(1.0, max(0.0, float(v))) for v in color]
    if len(c) == 1:
        return (255.0 * c[0],) * 3
    if len(c) == 3:
        return (255.0 * c[0], 255.0 * c[1], 255.0 * c[2])
    if len(c) == 4:  # CMYK, naive conversion
        k = 1.0 - c[3]
        return (255.0 * (1.0 - c[0]) * k, 255.0 * (1.0 - c[1]) * k, 255.0 * (1.0 - c[2]) * k)
    return None


def _flatten(path: list[tuple[Any, ...]]) -> list[FloatArray]:
    """Subpaths of a pdfplumber path as polylines, Béziers sampled at BEZIER_STEPS points."""
    out: list[FloatArray] = []
    cur: list[tuple[float, float]] = []
    t = np.linspace(0.0, 1.0, BEZIER_STEPS + 1)[1:, None]
    for seg in path:
        op, pts = seg[0], [(float(p[0]), float(p[1])) for p in seg[1:]]
        if op == "m":
            if len(cur) > 1:
                out.append(np.array(cur))
            cur = [pts[0]]
        elif op == "l" and cur:
            cur.append(pts[0])
        elif op in ("c", "v", "y") and cur:
            p0 = np.array(cur[-1])
            if op == "c":
                p1, p2, p3 = (np.array(p) for p in pts[:3])
            elif op == "v":  # first control point at the current point
                p1, p2, p3 = p0, np.array(pts[0]), np.array(pts[1])
            else:  # "y": second control point at the end point
                p1, p2, p3 = np.array(pts[0]), np.array(pts[1]), np.array(pts[1])
            b = (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t**2 * p2 + t**3 * p3
            cur.extend(map(tuple, b))
        elif op == "h" and cur:
            cur.append(cur[0])
    if len(cur) > 1:
        out.append(np.array(cur))
    return out


def read_paths(data: bytes, page: int) -> tuple[PdfPage, list[StrokedPath]]:
    """The stroked subpaths of a PDF page (lines, curves and rectangles), with colours.

    Raises
    ------
    ChartError
        The file is not a readable PDF (``file``), or the page does not exist (``spec.page``).
    """
    import pdfplumber
    from pdfminer.pdfparser import PDFSyntaxError  # pdfplumber's parser

    try:
        doc = pdfplumber.open(io.BytesIO(data))
    except (PDFSyntaxError, ValueError, TypeError, KeyError, OSError) as exc:
        raise _open_error(exc) from None
    except Exception as exc:  # pdfminer raises many kinds for broken files
        raise _open_error(exc) from None
    with doc:
        n = len(doc.pages)
        pg = doc.pages[_page_index(page, n)]
        x0, top, x1, bottom = (float(v) for v in pg.bbox)  # as displayed: turned by /Rotate
        w, h = x1 - x0, bottom - top
        paths: list[StrokedPath] = []
        total = 0
        try:
            objects = [*pg.curves, *pg.lines, *pg.rects]
        except Exception as exc:  # a content stream pdfminer cannot parse
            raise _open_error(exc) from None
        for obj in objects:
            if not obj.get("stroke"):
                continue
            color = _rgb(obj.get("stroking_color"))
            if color is None:
                continue
            width = float(obj.get("linewidth") or 1.0)
            for poly in _flatten(list(obj.get("path") or [])):
                total += len(poly)
                if total > MAX_PATH_POINTS:
                    raise ChartError(
                        f"the page has more than {MAX_PATH_POINTS} path points; read it as a "
                        "raster ('mode': 'raster')",
                        field="spec.mode",
                    )
                pts = poly - np.array([x0, top])
                if np.isfinite(pts).all():
                    paths.append(StrokedPath(color, max(width, 0.1), pts))
        return PdfPage(w, h, n), paths


def render_page(
    data: bytes, page: int, dpi: float, max_pixels: int
) -> tuple[PdfPage, NDArray[np.uint8], float]:
    """A PDF page rendered as RGB pixels (h, w, 3) at ``dpi``; returns (page, pixels, scale)
    with ``scale`` the pixels per point.

    Raises
    ------
    ChartError
        Not a readable PDF, no such page, or more than ``max_pixels`` pixels at this dpi.
    """
    import pypdfium2 as pdfium

    try:
        doc = pdfium.PdfDocument(data)
    except Exception as exc:
        raise _open_error(exc) from None
    try:
        n = len(doc)
        pg = doc[_page_index(page, n)]
        w_pt, h_pt = (float(v) for v in pg.get_size())  # as displayed (rotation applied)
        scale = dpi / 72.0
        n_px = math.ceil(w_pt * scale) * math.ceil(h_pt * scale)
        if n_px > max_pixels:
            raise ChartError(
                f"page {page} at {dpi:g} dpi is {n_px} pixels, more than the limit of "
                f"{max_pixels}; lower the dpi",
                field="spec.dpi",
            )
        bitmap = pg.render(scale=scale, may_draw_forms=True)
        pixels = np.array(bitmap.to_numpy()[:, :, :3], dtype=np.uint8)
        mode = getattr(bitmap, "mode", "BGR")
        if str(mode).upper().startswith("BGR"):
            pixels = pixels[:, :, ::-1].copy()
        pg.close()
        return PdfPage(w_pt, h_pt, n), pixels, scale
    finally:
        doc.close()
