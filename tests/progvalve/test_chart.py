"""Catalogue charts as input: spec, page-to-value map, vector and raster reading, the map
(docs/chart-digitising.md).

The charts are drawn by matplotlib from the shipped map (:mod:`tests.chartmaker`), so every
reading is compared with the curves it was drawn from.
"""

from __future__ import annotations

import io
import json
import math
import subprocess
import sys
from typing import Any

import numpy as np
import pytest
from numpy.testing import assert_allclose

from progvalve.chart import (
    PageAxes,
    chart_flowmap,
    chart_spec,
    file_type,
    read_chart,
    render_chart_page,
)
from progvalve.errors import ChartError
from progvalve.flowmap import FlowMap, parse_flowmap_csv
from progvalve.units import M3_S_PER_GPM, M3_S_PER_LPM, PA_PER_BAR, PA_PER_PSI
from tests.chartmaker import (
    Chart,
    command_chart,
    command_errors_pct_fs,
    dp_chart,
    dp_errors_pct_fs,
    loop_chart,
)


def digitise(chart: Chart, spec: dict[str, Any] | None = None) -> tuple[Any, FlowMap]:
    s = chart_spec(spec or chart.spec)
    reading = read_chart(chart.data, s)
    return reading, chart_flowmap(reading, s, name="chart").flowmap


def refused(chart: Chart, spec: dict[str, Any]) -> ChartError:
    with pytest.raises(ChartError) as info:
        digitise(chart, spec)
    return info.value


def with_curve(spec: dict[str, Any], k: int, **pick: Any) -> dict[str, Any]:
    curves = [dict(c) for c in spec["curves"]]
    curves[k] = {**curves[k], "pick": pick}
    return {**spec, "curves": curves}


@pytest.fixture(scope="module")
def pdf_chart() -> Chart:
    return command_chart("pdf")


@pytest.fixture(scope="module")
def png_chart() -> Chart:
    return command_chart("png", 100)


# -- the spec ----------------------------------------------------------------------------------


BASE: dict[str, Any] = {
    "x": {
        "quantity": "command",
        "unit": "pct",
        "ref": [{"at": [100, 400], "value": 10}, {"at": [500, 400], "value": 90}],
    },
    "y": {
        "quantity": "flow",
        "unit": "lpm",
        "ref": [{"at": [60, 350], "value": 10}, {"at": [60, 50], "value": 40}],
    },
    "curves": [
        {"fixed": {"quantity": "dp", "value": 14, "unit": "bar"}, "pick": {"color": "#f00"}}
    ],
}


def changed(path: str, value: Any) -> dict[str, Any]:
    """BASE with the value at a dotted path (``x.ref[1].value``) replaced."""
    spec: dict[str, Any] = json.loads(json.dumps(BASE))
    node: Any = spec
    keys = path.replace("]", "").replace("[", ".").split(".")
    for k in keys[:-1]:
        node = node[int(k)] if k.isdigit() else node[k]
    last = keys[-1]
    if value is DELETE:
        del node[last]
    elif last.isdigit():
        node[int(last)] = value
    else:
        node[last] = value
    return spec


DELETE = object()


@pytest.mark.parametrize(
    ("path", "value", "field", "match"),
    [
        ("x.ref[1].at", [100, 400], "spec.x.ref", "coincide"),
        ("x.ref[1].value", 10, "spec.x.ref[1].value", "equal"),
        ("y.scale", "log", "spec.y.ref", None),  # refs 10 and 40 on a log axis are fine
        ("x.unit", "volt", "spec.x.unit", "unknown unit"),
        ("x.unit", "ma", "spec.x.max_current_ma", "full-scale coil current"),
        ("x.quantity", "flow", "spec.x.quantity", "one of command, dp"),
        ("curves", [], "spec.curves", "at least one curve"),
        ("curves[0].pick", {}, "spec.curves[0].pick", "colour"),
        ("curves[0].pick.color", "red", "spec.curves[0].pick.color", "colour"),
        ("curves[0].fixed.value", math.nan, "spec.curves[0].fixed.value", "finite"),
        ("curves[0].fixed.value", 0, "spec.curves[0].fixed.value", "> 0"),
        ("curves[0].fixed.unit", "kpa", "spec.curves[0].fixed.unit", "unknown unit"),
        ("page", 0, "spec.page", "within"),
        ("dpi", 5000, "spec.dpi", "≤ 600"),
        ("mode", "magic", "spec.mode", "one of"),
        ("y.ref[0].at", [60, 1e300], "spec.y.ref[0].at[1]", "≤"),
        ("x.colour", 1, "spec.x.colour", "unknown field"),
    ],
)
def test_a_spec_that_cannot_work_is_refused_naming_the_field(
    path: str, value: Any, field: str, match: str | None
) -> None:
    spec = changed(path, value)
    if match is None:
        spec = changed("y.scale", "log")
        assert chart_spec(spec).y.scale == "log"
        return
    with pytest.raises(ChartError, match=match) as info:
        chart_spec(spec)
    assert info.value.field == field


