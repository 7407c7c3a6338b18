"""A chart page as a PNG for a browser, with the page size and scale to map clicks back.

The browser shows the PNG and turns a click at pixel (i, j) into the page position
(i / scale, j / scale): PDF points for a PDF page, image pixels for an image — the positions
a chart spec uses (docs/chart-digitising.md, §Page positions).
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from typing import Literal

import numpy as np

from progvalve.chart import pdf, raster
from progvalve.chart.read import DEFAULT_MAX_PIXELS, file_type
from progvalve.errors import ChartError

__all__ = ["MAX_PREVIEW_PIXELS", "RenderedPage", "render_chart_page"]

MAX_PREVIEW_PIXELS = 12_000_000
"""Largest preview sent to a browser; a larger page is scaled down."""


@dataclass(frozen=True)
class RenderedPage:
    """A page as PNG bytes; ``width``, ``height`` in page units, ``scale`` pixels per unit."""

    png: bytes
    width: float
    height: float
    unit: Literal["pt", "px"]
    scale: float
    n_pages: int
    file_type: Literal["pdf", "png", "jpeg"]


def render_chart_page(
    data: bytes,
    page: int = 1,
    dpi: float = 110.0,
    *,
    max_pixels: int = DEFAULT_MAX_PIXELS,
) -> RenderedPage:
    """The page ``page`` of a PDF rendered at ``dpi``, or an image as it is (scaled down to
    at most :data:`MAX_PREVIEW_PIXELS`), as PNG.

    Raises
    ------
    ChartError
        Not a PDF, PNG or JPEG, no such page, or too many pixels.
    """
    from PIL import Image

    kind = file_type(data)
    if not 36.0 <= dpi <= 300.0:
        raise ChartError(f"must be within 36–300, got {dpi:g}", field="dpi")
    if kind == "pdf":
        pg, img, scale = pdf.render_page(data, page, dpi, min(max_pixels, MAX_PREVIEW_PIXELS))
        width, height, n_pages = pg.width_pt, pg.height_pt, pg.n_pages
        unit: Literal["pt", "px"] = "pt"
    else:
        if page != 1:
            raise ChartError(f"an image has one page, not {page}", field="page")
        img, kind = raster.load_image(data, max_pixels)
        height, width = float(img.shape[0]), float(img.shape[1])
        n_pages, unit, scale = 1, "px", 1.0
        if img.shape[0] * img.shape[1] > MAX_PREVIEW_PIXELS:
            scale = float(np.sqrt(MAX_PREVIEW_PIXELS / (img.shape[0] * img.shape[1])))
    pic = Image.fromarray(img)
    if unit == "px" and scale < 1.0:
        size = (max(1, round(width * scale)), max(1, round(height * scale)))
        pic = pic.resize(size, Image.Resampling.LANCZOS)
        scale = size[0] / width
    out = io.BytesIO()
    pic.save(out, format="PNG", optimize=False, compress_level=6)
    return RenderedPage(out.getvalue(), width, height, unit, scale, n_pages, kind)
