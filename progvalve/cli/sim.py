"""``progvalve run``, ``progvalve experiment`` and ``progvalve flowmap``."""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
from pathlib import Path
from typing import Any

from progvalve.cli._common import (
    EXIT_BAD_INPUT,
    EXIT_DONE,
    EXIT_FAILED,
    add_command,
    bad_input,
    connect,
    in_file,
    note,
    progress,
    read_bytes,
    read_flowmap,
    run_command,
    service_url,
    upload_flowmap,
)
from progvalve.errors import ProgvalveError


def _write_series_csv(series: dict[str, Any], path: Path) -> None:
    names = list(series)
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(names)
        n = len(series[names[0]]) if names else 0
        for i in range(n):
            w.writerow([f"{float(series[k][i]):.9g}" for k in names])


def _summary(controller: str, payload_kg: float, status: str, m: dict[str, Any]) -> str:
    return (
        f"{controller.upper()} {payload_kg:g} kg: {status}; "
        f"e_max {1e3 * m['e_max_rad']:.2f} mrad, e_final {1e3 * m['e_final_rad']:.3f} mrad, "
        f"e_rms {1e3 * m['e_rms_rad']:.3f} mrad, supply energy {m['energy_j'] / 1e3:.2f} kJ"
    )


def _cmd_run(args: argparse.Namespace) -> int:
    from progvalve.config import RunConfig

    try:
        config = (
            json.loads(Path(args.config).read_text())
            if args.config != "-"
            else json.load(sys.stdin)
        )
    except (OSError, json.JSONDecodeError) as exc:
        raise bad_input(f"cannot read config {args.config}: {exc}") from None
    if not isinstance(config, dict):
        raise bad_input(f"{args.config}: a run config is a JSON object")
    cfg = RunConfig.from_dict(config)  # a bad field: 2, naming it
    url = service_url(args)
    if url:
        return _run_remote(args, url, config, cfg)
    from progvalve.sim import simulate

    fm = read_flowmap(args.flowmap, args.max_current_ma)[0] if args.flowmap else None
    with progress(args, 1.0, "simulating", unit="run") as bar:

        def step(fraction: float, row: Any) -> None:
            bar.n = round(fraction, 3)
            bar.refresh()

        res = simulate(cfg, flowmap=fm, progress=step)
    if args.series:
        _write_series_csv(res.series, Path(args.series))
    print(json.dumps({"status": res.status, "error": res.error, **res.metrics}))
    note(
        args,
        _summary(res.config.controller, res.config.payload_kg, res.status, res.metrics)
        + f" ({res.wall_s:.1f} s wall)",
    )
    return EXIT_DONE if res.status == "done" else EXIT_FAILED


def _run_remote(args: argparse.Namespace, url: str, config: dict[str, Any], cfg: Any) -> int:
    with connect(url) as c:
        if args.flowmap:
            config = {**config, "flowmap_id": upload_flowmap(c, args.flowmap, args.max_current_ma)}
        run_id = c.create_run(config)["id"]
        with progress(args, 1.0, f"run {run_id}", unit="run") as bar:
            while True:
                run = c.get_run(run_id)
                bar.n = round(float(run.get("progress") or 0.0), 3)
                bar.refresh()
                if run["status"] in ("done", "failed", "cancelled"):
                    break
                import time

                time.sleep(0.2)
        if args.series and run["status"] == "done":
            _write_series_csv(c.series(run_id), Path(args.series))  # as a run here writes it
    metrics = run.get("metrics") or {}
    print(json.dumps({"status": run["status"], "error": run.get("error"), **metrics}))
    if metrics:
        note(
            args, _summary(cfg.controller, cfg.payload_kg, run["status"], metrics) + f" ({run_id})"
        )
    return EXIT_DONE if run["status"] == "done" else EXIT_FAILED