def test_log_axes_need_positive_references_and_curves_their_own_values() -> None:
    spec = changed("y.scale", "log")
    spec["y"]["ref"][0]["value"] = 0
    with pytest.raises(ChartError, match="positive") as info:
        chart_spec(spec)
    assert info.value.field == "spec.y.ref[0].value"
    spec = json.loads(json.dumps(BASE))
    spec["curves"].append(json.loads(json.dumps(spec["curves"][0])))
    with pytest.raises(ChartError, match="both held at") as info:
        chart_spec(spec)
    assert info.value.field == "spec.curves[1].fixed.value" and info.value.curve == 1
    spec = changed("x.ref[1].at", [102, 100])  # along the y references' direction
    spec["y"]["ref"] = [{"at": [100, 400], "value": 0}, {"at": [101, 100], "value": 40}]
    with pytest.raises(ChartError, match="apart") as info:
        chart_spec(spec)


def test_units_are_converted_to_si_at_the_spec() -> None:
    spec = changed("x.unit", "ma")
    spec["x"]["max_current_ma"] = 800
    spec["curves"][0]["fixed"] = {"quantity": "dp", "value": 200, "unit": "psi"}
    s = chart_spec(spec)
    assert s.x.to_si(400.0) == pytest.approx(50.0)
    assert s.curves[0].fixed_si == pytest.approx(200 * PA_PER_PSI)
    s = chart_spec(changed("y.unit", "gpm"))
    assert s.y.to_si(1.0) == pytest.approx(M3_S_PER_GPM)


def test_the_page_map_is_affine_and_handles_rotated_and_skewed_pages() -> None:
    s = chart_spec(BASE)
    axes = s.axes()
    xv, yv = axes.values([[300, 400], [100, 50]])
    assert_allclose(xv, [50, 10])
    assert_allclose(yv, [5, 40])  # 10 at y = 350, 40 at y = 50: 0.1 per unit
    # the same chart turned by 3° about (300, 200) and sheared: the map follows
    a = math.radians(3.0)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    shear = np.array([[1.0, 0.04], [0.0, 1.0]])
    m = rot @ shear

    def turn(p: list[float]) -> list[float]:
        out: list[float] = (m @ (np.array(p) - [300.0, 200.0]) + [300.0, 200.0]).tolist()
        return out

    spec = json.loads(json.dumps(BASE))
    for ax in ("x", "y"):
        for r in spec[ax]["ref"]:
            r["at"] = turn(r["at"])
    turned = chart_spec(spec).axes()
    probe = [[150.0, 330.0], [470.0, 90.0], [300.0, 200.0]]
    want = axes.values(probe)
    got = turned.values([turn(p) for p in probe])
    assert_allclose(got[0], want[0], atol=1e-9)
    assert_allclose(got[1], want[1], atol=1e-9)
    # page() inverts values()
    back = turned.page(*got)
    assert_allclose(back, [turn(p) for p in probe], atol=1e-9)


def test_a_log_axis_reads_the_geometric_middle_halfway() -> None:
    spec = changed("y.scale", "log")
    spec["y"]["ref"] = [{"at": [60, 350], "value": 1}, {"at": [60, 50], "value": 100}]
    axes: PageAxes = chart_spec(spec).axes()
    _, yv = axes.values([[60, 200], [60, 125]])
    assert_allclose(yv, [10.0, 10**1.5])


