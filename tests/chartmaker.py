"""Vendor-style catalogue charts drawn from a known flow map, for the chart digitiser's tests
and its accuracy benchmark.

:func:`command_chart` draws flow against command at a few pressure drops of the shipped map
(grid lines, minor grid, a framed legend over the plot, axis labels, a title, a note in the
plot and a label in each curve's colour beside it) with matplotlib, as a vector PDF or a
PNG/JPEG at a given dpi, optionally turned by a small angle as a crooked scan would be.
:func:`dp_chart` draws flow against Δp at a few commands, on log axes if asked. Each returns
the file, a chart spec whose reference points and pick points are where matplotlib put them
on the page, and the map the curves were drawn from (the truth to compare with).
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass, field
from typing import Any, Literal

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from progvalve.flowmap import FlowMap, load_default_flowmap
from progvalve.units import M3_S_PER_LPM, PA_PER_BAR

COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b")
DPS_BAR = (3.5, 7.0, 14.0, 28.0)
"""The four pressure drops of the floor charts (curves of the shipped map)."""
Format = Literal["pdf", "png", "jpeg"]


@dataclass
class Chart:
    """A drawn chart: the file, a spec that reads it, and the truth."""

    data: bytes
    fmt: Format
    spec: dict[str, Any]
    truth: FlowMap
    page_size: tuple[float, float]
    to_page: Any = field(repr=False)
    """(x values, y values) → page positions (n, 2)."""
    colors: tuple[str, ...] = ()
    pick_points: list[list[float]] = field(default_factory=list)
    """A page position on each curve (at 80 % command), for picks by point."""

    def by_point(self, with_color: bool = False) -> dict[str, Any]:
        """The spec with every curve picked by its point (and colour, if asked)."""
        spec = {**self.spec, "curves": [dict(c) for c in self.spec["curves"]]}
        for c, p in zip(spec["curves"], self.pick_points):
            c["pick"] = {"point": p, **({"color": c["pick"]["color"]} if with_color else {})}
        return spec


def _subset(fm: FlowMap, dps_bar: tuple[float, ...]) -> FlowMap:
    idx = [int(np.argmin(np.abs(fm.dp_pa / PA_PER_BAR - d))) for d in dps_bar]
    return FlowMap(
        name="truth", command_pct=fm.command_pct, dp_pa=fm.dp_pa[idx], q_m3_s=fm.q_m3_s[idx]
    )


def _save(
    fig: Figure, fmt: Format, dpi: float, rotate_deg: float, jpeg_quality: int
) -> tuple[bytes, float, Any]:
    """The figure's file, its page units per inch, and a map display → page positions."""
    w_in, h_in = fig.get_size_inches()
    buf = io.BytesIO()
    if fmt == "pdf":
        fig.savefig(buf, format="pdf")
        unit = 72.0
    else:
        fig.savefig(buf, format="png", dpi=dpi)
        unit = dpi
    fig_dpi = fig.dpi
    height = h_in * unit
    width = w_in * unit
    angle = math.radians(rotate_deg)
    cx, cy = width / 2.0, height / 2.0

    def to_page(display: np.ndarray) -> np.ndarray:
        d = np.asarray(display, dtype=np.float64).reshape(-1, 2)
        x = d[:, 0] / fig_dpi * unit
        y = height - d[:, 1] / fig_dpi * unit
        if angle:  # PIL turns counter-clockwise on the screen: y is down
            dx, dy = x - cx, y - cy
            x = cx + dx * math.cos(angle) + dy * math.sin(angle)
            y = cy - dx * math.sin(angle) + dy * math.cos(angle)
        return np.stack([x, y], axis=1)

    data = buf.getvalue()
    if fmt != "pdf" and (angle or fmt == "jpeg"):
        from PIL import Image

        im = Image.open(io.BytesIO(data)).convert("RGB")
        if angle:
            im = im.rotate(rotate_deg, resample=Image.Resampling.BICUBIC, fillcolor="white")
        out = io.BytesIO()
        if fmt == "jpeg":
            im.save(out, format="JPEG", quality=jpeg_quality)
        else:
            im.save(out, format="PNG")
        data = out.getvalue()
    plt.close(fig)
    return data, unit, to_page