def _cmd_experiment(args: argparse.Namespace) -> int:
    from progvalve.config import MAX_DURATION_S, duration_message

    if args.duration_s is not None and not 0.0 < args.duration_s <= MAX_DURATION_S:
        msg = duration_message(args.duration_s, MAX_DURATION_S)
        raise bad_input(f"--duration-s {msg}")
    if service_url(args):
        note(args, "note: experiments run here; the service has no experiment resource")
    out = Path(args.out or f"out/{args.name}")
    out.mkdir(parents=True, exist_ok=True)
    if args.name == "robustness":
        return _robustness(args, out)
    return _fig3(args, out)


def _fig3(args: argparse.Namespace, out: Path) -> int:
    from progvalve.experiments import FIG3_DURATION_S, fig3_metrics_table, run_fig3
    from progvalve.plots import plot_estimates, plot_fig3

    with progress(args, 8, "fig3 runs", unit="run") as bar:
        runs = run_fig3(
            on_done=lambda label: bar.update(1),
            workers=args.workers,
            profile=args.profile,
            duration_s=args.duration_s or FIG3_DURATION_S,
        )
    rows = fig3_metrics_table(runs)
    (out / "metrics.json").write_text(json.dumps(rows, indent=2))
    plot_fig3(runs, out / "fig3.png")
    plot_estimates(runs, out / "estimates.png")
    note(args, f"profile: {args.profile}")
    note(args, f"{'run':32s} {'e_max':>9s} {'e_final':>9s} {'e_rms':>9s} {'energy':>8s}")
    for r in runs:
        m = r.result.metrics
        note(
            args,
            f"{r.label:32s} {1e3 * m['e_max_rad']:7.2f}mr {1e3 * m['e_final_rad']:7.3f}mr "
            f"{1e3 * m['e_rms_rad']:7.3f}mr {m['energy_j'] / 1e3:6.2f}kJ",
        )
    by = {(r.controller, r.payload_kg, r.modes): r.result.metrics for r in runs}
    for mass in sorted({r.payload_kg for r in runs}):
        auto, std = by.get(("arc", mass, "auto")), by.get(("arc", mass, "standard"))
        if auto and std:
            ratio = auto["energy_j"] / std["energy_j"]
            note(args, f"energy auto/standard at {mass:g} kg: {ratio:.3f}")
    note(args, f"wrote {out / 'metrics.json'}, {out / 'fig3.png'}, {out / 'estimates.png'}")
    return EXIT_DONE


def _robustness(args: argparse.Namespace, out: Path) -> int:
    from progvalve.experiments import (
        FIG3_DURATION_S,
        THETA1_TOLERANCE,
        run_robustness,
        write_robustness_csv,
    )
    from progvalve.plots import plot_robustness

    with progress(args, None, "robustness cells", unit="cell") as bar:

        def on_cell(done: int, total: int) -> None:
            bar.total = total
            bar.n = done
            bar.refresh()
            if not sys.stderr.isatty() and not args.quiet:
                print(f"cells {done}/{total}", file=sys.stderr, flush=True)

        res = run_robustness(
            profile=args.profile,
            duration_s=args.duration_s or FIG3_DURATION_S,
            workers=args.workers,
            on_cell=on_cell,
        )
    write_robustness_csv(res.rows, out / "robustness.csv")
    plot_robustness(res, out / "robustness.png")
    s = res.summary
    note(
        args,
        f"profile: {res.profile}; {int(s['cells'])} cells, {int(s['failed_cells'])} with a "
        f"failed run; ARC e_final <= DRC e_final in {s['arc_not_worse_fraction']:.1%}, "
        f"e_rms in {s['arc_rms_not_worse_fraction']:.1%}; "
        f"ARC pressure ripple at most {s['arc_ripple_max_mpa']:.3f} MPa; "
        f"|theta1_hat error| <= {THETA1_TOLERANCE:g} in {s['theta1_converged_fraction']:.1%}; "
        f"theta1_hat at a bound in {s['theta1_at_bound_fraction']:.1%}",
    )
    note(args, f"wrote {out / 'robustness.csv'}, {out / 'robustness.png'}")
    return EXIT_DONE


