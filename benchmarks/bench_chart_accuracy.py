"""How exactly a catalogue chart is read: the accuracy table of docs/chart-digitising.md.

Each case draws a vendor-style chart from the shipped map (:mod:`tests.chartmaker`: grid
lines, a framed legend over the plot, axis labels, a title, a note and a label in each curve's
colour), reads it with :func:`progvalve.chart.read_chart` and :func:`progvalve.chart.chart_flowmap`
(what ``POST /api/flowmaps/chart`` runs) and compares the map with the curves it was drawn
from: the error at every command from 5 to 100 % (every 1 %) on each curve, in % of
full-scale flow (the largest flow of the drawn curves), its maximum overall and at 45 % and
above (away from the cracking point, where the curves lie on top of each other), and its
root mean square. A chart of flow against Δp is compared at its four commands over the
map's Δp range. The time is the median wall time of the reading and the map (in this process,
not the service's reader process).

    python benchmarks/bench_chart_accuracy.py [--reps 3]

Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import io
import json
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from progvalve.chart import chart_flowmap, chart_spec, read_chart  # noqa: E402
from tests.chartmaker import (  # noqa: E402
    Chart,
    command_chart,
    command_errors_pct_fs,
    dp_chart,
    dp_errors_pct_fs,
)

DP_COMMANDS = (50.0, 65.0, 80.0, 100.0)


def scanned(png: Chart, dpi: float) -> Chart:
    """The PNG chart as a scanned PDF: the image on a page at its own resolution."""
    from PIL import Image

    buf = io.BytesIO()
    Image.open(io.BytesIO(png.data)).save(buf, format="PDF", resolution=dpi)
    spec = json.loads(json.dumps(png.spec))
    for ax in ("x", "y"):
        for r in spec[ax]["ref"]:
            r["at"] = [v * 72.0 / dpi for v in r["at"]]
    spec["dpi"] = dpi
    return Chart(buf.getvalue(), "pdf", spec, png.truth, (0, 0), None)


CASES: list[tuple[str, Callable[[], tuple[Chart, dict[str, Any]]], str]] = []


def case(label: str, kind: str = "command") -> Callable[[Callable[[], Any]], Callable[[], Any]]:
    def add(fn: Callable[[], Any]) -> Callable[[], Any]:
        CASES.append((label, fn, kind))
        return fn

    return add


def by_colour(chart: Chart) -> tuple[Chart, dict[str, Any]]:
    return chart, chart.spec


case("vector PDF")(lambda: by_colour(command_chart("pdf")))
case("PNG 150 dpi")(lambda: by_colour(command_chart("png", 150)))
case("PNG 100 dpi")(lambda: by_colour(command_chart("png", 100)))
case("PNG 72 dpi")(lambda: by_colour(command_chart("png", 72)))
case("JPEG 100 dpi, quality 90")(lambda: by_colour(command_chart("jpeg", 100, jpeg_quality=90)))
case("JPEG 100 dpi, quality 60")(lambda: by_colour(command_chart("jpeg", 100, jpeg_quality=60)))
case("PNG 100 dpi, turned 1.5°")(lambda: by_colour(command_chart("png", 100, rotate_deg=1.5)))
case("scanned PDF, 150 dpi image")(lambda: by_colour(scanned(command_chart("png", 150), 150.0)))
case("PNG 100 dpi, lines 0.75 pt")(lambda: by_colour(command_chart("png", 100, line_width=0.75)))
case("PNG 100 dpi, lines 3 pt")(lambda: by_colour(command_chart("png", 100, line_width=3.0)))
case("vector PDF, log flow axis")(lambda: by_colour(command_chart("pdf", log_y=True)))
case("PNG 100 dpi, log flow axis")(lambda: by_colour(command_chart("png", 100, log_y=True)))


def mono(fmt: str) -> tuple[Chart, dict[str, Any]]:
    chart = command_chart(fmt, 100, colors=("#000000",) * 4)  # type: ignore[arg-type]
    return chart, chart.by_point()


case("vector PDF, black curves, by point")(lambda: mono("pdf"))
case("PNG 100 dpi, black curves, by point")(lambda: mono("png"))


def dp(fmt: str, dpi: float, log: bool) -> tuple[Chart, dict[str, Any]]:
    chart = dp_chart(fmt, dpi, commands_pct=DP_COMMANDS, log=log)  # type: ignore[arg-type]
    return chart, chart.spec


case("flow vs Δp, log–log, vector PDF", "dp")(lambda: dp("pdf", 100, True))
case("flow vs Δp, log–log, PNG 150 dpi", "dp")(lambda: dp("png", 150, True))
case("flow vs Δp, log–log, PNG 100 dpi", "dp")(lambda: dp("png", 100, True))
case("flow vs Δp, log–log, PNG 72 dpi", "dp")(lambda: dp("png", 72, True))
case("flow vs Δp, linear, vector PDF", "dp")(lambda: dp("pdf", 100, False))


def run(reps: int) -> list[dict[str, Any]]:
    rows = []
    for label, make, kind in CASES:
        chart, raw = make()
        spec = chart_spec(raw)
        times = []
        for _ in range(reps):
            t0 = time.perf_counter()
            reading = read_chart(chart.data, spec)
            fm = chart_flowmap(reading, spec, name="bench").flowmap
            times.append(time.perf_counter() - t0)
        if kind == "dp":
            err = dp_errors_pct_fs(chart, fm, DP_COMMANDS)
            away = float("nan")
        else:
            err = command_errors_pct_fs(chart, fm)
            u = np.arange(5.0, 101.0)
            away = float(err[:, u >= 45.0].max())
        gaps = [c.columns_without_trace / c.columns for c in reading.curves if c.columns]
        rows.append(
            {
                "case": label,
                "mode": reading.mode,
                "max": float(err.max()),
                "away": away,
                "rms": float(np.sqrt((err**2).mean())),
                "gaps": max(gaps) if gaps else 0.0,
                "time_s": statistics.median(times),
            }
        )
        print(f"  {label}: max {err.max():.2f} % FS", file=sys.stderr)
    return rows


def table(rows: list[dict[str, Any]]) -> str:
    out = [
        "| chart | read as | max error | max at ≥ 45 % | rms | columns without trace | time |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        away = "—" if np.isnan(r["away"]) else f"{r['away']:.2f} %"
        gaps = "—" if r["mode"] == "vector" else f"{100 * r['gaps']:.1f} %"
        out.append(
            f"| {r['case']} | {r['mode']} | {r['max']:.2f} % | {away} | {r['rms']:.2f} % | "
            f"{gaps} | {1000 * r['time_s']:.0f} ms |"
        )
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args()
    print(table(run(args.reps)))


if __name__ == "__main__":
    main()
