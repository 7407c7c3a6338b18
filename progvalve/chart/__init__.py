"""Catalogue charts as input: a datasheet's flow curves → a catalogue flow map.

Valve makers publish their flow curves as charts in PDF datasheets. This package reads such a
chart (docs/chart-digitising.md):

* :func:`chart_spec` reads what the chart shows — axes with two reference points each,
  linear or log, their units, and the curves, each held at a fixed Δp (or command) and picked
  by its colour or a point on it — from its JSON form;
* :func:`read_chart` finds the points of every curve on the page: a vector PDF's stroked paths
  exactly (pdfplumber), a scanned PDF page rendered (pypdfium2) or a PNG/JPEG (Pillow) traced
  by colour, column by column;
* :func:`chart_flowmap` resamples the curves onto a grid and validates it as an uploaded CSV
  would be (:func:`progvalve.flowmap.parse_flowmap_csv`), giving a :class:`~progvalve.FlowMap`.

Only numpy is imported with the package; pdfplumber, pypdfium2, Pillow and scipy are imported
by the functions that use them (``pip install progvalve[charts]``).
"""

from progvalve.chart.build import ChartMap, chart_flowmap
from progvalve.chart.read import ChartReading, CurvePoints, file_type, read_chart
from progvalve.chart.render import RenderedPage, render_chart_page
from progvalve.chart.spec import Axis, AxisRef, ChartSpec, CurveSpec, PageAxes, Pick, chart_spec
from progvalve.errors import ChartError

__all__ = [
    "Axis",
    "AxisRef",
    "ChartError",
    "ChartMap",
    "ChartReading",
    "ChartSpec",
    "CurvePoints",
    "CurveSpec",
    "PageAxes",
    "Pick",
    "RenderedPage",
    "chart_flowmap",
    "chart_spec",
    "file_type",
    "read_chart",
    "render_chart_page",
]