def _cmd_flowmap(args: argparse.Namespace) -> int:
    from progvalve.flowmap import FlowMap, parse_flowmap_csv
    from progvalve.plots import plot_flowmap
    from progvalve.units import PA_PER_BAR, m3_s_to_lpm

    p = Path(args.csv)
    data = read_bytes(p, "flow map")
    url = service_url(args)
    if url:
        import numpy as np

        with connect(url) as c:
            rec = c.get_flowmap(upload_flowmap(c, str(p), args.max_current_ma))
        g = rec["grid"]
        fm = FlowMap(
            name=rec["name"],
            command_pct=np.asarray(g["command_pct"]),
            dp_pa=np.asarray(g["dp_pa"]),
            q_m3_s=np.asarray(g["q_m3_s"]),
            warnings=tuple(rec.get("warnings") or ()),
        )
    else:
        try:
            fm = parse_flowmap_csv(data, name=p.stem, max_current_ma=args.max_current_ma)
        except ProgvalveError as exc:
            raise in_file(p, exc) from None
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
        note(args, f"wrote {args.plot}")
    return EXIT_DONE


def add_commands(sub: Any) -> None:
    r = add_command(
        sub,
        "run",
        help="run one simulation from a JSON run config",
        description="Runs one simulation of the boom and prints its metrics as one JSON object "
        "on stdout (a summary for people goes to stderr). The run config holds the fields of "
        "the HTTP API's runs; every field is optional.",
        examples=[
            'echo \'{"controller": "arc", "payload_kg": 25}\' > run.json',
            "progvalve run run.json --series run.csv    # metrics on stdout, series as CSV",
            "progvalve run run.json --url http://127.0.0.1:8000   # the same run on a service",
        ],
    )
    r.add_argument("config", help="run config JSON file (or - for stdin)")
    r.add_argument("--series", help="write the logged series to this CSV file")
    r.add_argument("--flowmap", help="catalogue flow-map CSV (default: the shipped synthetic map)")
    r.add_argument(
        "--max-current-ma", type=float, default=None, help="max coil current of a current_ma map"
    )
    r.set_defaults(func=lambda a: run_command(_cmd_run, a))

    e = add_command(
        sub,
        "experiment",
        help="reproduce the paper's Fig. 3, or map ARC's robustness",
        description="fig3 runs ARC and DRC at 0 and 25 kg (and the PID baseline, and ARC "
        "without regeneration) and writes metrics.json, fig3.png and estimates.png; "
        "robustness runs ARC and DRC over valve lag, adaptation rate and payload and writes "
        "robustness.csv and robustness.png. Experiments always run on this computer.",
        examples=[
            "progvalve experiment fig3 --out out/fig3",
            "progvalve experiment fig3 --profile ideal --out out/fig3-ideal",
            "progvalve experiment robustness --workers 2 --out out/robustness",
        ],
    )
    e.add_argument("name", choices=["fig3", "robustness"], help="which experiment")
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
        help="plant of every run: rig (default, a real machine's imperfections) or ideal",
    )
    e.add_argument(
        "--duration-s",
        type=float,
        default=None,
        help="length of every run in s (default 12, the whole trajectory)",
    )
    e.set_defaults(func=lambda a: run_command(_cmd_experiment, a))

    f = add_command(
        sub,
        "flowmap",
        help="check a catalogue flow-map CSV and plot its curves",
        description="Reads a catalogue flow map as the service would, prints its curves' "
        "pressure drops, commands, cracking points and top flows as JSON, and plots the "
        "family of curves. A refused file is named with its line and column.",
        examples=[
            "progvalve flowmap vendor.csv --plot vendor.png",
            "progvalve flowmap coil.csv --max-current-ma 800   # commands in mA",
        ],
    )
    f.add_argument("csv", help="flow-map CSV file")
    f.add_argument("--plot", help="write the family of curves to this PNG")
    f.add_argument(
        "--max-current-ma", type=float, default=None, help="max coil current of a current_ma map"
    )
    f.set_defaults(func=lambda a: run_command(_cmd_flowmap, a))


__all__ = ["EXIT_BAD_INPUT", "add_commands"]