def test_only_pdf_png_and_jpeg_files_are_taken() -> None:
    assert file_type(b"%PDF-1.7\n...") == "pdf"
    assert file_type(b"\x89PNG\r\n\x1a\n....") == "png"
    assert file_type(b"\xff\xd8\xff\xe0....") == "jpeg"
    with pytest.raises(ChartError, match="not a PDF, PNG or JPEG") as info:
        file_type(b"command_pct,dp_bar,q_lpm\n")
    assert info.value.field == "file"


def test_the_package_imports_numpy_only() -> None:
    code = (
        "import sys, progvalve.chart; "
        "bad = [m for m in ('pdfplumber', 'pypdfium2', 'PIL', 'scipy.ndimage', 'fastapi') "
        "if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


# -- vector PDFs --------------------------------------------------------------------------------


def test_a_vector_pdf_is_read_exactly(pdf_chart: Chart) -> None:
    reading, fm = digitise(pdf_chart)
    assert reading.mode == "vector" and reading.page_unit == "pt"
    assert [c.method for c in reading.curves] == ["vector"] * 4
    assert [c.color for c in reading.curves] == list(pdf_chart.colors)
    # every vertex of each path: the 21 points of the shipped curve
    assert all(c.page_xy.shape[0] == 21 for c in reading.curves)
    assert_allclose(reading.curves[2].x_axis, pdf_chart.truth.command_pct, atol=1e-6)
    assert_allclose(reading.curves[2].q_m3_s, pdf_chart.truth.q_m3_s[2], atol=1e-6 * M3_S_PER_LPM)
    err = command_errors_pct_fs(pdf_chart, fm)
    assert err.max() < 1e-4
    assert_allclose(fm.dp_pa, pdf_chart.truth.dp_pa)
    assert fm.cracking_pct.tolist() == [30.0] * 4


def test_vector_curves_picked_by_a_point_or_both(pdf_chart: Chart) -> None:
    for spec in (pdf_chart.by_point(), pdf_chart.by_point(with_color=True)):
        reading, fm = digitise(pdf_chart, spec)
        assert [c.color for c in reading.curves] == list(pdf_chart.colors)
        assert command_errors_pct_fs(pdf_chart, fm).max() < 1e-4


def test_a_colour_on_no_curve_is_refused_naming_the_curve_and_the_colours_there(
    pdf_chart: Chart, png_chart: Chart
) -> None:
    e = refused(pdf_chart, with_curve(pdf_chart.spec, 3, color="#00ffff"))
    assert e.field == "spec.curves[3].pick.color" and e.curve == 3
    assert "#00ffff" in e.message and "#d62728" in e.message
    e = refused(png_chart, with_curve(png_chart.spec, 1, color="#00ffff"))
    assert e.field == "spec.curves[1].pick.color" and e.curve == 1
    assert "no line of colour #00ffff" in e.message


def test_a_monochrome_vector_chart_is_read_by_points() -> None:
    mono = command_chart("pdf", colors=("#000000",) * 4)
    e = refused(mono, mono.spec)  # by colour alone: black is every curve (and the axes)
    assert e.curve == 0 and "more than one curve" in e.message and e.region is not None
    _, fm = digitise(mono, mono.by_point())
    assert command_errors_pct_fs(mono, fm).max() < 1e-4


def test_a_rotated_pdf_page_is_read_as_displayed(pdf_chart: Chart) -> None:
    import pypdfium2 as pdfium

    doc = pdfium.PdfDocument(pdf_chart.data)
    doc[0].set_rotation(90)
    buf = io.BytesIO()
    doc.save(buf)
    w, h = pdf_chart.page_size

    def turned(p: list[float]) -> list[float]:  # 90° clockwise: (x, y) → (h − y, x)
        return [h - p[1], p[0]]

    spec = json.loads(json.dumps(pdf_chart.spec))
    for ax in ("x", "y"):
        for r in spec[ax]["ref"]:
            r["at"] = turned(r["at"])
    rotated = Chart(buf.getvalue(), "pdf", spec, pdf_chart.truth, (h, w), None)
    reading, fm = digitise(rotated)
    assert reading.page_size == pytest.approx((h, w))
    assert command_errors_pct_fs(rotated, fm).max() < 1e-4


@pytest.mark.parametrize("fmt", ["pdf", "png"])
def test_a_curve_that_is_not_a_function_of_x_is_refused(fmt: str) -> None:
    chart, pg = loop_chart(fmt)  # type: ignore[arg-type]
    e = refused(chart, chart.spec)
    assert e.curve == 1 and "not a function of x" in e.message, e
    assert e.field == ("spec.curves[1].pick" if fmt == "pdf" else "spec.curves[1].pick.color")
    assert e.region is not None
    x0, x1 = pg(30, 0)[0], pg(100, 0)[0]
    assert x0 - 5 <= e.region[0] and e.region[2] <= x1 + 5, e.region
    assert e.region[2] - e.region[0] > 0.8 * (x1 - x0)  # the whole double stretch
    if fmt == "png":
        assert "image columns" in e.message


# -- rasters ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("fmt", "dpi", "extra", "floor_pct_fs"),
    [
        ("png", 150, {}, 1.0),
        ("png", 100, {}, 1.0),
        ("png", 72, {}, 1.5),
        ("jpeg", 100, {}, 1.5),
        ("png", 100, {"rotate_deg": 1.5}, 1.0),
    ],
)
def test_a_raster_chart_is_traced_within_its_floor(
    fmt: str, dpi: float, extra: dict[str, Any], floor_pct_fs: float
) -> None:
    chart = command_chart(fmt, dpi, **extra)  # type: ignore[arg-type]
    reading, fm = digitise(chart)
    assert reading.mode == "raster" and reading.page_unit == "px"
    assert [c.method for c in reading.curves] == ["raster"] * 4
    err = command_errors_pct_fs(chart, fm)
    assert err.max() < floor_pct_fs, err.max(axis=1)
    for c in reading.curves:
        assert c.columns > 0 and 0 <= c.columns_without_trace < 0.08 * c.columns


