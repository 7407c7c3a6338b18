"""Command line: ``progvalve run``, ``progvalve experiment fig3|robustness``,
``progvalve flowmap``.

``progvalve serve`` comes from the service package through the ``progvalve.cli``
entry-point group (see :data:`PLUGIN_GROUP`).

``run`` prints the metrics of one simulation as one JSON object on stdout and a short human
summary on stderr (docs/service/api.md, §HTTP API).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
from pathlib import Path
from typing import Any

from progvalve.errors import ProgvalveError


def _write_series_csv(series: dict[str, Any], path: Path) -> None:
    names = list(series)
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(names)
        n = len(series[names[0]]) if names else 0
        for i in range(n):
            w.writerow([f"{float(series[k][i]):.9g}" for k in names])


def _cmd_run(args: argparse.Namespace) -> int:
    from progvalve.flowmap import parse_flowmap_csv
    from progvalve.sim import simulate

    try:
        config = (
            json.loads(Path(args.config).read_text())
            if args.config != "-"
            else json.load(sys.stdin)
        )
    except (OSError, json.JSONDecodeError) as exc:
        print(f"error: cannot read config {args.config}: {exc}", file=sys.stderr)
        return 2
    try:
        fm = None
        if args.flowmap:
            p = Path(args.flowmap)
            fm = parse_flowmap_csv(p.read_bytes(), name=p.stem, max_current_ma=args.max_current_ma)
        res = simulate(config, flowmap=fm)
    except ProgvalveError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.series:
        _write_series_csv(res.series, Path(args.series))
    out = {"status": res.status, "error": res.error, **res.metrics}
    print(json.dumps(out))
    m = res.metrics
    print(
        f"{res.config.controller.upper()} {res.config.payload_kg:g} kg: {res.status}; "
        f"e_max {1e3 * m['e_max_rad']:.2f} mrad, e_final {1e3 * m['e_final_rad']:.3f} mrad, "
        f"e_rms {1e3 * m['e_rms_rad']:.3f} mrad, supply energy {m['energy_j'] / 1e3:.2f} kJ "
        f"({res.wall_s:.1f} s wall)",
        file=sys.stderr,
    )
    return 0 if res.status == "done" else 1


def _cmd_experiment(args: argparse.Namespace) -> int:
    from progvalve.config import MAX_DURATION_S, duration_message

    if args.duration_s is not None and not 0.0 < args.duration_s <= MAX_DURATION_S:
        msg = duration_message(args.duration_s, MAX_DURATION_S)
        print(f"error: --duration-s {msg}", file=sys.stderr)
        return 2
    out = Path(args.out or f"out/{args.name}")
    out.mkdir(parents=True, exist_ok=True)
    try:
        if args.name == "robustness":
            return _robustness(args, out)
        return _fig3(args, out)
    except ProgvalveError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


def _fig3(args: argparse.Namespace, out: Path) -> int:
    from progvalve.experiments import FIG3_DURATION_S, fig3_metrics_table, run_fig3
    from progvalve.plots import plot_estimates, plot_fig3

    runs = run_fig3(
        on_run=lambda label: print(f"queued {label}", file=sys.stderr),
        workers=args.workers,
        profile=args.profile,
        duration_s=args.duration_s or FIG3_DURATION_S,
    )
    rows = fig3_metrics_table(runs)
    (out / "metrics.json").write_text(json.dumps(rows, indent=2))
    plot_fig3(runs, out / "fig3.png")
    plot_estimates(runs, out / "estimates.png")
    print(f"profile: {args.profile}", file=sys.stderr)
    print(
        f"{'run':32s} {'e_max':>9s} {'e_final':>9s} {'e_rms':>9s} {'energy':>8s}", file=sys.stderr
    )
    for r in runs:
        m = r.result.metrics
        print(
            f"{r.label:32s} {1e3 * m['e_max_rad']:7.2f}mr {1e3 * m['e_final_rad']:7.3f}mr "
            f"{1e3 * m['e_rms_rad']:7.3f}mr {m['energy_j'] / 1e3:6.2f}kJ",
            file=sys.stderr,
        )
    by = {(r.controller, r.payload_kg, r.modes): r.result.metrics for r in runs}
    for mass in sorted({r.payload_kg for r in runs}):
        auto, std = by.get(("arc", mass, "auto")), by.get(("arc", mass, "standard"))
        if auto and std:
            print(
                f"energy auto/standard at {mass:g} kg: {auto['energy_j'] / std['energy_j']:.3f}",
                file=sys.stderr,
            )
    print(
        f"wrote {out / 'metrics.json'}, {out / 'fig3.png'}, {out / 'estimates.png'}",
        file=sys.stderr,
    )
    return 0


def _robustness(args: argparse.Namespace, out: Path) -> int:
    from progvalve.experiments import (
        FIG3_DURATION_S,
        THETA1_TOLERANCE,
        run_robustness,
        write_robustness_csv,
    )
    from progvalve.plots import plot_robustness

    def progress(done: int, total: int) -> None:
        print(f"cells {done}/{total}", file=sys.stderr, flush=True)

    res = run_robustness(
        profile=args.profile,
        duration_s=args.duration_s or FIG3_DURATION_S,
        workers=args.workers,
        on_cell=progress,
    )
    write_robustness_csv(res.rows, out / "robustness.csv")
    plot_robustness(res, out / "robustness.png")
    s = res.summary
    print(
        f"profile: {res.profile}; {int(s['cells'])} cells, {int(s['failed_cells'])} with a "
        f"failed run; ARC e_final <= DRC e_final in {s['arc_not_worse_fraction']:.1%}; "
        f"|theta1_hat error| <= {THETA1_TOLERANCE:g} in {s['theta1_converged_fraction']:.1%}; "
        f"theta1_hat at a bound in {s['theta1_at_bound_fraction']:.1%}",
        file=sys.stderr,
    )
    print(f"wrote {out / 'robustness.csv'}, {out / 'robustness.png'}", file=sys.stderr)
    return 0


def _cmd_flowmap(args: argparse.Namespace) -> int:
    from progvalve.flowmap import parse_flowmap_csv
    from progvalve.plots import plot_flowmap
    from progvalve.units import PA_PER_BAR, m3_s_to_lpm

    p = Path(args.csv)
    try:
        fm = parse_flowmap_csv(p.read_bytes(), name=p.stem, max_current_ma=args.max_current_ma)
    except OSError as exc:
        print(f"error: cannot read {p}: {exc}", file=sys.stderr)
        return 2
    except ProgvalveError as exc:
        print(f"error: {p}: {exc}", file=sys.stderr)
        return 2
    summary = {
        "name": fm.name,
        "dp_bar": [float(v) for v in fm.dp_pa / PA_PER_BAR],
        "command_pct": [float(v) for v in fm.command_pct],
        "cracking_pct": [float(v) for v in fm.cracking_pct],
        "q_max_lpm": [float(v) for v in m3_s_to_lpm(fm.q_m3_s[:, -1])],
        "warnings": list(fm.warnings),
    }
    print(json.dumps(summary))
    if args.plot:
        plot_flowmap(fm, args.plot)
        print(f"wrote {args.plot}", file=sys.stderr)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="progvalve", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run one simulation from a JSON run config")
    r.add_argument("config", help="run config JSON file (or - for stdin)")
    r.add_argument("--series", help="write the logged series to this CSV file")
    r.add_argument("--flowmap", help="catalogue flow-map CSV (default: the shipped synthetic map)")
    r.add_argument(
        "--max-current-ma",
        type=float,
        default=None,
        help="max coil current of a current_ma flow map",
    )
    r.set_defaults(func=_cmd_run)
    e = sub.add_parser(
        "experiment",
        help="reproduce the paper's experiment (fig3) or map ARC's robustness (robustness)",
    )
    e.add_argument("name", choices=["fig3", "robustness"])
    e.add_argument("--out", default=None, help="output directory (default out/NAME)")
    e.add_argument(
        "--workers",
        type=int,
        default=min(4, os.cpu_count() or 1),
        help="processes to run the cases in",
    )
    e.add_argument(
        "--profile",
        choices=["rig", "ideal"],
        default="rig",
        help="plant profile of every run (default rig, docs/model/rig.md)",
    )
    e.add_argument(
        "--duration-s",
        type=float,
        default=None,
        help="length of every run in s (default 12, the whole trajectory)",
    )
    e.set_defaults(func=_cmd_experiment)
    f = sub.add_parser("flowmap", help="check a catalogue flow-map CSV and plot its curves")
    f.add_argument("csv", help="flow-map CSV file")
    f.add_argument("--plot", help="write the family of curves to this PNG")
    f.add_argument(
        "--max-current-ma",
        type=float,
        default=None,
        help="max coil current of a current_ma flow map",
    )
    f.set_defaults(func=_cmd_flowmap)
    _add_plugin_commands(sub)
    return p


PLUGIN_GROUP = "progvalve.cli"
"""Entry-point group of further subcommands: each entry is called with the subparsers.
The service registers ``serve`` there, so this library never imports it."""


def _add_plugin_commands(sub: Any) -> None:
    from importlib.metadata import entry_points

    for ep in sorted(entry_points(group=PLUGIN_GROUP), key=lambda e: e.name):
        try:
            add = ep.load()
        except ImportError as exc:  # a plugin whose own package is missing
            print(f"warning: command '{ep.name}' unavailable: {exc}", file=sys.stderr)
            continue
        add(sub)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