def command_chart(
    fmt: Format = "pdf",
    dpi: float = 100.0,
    *,
    dps_bar: tuple[float, ...] = DPS_BAR,
    rotate_deg: float = 0.0,
    jpeg_quality: int = 90,
    line_width: float = 1.5,
    log_y: bool = False,
    colors: tuple[str, ...] = COLORS,
) -> Chart:
    """Flow against command at ``dps_bar`` of the shipped map, vendor style (``colors``: of
    the curves; all ``#000000`` for a monochrome sheet)."""
    truth = _subset(load_default_flowmap(), dps_bar)
    fig, ax = plt.subplots(figsize=(6.5, 4.6))
    q_lpm = truth.q_m3_s / M3_S_PER_LPM
    top = 10.0 * math.ceil(q_lpm.max() / 10.0 + 0.5)
    for i, d in enumerate(dps_bar):
        x, y = truth.command_pct, q_lpm[i]
        if log_y:
            x, y = x[y > 0], y[y > 0]
        ax.plot(x, y, color=colors[i], lw=line_width, label=f"Δp = {d:g} bar")
        ax.text(
            101.0 if not log_y else 96.0, y[-1], f"{d:g} bar", color=colors[i], fontsize=7,
            va="center", clip_on=False,
        )  # fmt: skip
    ax.set_xlim(0.0, 100.0)
    if log_y:
        ax.set_yscale("log")
        ax.set_ylim(0.3, top)
    else:
        ax.set_ylim(0.0, top)
    ax.set_xticks(np.arange(0, 101, 10))
    ax.minorticks_on()
    ax.grid(True, which="major", color="#bbbbbb", lw=0.8)
    ax.grid(True, which="minor", color="#e4e4e4", lw=0.5)
    ax.set_xlabel("Command signal (% of max. current)")
    ax.set_ylabel("Flow Q (L/min)")
    ax.set_title("Flow vs. command, ISO VG 32 at 40 °C (typical)", fontsize=10)
    ax.legend(loc="upper left", framealpha=1.0, fontsize=8)
    ax.text(60.0, 0.93 * top if not log_y else 0.5 * top, "Δp measured P→A", fontsize=8)
    fig.subplots_adjust(left=0.11, right=0.9, top=0.91, bottom=0.12)
    y_lo, y_hi = (1.0, 30.0) if log_y else (10.0, top - 10.0)
    disp = ax.transData.transform(
        [(10.0, ax.get_ylim()[0]), (90.0, ax.get_ylim()[0]), (0.0, y_lo), (0.0, y_hi)]
    )
    # a point on each curve at 80 % command, for picks by point
    picks = ax.transData.transform(
        [(80.0, float(np.interp(80.0, truth.command_pct, q_lpm[i]))) for i in range(len(dps_bar))]
    )
    trans = ax.transData
    data, _, to_page = _save(fig, fmt, dpi, rotate_deg, jpeg_quality)
    refs = to_page(disp)
    pick_pts = to_page(picks)
    w_in, h_in = fig.get_size_inches()
    unit = 72.0 if fmt == "pdf" else dpi
    spec = {
        "page": 1,
        "x": {
            "quantity": "command", "unit": "pct", "scale": "linear",
            "ref": [{"at": refs[0].tolist(), "value": 10}, {"at": refs[1].tolist(), "value": 90}],
        },
        "y": {
            "quantity": "flow", "unit": "lpm", "scale": "log" if log_y else "linear",
            "ref": [{"at": refs[2].tolist(), "value": y_lo},
                    {"at": refs[3].tolist(), "value": y_hi}],
        },
        "curves": [
            {"fixed": {"quantity": "dp", "value": d, "unit": "bar"}, "pick": {"color": colors[i]}}
            for i, d in enumerate(dps_bar)
        ],
    }  # fmt: skip
    chart = Chart(
        data, fmt, spec, truth, (w_in * unit, h_in * unit), None, colors[: len(dps_bar)],
        pick_pts.tolist(),
    )  # fmt: skip
    chart.to_page = lambda xv, yv: to_page(trans.transform(np.stack([xv, yv], axis=-1)))
    return chart