def test_a_scanned_pdf_is_rendered_and_traced(png_chart: Chart) -> None:
    """A PDF holding only an image (a scan) is read as a raster at the spec's dpi; the
    positions stay PDF points."""
    from PIL import Image

    im = Image.open(io.BytesIO(png_chart.data))
    buf = io.BytesIO()
    im.save(buf, format="PDF", resolution=100.0)  # one page, the image at 100 dpi
    spec = json.loads(json.dumps(png_chart.spec))
    for ax in ("x", "y"):
        for r in spec[ax]["ref"]:
            r["at"] = [v * 72.0 / 100.0 for v in r["at"]]
    spec["dpi"] = 100
    scan = Chart(buf.getvalue(), "pdf", spec, png_chart.truth, (0, 0), None)
    reading, fm = digitise(scan)
    assert reading.mode == "raster" and reading.page_unit == "pt" and reading.dpi == 100
    assert command_errors_pct_fs(scan, fm).max() < 1.5  # the image resampled once more


def test_raster_curves_picked_by_a_point(png_chart: Chart) -> None:
    reading, fm = digitise(png_chart, png_chart.by_point())
    assert [c.color for c in reading.curves] == list(png_chart.colors)
    assert command_errors_pct_fs(png_chart, fm).max() < 1.0


def test_a_colour_on_two_curves_needs_a_point_and_then_reads() -> None:
    same = command_chart("png", 100, colors=("#1f77b4", "#d62728", "#d62728", "#ff7f0e"))
    e = refused(same, same.spec)
    assert e.curve == 1 and "pick it by a point" in e.message
    _, fm = digitise(same, same.by_point(with_color=True))
    assert command_errors_pct_fs(same, fm).max() < 2.0


def test_a_monochrome_raster_is_followed_from_the_points() -> None:
    """Black curves on black axes: one blob; each curve is followed from its point. Where
    the curves meet near the cracking point the tracker cannot tell them apart."""
    mono = command_chart("png", 100, colors=("#000000",) * 4)
    e = refused(mono, mono.spec)
    assert "not a function of x" in e.message
    reading, fm = digitise(mono, mono.by_point())
    assert [c.method for c in reading.curves] == ["tracked"] * 4
    err = command_errors_pct_fs(mono, fm)
    u = np.arange(5.0, 101.0)
    assert err[:, u >= 45].max() < 1.0  # away from where the curves meet
    assert err.max() < 6.0


# -- flow against Δp, log axes -------------------------------------------------------------------


