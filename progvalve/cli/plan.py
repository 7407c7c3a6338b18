"""``progvalve excitation`` and ``progvalve practice``: the plan to run on the machine, and
the same plan run on the simulated rig and written as a measured log, to learn the workflow
without a machine (:func:`progvalve.excitation.excitation_plan`,
:func:`progvalve.excitation.practice_log`)."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

from progvalve.cli._common import (
    EXIT_DONE,
    add_command,
    bad_input,
    connect,
    note,
    progress,
    read_flowmap,
    read_json,
    run_command,
    service_url,
    upload_flowmap,
    write_json,
    write_text,
)

DELIMITERS = {"comma": ",", "semicolon": ";", "tab": "\t"}


def _plan_rate(rate_hz: float) -> float:
    from progvalve.excitation import MAX_PLAN_RATE_HZ, MIN_PLAN_RATE_HZ

    if not (math.isfinite(rate_hz) and MIN_PLAN_RATE_HZ <= rate_hz <= MAX_PLAN_RATE_HZ):
        raise bad_input(
            f"--rate-hz must be within {MIN_PLAN_RATE_HZ:g} … {MAX_PLAN_RATE_HZ:g}, got {rate_hz:g}"
        )
    return rate_hz


def _cmd_excitation(args: argparse.Namespace) -> int:
    from progvalve.excitation import MAX_PLAN_S, MIN_PLAN_S, excitation_plan

    rate = _plan_rate(args.rate_hz)
    if not MIN_PLAN_S <= args.duration_s <= MAX_PLAN_S:
        raise bad_input(
            f"--duration-s must be within {MIN_PLAN_S:g} … {MAX_PLAN_S:g} s, "
            f"got {args.duration_s:g}"
        )
    url = service_url(args)
    if url:
        with connect(url) as c:
            text = c.excitation_csv(
                duration_s=args.duration_s,
                rate_hz=rate,
                time_unit=args.time_unit,
                angle_unit=args.angle_unit,
            ).decode("utf-8")
    else:
        plan = excitation_plan(args.duration_s, dt_s=1.0 / rate)
        text = plan.to_csv(time=args.time_unit, angle=args.angle_unit)
    path = write_text(Path(args.out), text)
    rows = text.count("\n") - 1
    note(
        args,
        f"wrote {path}: {rows} samples over {args.duration_s:g} s at {rate:g} Hz "
        f"({text.splitlines()[0]})",
    )
    note(
        args,
        "run it on the machine with its own controller, log t, the boom angle, P1, P2 "
        "(and Ps, Pr) and the five commands at 500 Hz or faster, then: progvalve "
        "calibrate LOG --out DIR",
    )
    return EXIT_DONE


def _valves(args: argparse.Namespace) -> list[dict[str, float]] | None:
    """The chosen valves as run-config objects, or None for random ones."""
    if args.valves == "random":
        return None
    if args.valves == "exact":
        return [{"gain_error": 0.0, "deadband_shift_pct": 0.0}] * 5
    if args.valves == "fig3":
        from progvalve.experiments import FIG3_GAIN_ERRORS, FIG3_SHIFTS_PCT

        return [
            {"gain_error": g, "deadband_shift_pct": s}
            for g, s in zip(FIG3_GAIN_ERRORS, FIG3_SHIFTS_PCT, strict=True)
        ]
    raw = read_json(args.valves, "valves file")
    if not (isinstance(raw, list) and len(raw) == 5 and all(isinstance(v, dict) for v in raw)):
        raise bad_input(
            f"{args.valves}: must be a JSON list of five objects with gain_error and "
            "deadband_shift_pct"
        )
    return raw


def _cmd_practice(args: argparse.Namespace) -> int:
    from progvalve.client import ApiError
    from progvalve.valves import ValveDeviation

    valves = _valves(args)
    units = {
        "time": args.time_unit,
        "angle": args.angle_unit,
        "pressure": args.pressure_unit,
        "command": args.command_unit,
    }
    out = Path(args.out)
    truth_path = Path(args.truth) if args.truth else out.with_name(out.stem + ".truth.json")
    url = service_url(args)
    if url:
        with connect(url) as c:
            body: dict[str, Any] = {
                "name": out.name,
                "duration_s": args.duration_s,
                "valves": valves,
                "valve_seed": args.valve_seed,
                "payload_kg": args.payload_kg,
                "seed": args.seed,
                "profile": args.profile,
                "units": units,
                "rate_hz": args.rate_hz,
                "max_current_ma": args.max_current_ma,
                "mode": args.mode,
                "delimiter": args.delimiter,
            }
            if args.flowmap:
                body["flowmap_id"] = upload_flowmap(c, args.flowmap, None)
            with progress(args, 1, "practice run on the service", unit="run") as bar:
                try:
                    rec = c.practice(body)
                except ApiError as exc:
                    if exc.existing_id is None:
                        raise
                    rec = c.get_measurement(exc.existing_id)  # the same log, stored before
                bar.update(1)
            text = c.measurement_file(rec["id"]).decode("utf-8")
        truth = {"measurement_id": rec["id"], **rec["practice"]}
    else:
        from progvalve.excitation import practice_log

        fm = read_flowmap(args.flowmap, None)[0] if args.flowmap else None
        devs = None
        if valves is not None:
            from progvalve.config import RunConfig

            cfg = RunConfig.from_dict({"valves": valves})  # names valves[i].field
            devs = [ValveDeviation(v.gain_error, v.deadband_shift_pct) for v in cfg.valves]
        with progress(args, 1.0, "practice run on the simulated rig", unit="run") as bar:

            def step(fraction: float) -> None:
                bar.n = round(fraction, 3)
                bar.refresh()

            p = practice_log(
                duration_s=args.duration_s,
                valves=devs,
                valve_seed=args.valve_seed,
                payload_kg=args.payload_kg,
                seed=args.seed,
                profile=args.profile,
                units=units,
                rate_hz=args.rate_hz,
                max_current_ma=args.max_current_ma,
                mode=args.mode,
                delimiter=DELIMITERS[args.delimiter],
                flowmap=fm,
                progress=step,
            )
        text, truth = p.text, {"measurement_id": None, **p.truth()}
    write_text(out, text)
    write_json(truth_path, truth)
    print(json.dumps(truth))
    rows = sum(1 for ln in text.splitlines() if ln and not ln.startswith("#")) - 1
    note(
        args,
        f"wrote {out}: {rows} samples of the {args.duration_s:g} s plan at "
        f"{args.rate_hz:g} Hz, and its true valves to {truth_path}",
    )
    for i, v in enumerate(truth["valves"], start=1):
        note(
            args,
            f"  valve {i}: gain error {100 * v['gain_error']:+.2f} %, dead-band shift "
            f"{v['deadband_shift_pct']:+.2f} %",
        )
    cur = f" --max-current-ma {args.max_current_ma:g}" if args.command_unit == "ma" else ""
    note(args, f"next: progvalve calibrate {out}{cur} --out cal")
    return EXIT_DONE


def add_commands(sub: Any) -> None:
    from progvalve.excitation import PRACTICE_RATE_HZ

    x = add_command(
        sub,
        "excitation",
        help="write the excitation plan to run on the machine (CSV)",
        description="The reference a calibration needs: rest-to-rest moves over most of the "
        "joint range at speeds from slow to fast, long and short strokes at different "
        "heights, with the mode schedule. Run it on the machine with its own controller and "
        "log what the calibration reads. The angle is in rad or degrees, or given as the "
        "cylinder's pin-to-pin length in m or mm (and its speed).",
        examples=[
            "progvalve excitation --out plan.csv                          # 40 s, rad, 100 Hz",
            "progvalve excitation --duration-s 60 --angle-unit deg --rate-hz 500 --out plan.csv",
            "progvalve excitation --angle-unit mm --time-unit ms --out plan-cylinder.csv",
        ],
    )
    x.add_argument("--out", required=True, help="the plan's CSV file")
    x.add_argument("--duration-s", type=float, default=40.0, help="length, 5 … 60 s (default 40)")
    x.add_argument("--rate-hz", type=float, default=100.0, help="samples per second (default 100)")
    x.add_argument("--time-unit", choices=["s", "ms"], default="s", help="unit of the time")
    x.add_argument(
        "--angle-unit",
        choices=["rad", "deg", "m", "mm"],
        default="rad",
        help="the reference as the angle (rad, deg) or the cylinder length (m, mm)",
    )
    x.set_defaults(func=lambda a: run_command(_cmd_excitation, a))

    p = add_command(
        sub,
        "practice",
        help="run the plan on the simulated rig and write it as a measured log",
        description="No machine at hand: runs the excitation plan on the simulated rig (valve "
        "lag and play, sensor noise, friction, leakage, air, a plant unlike the nominal one) "
        "with the valve errors you choose, and writes what its sensors saw as a measured log "
        "in the units and rate you choose, and the true valves as JSON (LOG.truth.json), so "
        "that calibrate, validate and export can be tried and checked against the truth.",
        examples=[
            "progvalve practice --out rig.csv                 # random valves of seed 1, 500 Hz",
            "progvalve practice --valves fig3 --payload-kg 10 --seed 4 --out rig.csv",
            "progvalve practice --angle-unit deg --pressure-unit psi --command-unit ma "
            "--max-current-ma 800 --out rig.csv",
            "progvalve calibrate rig.csv --max-current-ma 800 --out cal   # then",
        ],
    )
    p.add_argument("--out", required=True, help="the log's CSV file")
    p.add_argument("--duration-s", type=float, default=40.0, help="plan length, 5 … 60 s")
    p.add_argument(
        "--valves",
        default="random",
        help="random (default, drawn within ±15 %% gain and ±3 %% shift), fig3, exact, or a "
        "JSON file of five objects with gain_error and deadband_shift_pct",
    )
    p.add_argument(
        "--valve-seed", type=int, default=1, help="which random valves: the machine (default 1)"
    )
    p.add_argument("--payload-kg", type=float, default=0.0, help="payload on the boom")
    p.add_argument(
        "--seed", type=int, default=1, help="seed of the sensor noise: another log (default 1)"
    )
    p.add_argument("--profile", choices=["rig", "ideal"], default="rig", help="plant")
    p.add_argument(
        "--rate-hz", type=float, default=PRACTICE_RATE_HZ, help="log rate, 1 kHz / a whole number"
    )
    p.add_argument("--time-unit", choices=["s", "ms"], default="s")
    p.add_argument("--angle-unit", choices=["rad", "deg", "m", "mm"], default="deg")
    p.add_argument("--pressure-unit", choices=["pa", "bar", "psi", "mpa"], default="bar")
    p.add_argument("--command-unit", choices=["pct", "ma"], default="pct")
    p.add_argument("--max-current-ma", type=float, help="full-scale coil current (for mA)")
    p.add_argument("--mode", action="store_true", help="write the working-mode column too")
    p.add_argument("--delimiter", choices=list(DELIMITERS), default="comma")
    p.add_argument("--flowmap", help="catalogue map the valves deviate from (default: shipped)")
    p.add_argument("--truth", help="where to write the true valves (default LOG.truth.json)")
    p.set_defaults(func=lambda a: run_command(_cmd_practice, a))