def dp_chart(
    fmt: Format = "pdf",
    dpi: float = 100.0,
    *,
    commands_pct: tuple[float, ...] = (50.0, 65.0, 80.0, 100.0),
    log: bool = True,
) -> Chart:
    """Flow against Δp at ``commands_pct`` of the shipped map (log-log by default)."""
    fm = load_default_flowmap()
    fig, ax = plt.subplots(figsize=(6.5, 4.6))
    dp_bar = np.geomspace(2.0, 69.0, 240) if log else np.linspace(0.5, 69.0, 240)
    for i, u in enumerate(commands_pct):
        q = fm.flow(dp_bar * PA_PER_BAR, u) / M3_S_PER_LPM
        ax.plot(dp_bar, q, color=COLORS[i], lw=1.5, label=f"{u:g} %")
    if log:
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlim(1.0, 100.0)
        ax.set_ylim(1.0, 100.0)
        x_ref, y_ref = (2.0, 50.0), (2.0, 50.0)
    else:
        ax.set_xlim(0.0, 70.0)
        ax.set_ylim(0.0, 70.0)
        x_ref, y_ref = (10.0, 60.0), (10.0, 60.0)
    ax.grid(True, which="both", color="#cccccc", lw=0.6)
    ax.set_xlabel("Pressure drop Δp (bar)")
    ax.set_ylabel("Flow Q (L/min)")
    ax.legend(loc="upper left", title="command", framealpha=1.0, fontsize=8)
    x0, y0 = ax.get_xlim()[0], ax.get_ylim()[0]
    disp = ax.transData.transform([(x_ref[0], y0), (x_ref[1], y0), (x0, y_ref[0]), (x0, y_ref[1])])
    trans = ax.transData
    data, unit, to_page = _save(fig, fmt, dpi, 0.0, 90)
    refs = to_page(disp)
    scale = "log" if log else "linear"
    spec = {
        "page": 1,
        "x": {
            "quantity": "dp", "unit": "bar", "scale": scale,
            "ref": [{"at": refs[0].tolist(), "value": x_ref[0]},
                    {"at": refs[1].tolist(), "value": x_ref[1]}],
        },
        "y": {
            "quantity": "flow", "unit": "lpm", "scale": scale,
            "ref": [{"at": refs[2].tolist(), "value": y_ref[0]},
                    {"at": refs[3].tolist(), "value": y_ref[1]}],
        },
        "curves": [
            {"fixed": {"quantity": "command", "value": u, "unit": "pct"},
             "pick": {"color": COLORS[i]}}
            for i, u in enumerate(commands_pct)
        ],
        "cracking": {"quantity": "command", "value": 30, "unit": "pct"},
    }  # fmt: skip
    w_in, h_in = fig.get_size_inches()
    chart = Chart(data, fmt, spec, fm, (w_in * unit, h_in * unit), None)
    chart.to_page = lambda xv, yv: to_page(trans.transform(np.stack([xv, yv], axis=-1)))
    return chart


def command_errors_pct_fs(
    chart: Chart, fm: FlowMap, commands: np.ndarray | None = None
) -> np.ndarray:
    """|Q_read − Q_true| in % of full-scale flow (the largest flow of the truth) at
    ``commands`` (default: every 1 % from 5 to 100) on each curve: shape (n_curves, n_u)."""
    u = np.arange(5.0, 100.0 + 1e-9, 1.0) if commands is None else commands
    truth = chart.truth
    full = float(truth.q_m3_s.max())
    out = []
    for dp in truth.dp_pa:
        out.append(np.abs(fm.flow(dp, u) - truth.flow(dp, u)) / full * 100.0)
    return np.array(out)


def dp_errors_pct_fs(chart: Chart, fm: FlowMap, commands_pct: tuple[float, ...]) -> np.ndarray:
    """|Q_read − Q_true| in % of full-scale flow at the charted commands, for Δp across the
    map's range: shape (n_commands, n_dp)."""
    dps = np.linspace(fm.dp_pa[0], fm.dp_pa[-1], 40)
    truth = chart.truth
    full = float(truth.flow(dps[-1], 100.0))
    return np.array(
        [np.abs(fm.flow(dps, u) - truth.flow(dps, u)) / full * 100.0 for u in commands_pct]
    )


def loop_chart(fmt: Format = "png", dpi: float = 100.0) -> tuple[Chart, Any]:
    """A chart whose second curve (green, Δp 14 bar) is drawn out and back, shifted up on the
    way back — two separated runs in every column: not a function of x. Returns the chart and
    a map of (command %, flow L/min) → page position."""
    fig, ax = plt.subplots(figsize=(6, 4))
    u = np.linspace(30, 100, 30)
    ax.plot(u, (u - 30) * 0.3, color=COLORS[0])
    ax.plot(np.r_[u, u[::-1]], np.r_[(u - 30) * 0.5, (u[::-1] - 30) * 0.5 + 6], color=COLORS[2])
    ax.set_xlim(0, 100)
    ax.set_ylim(0, 50)
    trans = ax.transData
    data, _, to_page = _save(fig, fmt, dpi, 0.0, 90)

    def pg(x: float, y: float) -> list[float]:
        out: list[float] = to_page(trans.transform((x, y)))[0].tolist()
        return out

    spec = {
        "x": {"unit": "pct", "ref": [{"at": pg(10, 0), "value": 10},
                                     {"at": pg(90, 0), "value": 90}]},
        "y": {"unit": "lpm", "ref": [{"at": pg(0, 10), "value": 10},
                                     {"at": pg(0, 40), "value": 40}]},
        "curves": [
            {"fixed": {"value": 7, "unit": "bar"}, "pick": {"color": COLORS[0]}},
            {"fixed": {"value": 14, "unit": "bar"}, "pick": {"color": COLORS[2]}},
        ],
    }  # fmt: skip
    return Chart(data, fmt, spec, load_default_flowmap(), (0.0, 0.0), None), pg