@pytest.mark.parametrize(("fmt", "log"), [("pdf", True), ("png", True), ("pdf", False)])
def test_a_flow_against_dp_chart_is_transposed_into_the_map(fmt: str, log: bool) -> None:
    commands = (50.0, 65.0, 80.0, 100.0)
    chart = dp_chart(fmt, 100, commands_pct=commands, log=log)  # type: ignore[arg-type]
    _, fm = digitise(chart)
    # the map's commands are the curves' commands and the cracking command (0 and 30 %)
    assert fm.command_pct.tolist() == [0.0, 30.0, *commands]
    assert fm.dp_pa.size == 12
    assert (fm.q_m3_s[:, :2] == 0.0).all()
    err = dp_errors_pct_fs(chart, fm, commands)
    assert err.max() < (0.5 if fmt == "pdf" else 1.0), err.max(axis=1)


def test_crossing_curves_are_refused_by_the_csv_validation_naming_the_curve() -> None:
    chart = dp_chart("pdf", commands_pct=(50.0, 65.0, 80.0, 100.0))
    spec = json.loads(json.dumps(chart.spec))
    spec["curves"][1]["fixed"]["value"] = 95  # the 65 % curve said to be at 95 %: it crosses
    e = refused(chart, spec)
    assert "flow decreases with command" in e.message
    assert e.curve in (1, 3)


def test_the_map_is_the_csv_it_was_validated_as(pdf_chart: Chart) -> None:
    s = chart_spec(pdf_chart.spec)
    cm = chart_flowmap(read_chart(pdf_chart.data, s), s, name="vendor", source_sha256="ab" * 32)
    again = parse_flowmap_csv(cm.csv, name="vendor")
    assert_allclose(again.q_m3_s, cm.flowmap.q_m3_s)
    assert cm.csv.splitlines()[1] == f"# Chart file SHA-256 {'ab' * 32}."
    assert cm.x_grid[0] == 0.0 and cm.x_grid[-1] == 100.0 and len(cm.x_grid) == 41


def test_units_of_the_chart_are_converted(pdf_chart: Chart) -> None:
    """The same chart read with its axes in mA and gpm and its curves in psi gives the same
    map in SI."""
    spec = json.loads(json.dumps(pdf_chart.spec))
    spec["x"]["unit"] = "ma"
    spec["x"]["max_current_ma"] = 800
    for r in spec["x"]["ref"]:
        r["value"] = r["value"] * 8.0  # 10 % → 80 mA
    spec["y"]["unit"] = "gpm"
    for r in spec["y"]["ref"]:
        r["value"] = r["value"] * M3_S_PER_LPM / M3_S_PER_GPM
    for c in spec["curves"]:
        c["fixed"] = {"quantity": "dp", "value": c["fixed"]["value"] * PA_PER_BAR / PA_PER_PSI,
                      "unit": "psi"}  # fmt: skip
    _, fm = digitise(pdf_chart, spec)
    assert_allclose(fm.dp_pa, pdf_chart.truth.dp_pa, rtol=1e-9)
    assert command_errors_pct_fs(pdf_chart, fm).max() < 1e-4


def test_a_page_off_the_chart_or_a_reference_off_the_page_is_refused(pdf_chart: Chart) -> None:
    spec = {**pdf_chart.spec, "page": 2}
    e = refused(pdf_chart, spec)
    assert e.field == "spec.page" and "1 page" in e.message
    spec = json.loads(json.dumps(pdf_chart.spec))
    spec["y"]["ref"][1]["at"] = [60.0, 5000.0]
    e = refused(pdf_chart, spec)
    assert e.field == "spec.y.ref[1].at" and "off the page" in e.message


def test_a_page_renders_for_the_browser_with_its_scale(pdf_chart: Chart, png_chart: Chart) -> None:
    from PIL import Image

    out = render_chart_page(pdf_chart.data, 1, 144.0)
    assert out.unit == "pt" and out.n_pages == 1 and out.scale == pytest.approx(2.0)
    im = Image.open(io.BytesIO(out.png))
    assert im.size == (math.ceil(out.width * 2), math.ceil(out.height * 2))
    out = render_chart_page(png_chart.data)
    assert out.unit == "px" and out.scale == 1.0 and out.file_type == "png"
    assert Image.open(io.BytesIO(out.png)).size == (out.width, out.height)
    with pytest.raises(ChartError, match="does not exist") as info:
        render_chart_page(pdf_chart.data, 3)
    assert info.value.field == "spec.page"
