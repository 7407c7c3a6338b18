"""``progvalve calibrate`` and ``progvalve validate``: the valves from measured logs, and the
model checked against a log.

Both call the library functions the service calls (:func:`progvalve.calibration.calibrate_logs`,
:func:`progvalve.calibration.calibrated_set`, :func:`progvalve.deploy.parameter_set`,
:func:`progvalve.validation.validate_log`), or the service itself with ``--url``; the files
written are the same either way (docs/cli.md).
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from progvalve.cli._common import (
    EXIT_DONE,
    add_command,
    bad_input,
    connect,
    flowmap_sha256,
    note,
    out_dir,
    progress,
    read_channels,
    read_flowmap,
    read_json,
    read_log,
    run_command,
    service_url,
    upload_flowmap,
    upload_log,
    wait_job,
    write_json,
    write_text,
)
from progvalve.jsonsafe import finite

if TYPE_CHECKING:
    from progvalve.flowmap import FlowMap

FIT_MEANING = (
    "fit = 100·(1 − ‖y − ŷ‖/‖y − ȳ‖): 100 % predicts the measured pressure exactly, 0 % is no "
    "better than its mean, a negative fit is worse than the mean"
)


def map_file(valve: int) -> str:
    return f"valve{valve}_calibrated.csv"


# -- calibrate --------------------------------------------------------------------------------


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from progvalve.valves import RIG_HYSTERESIS_PCT, RIG_LAG_S

    lag_s = RIG_LAG_S if args.lag_ms is None else args.lag_ms * 1e-3
    play = RIG_HYSTERESIS_PCT if args.hysteresis_pct is None else args.hysteresis_pct
    for flag, v, hi in (("--lag-ms", lag_s * 1e3, 1000.0), ("--hysteresis-pct", play, 50.0)):
        if not (math.isfinite(v) and 0.0 <= v <= hi):
            raise bad_input(f"{flag} must be within 0 … {hi:g}, got {v:g}")
    if args.max_current_ma is not None and not (
        math.isfinite(args.max_current_ma) and args.max_current_ma > 0
    ):
        raise bad_input(f"--max-current-ma must be > 0, got {args.max_current_ma:g}")
    channels = read_channels(args.channels)
    catalogue, cat_bytes = read_flowmap(args.flowmap, args.max_current_ma)  # the same coils
    out = out_dir(args.out)
    url = service_url(args)
    if url:
        record, maps, amp_csv, doc, header = _calibrate_remote(args, url, channels, lag_s, play)
    else:
        record, maps, amp_csv, doc, header = _calibrate_here(
            args, channels, catalogue, cat_bytes, lag_s, play
        )
    write_text(out / "catalogue.csv", cat_bytes if cat_bytes is not None else catalogue.to_csv())
    for est, text in zip(record["valves"], maps, strict=True):
        path = out / map_file(int(est["valve"]))
        if text is not None:
            write_text(path, text)
        elif path.exists():
            path.unlink()  # a stale map of an earlier calibration into the same directory
    write_text(out / "amplifier.csv", amp_csv)
    write_json(out / "plant.json", record["plant"])
    write_json(out / "calibration.json", record)
    write_json(out / "controller.json", doc)
    write_text(out / "controller.h", header)
    from progvalve.flowmap import parse_flowmap_csv
    from progvalve.plots import plot_valve_calibration

    with progress(args, len(record["valves"]), "plots", unit="valve") as bar:
        for est, text in zip(record["valves"], maps, strict=True):
            cal = None if text is None else parse_flowmap_csv(text.encode(), name="calibrated")
            plot_valve_calibration(catalogue, cal, est, out / f"valve{est['valve']}.png")
            bar.update(1)
    report = calibration_report(record)
    write_text(out / "report.txt", report)
    note(args, report.rstrip())
    note(
        args,
        f"wrote {out}/: valve<i>_calibrated.csv, amplifier.csv, plant.json, "
        "calibration.json, controller.json, controller.h, report.txt, valve<i>.png",
    )
    print(
        json.dumps(
            {
                "calibration_id": record["calibration_id"],
                "out": str(out),
                "identified": [v["valve"] for v in record["valves"] if v["identified"]],
            }
        )
    )
    return EXIT_DONE


def _calibrate_here(
    args: argparse.Namespace,
    channels: Mapping[str, str] | None,
    catalogue: FlowMap,
    cat_bytes: bytes | None,
    lag_s: float,
    play: float,
) -> tuple[dict[str, Any], list[str | None], str, dict[str, Any], str]:
    from progvalve.calibration import (
        calibrate_logs,
        calibrated_set,
        calibration_provenance,
        estimate_dict,
        log_coverage_dict,
    )
    from progvalve.deploy import controller_header, parameter_set
    from progvalve.flowmap import parse_flowmap_csv

    names = [Path(p).name for p in args.logs]
    with progress(args, len(args.logs) + 1, "reading logs", unit="step") as bar:
        logs = []
        for path in args.logs:
            logs.append(read_log(path, args.max_current_ma, channels))
            bar.update(1)
        bar.set_description("fitting the valves and the plant")
        fit = calibrate_logs(logs, catalogue, lag_s=lag_s, hysteresis_pct=play)
        bar.update(1)
    sha = flowmap_sha256(cat_bytes)
    cat_label = f"{args.flowmap or 'library default'} sha256 {sha}"
    kind = "logs" if len(names) > 1 else "log"
    provenance = calibration_provenance(names, kind, cat_label)
    cs = calibrated_set(
        fit.result, catalogue, provenance=provenance, max_current_ma=args.max_current_ma
    )
    texts = [None if fm is None else fm.to_csv() for fm in cs.maps]
    # the maps as written, read back: what the service stores and its parameter sets hold
    stored = [
        catalogue
        if t is None
        else parse_flowmap_csv(t.encode(), name=f"{catalogue.name} calibrated valve {i}")
        for i, t in enumerate(texts, start=1)
    ]
    plant = fit.plant_parameters()
    record = {
        "calibration_id": None,
        "logs": names,
        "catalogue": {"name": catalogue.name, "file": args.flowmap, "sha256": sha},
        "max_current_ma": args.max_current_ma,
        "lag_s": lag_s,
        "hysteresis_pct": play,
        "valves": finite([estimate_dict(e) for e in fit.result.valves]),
        "n_samples": fit.result.n_samples,
        "rms_residual_lpm": finite(fit.result.rms_residual_lpm),
        "amplifier_settings": [_amp(a) for a in cs.amplifier],
        "plant": finite(plant),
        "log_coverage": [
            {"log": n, **finite(log_coverage_dict(c))} for n, c in zip(names, fit.logs, strict=True)
        ],
        "maps": [None if t is None else map_file(i) for i, t in enumerate(texts, start=1)],
    }
    doc = parameter_set(
        catalogue=catalogue,
        catalogue_id=None,
        catalogue_sha256=sha,
        valve_maps=stored,
        valve_sources=["catalogue" if t is None else "calibrated" for t in texts],
        amplifier=cs.amplifier,
        provenance={
            "source": "calibration",
            "source_logs": names,
            "calibrated_maps": record["maps"],
            "gains_from": "defaults",
        },
        plant=plant,
    )
    return record, texts, cs.amplifier_csv, doc, controller_header(doc)


def _amp(a: Any) -> dict[str, Any]:
    import dataclasses

    return finite(dataclasses.asdict(a))  # type: ignore[no-any-return]


def _calibrate_remote(
    args: argparse.Namespace,
    url: str,
    channels: Mapping[str, str] | None,
    lag_s: float,
    play: float,
) -> tuple[dict[str, Any], list[str | None], str, dict[str, Any], str]:
    names = [Path(p).name for p in args.logs]
    with connect(url) as c:
        fm_id = upload_flowmap(c, args.flowmap, args.max_current_ma) if args.flowmap else None
        with progress(args, len(args.logs), "uploading logs", unit="log") as bar:
            mids = []
            for path in args.logs:
                mids.append(
                    upload_log(
                        c,
                        path,
                        max_current_ma=args.max_current_ma,
                        flowmap_id=fm_id,
                        channels=channels,
                    )
                )
                bar.update(1)
        body: dict[str, Any] = {
            "measurement_ids": mids,
            "lag_s": lag_s,
            "hysteresis_pct": play,
            "flowmap_id": fm_id,
        }
        if args.max_current_ma is not None:
            body["max_current_ma"] = args.max_current_ma
        cal_id = c.create_calibration(body)["id"]
        rec = wait_job(args, c, "calibrations", cal_id, f"calibration {cal_id}")
        texts = [
            None if fid is None else c.flowmap_csv(fid).decode("utf-8")
            for fid in rec["flowmap_ids"]
        ]
        amp_csv = c.amplifier_csv(cal_id).decode("utf-8")
        doc = c.controller_json("calibrations", cal_id)
        header = c.controller_h("calibrations", cal_id).decode("utf-8")
    by_id = dict(zip(mids, names, strict=True))
    record = {
        "calibration_id": cal_id,
        "logs": names,
        "measurement_ids": mids,
        "catalogue": {
            "name": doc["catalogue"]["name"],
            "file": args.flowmap,
            "sha256": rec["flowmap_sha256"],
            "flowmap_id": fm_id,
        },
        "max_current_ma": args.max_current_ma,
        "lag_s": lag_s,
        "hysteresis_pct": play,
        "valves": rec["valves"],
        "n_samples": rec["n_samples"],
        "rms_residual_lpm": rec["rms_residual_lpm"],
        "amplifier_settings": rec["amplifier_settings"],
        "plant": rec["plant"],
        "log_coverage": [
            {"log": by_id.get(x["measurement_id"], x["measurement_id"]), **x}
            for x in rec.get("logs") or []
        ],
        "maps": [None if t is None else map_file(i) for i, t in enumerate(texts, start=1)],
    }
    return record, texts, amp_csv, doc, header


def _pm(value: float | None, std: float | None, scale: float = 1.0, digits: int = 2) -> str:
    if value is None:
        return "–"
    s = f"{scale * value:+.{digits}f}"
    return s if std is None else f"{s} ± {scale * std:.{digits}f}"


def _range(r: Sequence[float | None] | None) -> str:
    if not r or r[0] is None or r[1] is None:
        return "–"
    return f"{r[0]:.1f}–{r[1]:.1f}"


def calibration_report(record: Mapping[str, Any]) -> str:
    """The calibration's summary for people: per valve the estimate with its standard errors
    and coverage, what could not be identified and why, which log identified which valve,
    and the plant fitted with the valves."""
    logs = list(record["logs"])
    cat = record["catalogue"]
    lines = [
        f"Calibration of the five valves from {len(logs)} log{'s' if len(logs) > 1 else ''} "
        f"({', '.join(logs)}) on the catalogue map {cat['name']} (sha256 {cat['sha256'][:12]}…)"
        + (f", service calibration {record['calibration_id']}" if record["calibration_id"] else ""),
        f"{record['n_samples']} balance windows (head and rod); rms flow residual "
        f"{(record['rms_residual_lpm'] or float('nan')):.3g} L/min.",
        "",
        f"{'valve':<6}{'identified':<12}{'gain error (%)':<18}{'shift (%)':<18}"
        f"{'open samples':<14}{'command (%)':<14}{'ΔP (bar)':<12}",
    ]
    missing = []
    for v in record["valves"]:
        ok = bool(v["identified"])
        lines.append(
            f"{v['valve']:<6}{'yes' if ok else 'no':<12}"
            f"{(_pm(v['gain_error'], v['gain_error_std'], 100.0) if ok else '–'):<18}"
            f"{(_pm(v['deadband_shift_pct'], v['deadband_shift_std_pct']) if ok else '–'):<18}"
            f"{v['n_open_samples']:<14}{_range(v['command_range_pct']):<14}"
            f"{_range(v['dp_range_bar']):<12}"
        )
        if not ok:
            missing.append(f"  valve {v['valve']}: {v['reason']}; it keeps its catalogue map")
    lines.append("")
    if missing:
        lines.append("Not identified:")
        lines += missing
    else:
        lines.append("Every valve was identified.")
    cov = record.get("log_coverage") or []
    if cov:
        lines += ["", "Which log identified which valve (✓: that log alone opened it far enough):"]
        width = max(len(str(x["log"])) for x in cov) + 2
        lines.append(f"{'log':<{width}}{'windows':<9}" + "".join(f"v{i}  " for i in range(1, 6)))
        for x in cov:
            marks = "".join(("✓" if vv["identifiable"] else "—") + "   " for vv in x["valves"])
            lines.append(f"{x['log']!s:<{width}}{x['n_windows']:<9}{marks}")
    p = record.get("plant")
    if p:
        lines += [
            "",
            "Plant fitted with the valves (standard errors from the fit):",
            f"  effective bulk modulus  {p['beta_e_pa'] / 1e5:.0f} ± "
            f"{(p['beta_e_std_pa'] or 0) / 1e5:.0f} bar",
            f"  entrained air           {1e3 * p['air_fraction']:.2f} ± "
            f"{1e3 * (p['air_fraction_std'] or 0):.2f} ‰",
            f"  leakage across piston   {p['leakage_m3_s_pa']:.3g} ± "
            f"{p['leakage_std_m3_s_pa'] or 0:.2g} m³/(s·Pa)",
            f"  sensor delay            {1e3 * p['sensor_delay_s']:.2f} ± "
            f"{1e3 * (p['sensor_delay_std_s'] or 0):.2f} ms",
            f"  valve lag, play stated  {1e3 * p['lag_s']:g} ms, {p['hysteresis_pct']:g} %",
        ]
    lines += [
        "",
        "The standard errors treat the balance windows as independent: they are optimistic.",
        "Validate on a log the calibration did not see (progvalve validate) for an honest figure.",
    ]
    return "\n".join(lines) + "\n"


# -- validate ---------------------------------------------------------------------------------


def _cmd_validate(args: argparse.Namespace) -> int:
    if args.calibration and args.flowmap:
        raise bad_input("give --calibration or --flowmap, not both")
    channels = read_channels(args.channels)
    out = out_dir(args.out)
    url = service_url(args)
    res = _validate_remote(args, url, channels) if url else _validate_here(args, channels)
    summary = {k: v for k, v in res.items() if k not in ("columns", "fields")}
    write_json(out / "validation.json", summary)
    from progvalve.plots import plot_validation

    cols = res["columns"]
    plot_validation(cols, res, out / "validation.png")
    names = [
        "t_s",
        "p1_meas_pa",
        "p1_pred_pa",
        "p2_meas_pa",
        "p2_pred_pa",
        *(f"qv{i}_m3_s" for i in range(1, 6)),
    ]
    rows = [",".join(names)]
    for k in range(len(cols["t_s"])):
        rows.append(",".join("" if cols[n][k] is None else repr(float(cols[n][k])) for n in names))
    write_text(out / "validation.csv", "\n".join(rows) + "\n")
    print(json.dumps(summary))

    def pct(v: float | None) -> str:
        return "–" if v is None else f"{v:.1f} %"

    sources = sorted({m["source"] for m in res["maps"]})
    note(
        args,
        f"fit P1 (head) {pct(res['fit_p1_pct'])}, P2 (rod) {pct(res['fit_p2_pct'])}; "
        f"rms error {res['rmse_p1_pa'] / 1e5:.2f} / {res['rmse_p2_pa'] / 1e5:.2f} bar "
        f"over {res['n_samples']} samples",
    )
    note(args, FIT_MEANING)
    note(
        args,
        f"maps: {', '.join(sources)}; plant: {res['plant']['profile']} profile, "
        f"{res['plant']['source']} parameters (the replay starts from the log's first "
        "pressures and follows its angle and commands)",
    )
    note(
        args, f"wrote {out / 'validation.png'}, {out / 'validation.json'}, {out / 'validation.csv'}"
    )
    return EXIT_DONE


def _calibration_doc(path: str) -> dict[str, Any]:
    d = Path(path)
    if not (d / "controller.json").is_file():
        raise bad_input(
            f"{path}: not a calibration directory (no controller.json); give the --out "
            "directory of progvalve calibrate"
        )
    doc = read_json(d / "controller.json", "parameter set")
    if not isinstance(doc, dict) or "valves" not in doc:
        raise bad_input(f"{d / 'controller.json'}: not a parameter set of progvalve")
    return doc


def _validate_here(args: argparse.Namespace, channels: Mapping[str, str] | None) -> dict[str, Any]:

    from progvalve.deploy import document_maps
    from progvalve.validation import replay_description, replay_plant, replay_start, validate_log

    fitted = None
    if args.calibration:
        doc = _calibration_doc(args.calibration)
        maps: Sequence[Any] = document_maps(doc)
        sources = [str(v["source"]) for v in doc["valves"]]
        fitted = doc.get("plant")
    else:
        cat, _ = read_flowmap(args.flowmap, args.max_current_ma)
        maps, sources = [cat] * 5, ["catalogue"] * 5
    plant = replay_plant(args.profile, fitted)
    log = read_log(args.log, args.max_current_ma, channels)
    with progress(args, 1, "replaying the log through the model", unit="log") as bar:
        res = validate_log(log.series, maps, plant=plant)
        bar.update(1)
    cols = {k: finite(v.tolist()) for k, v in res.series.items()}
    return {
        "log": Path(args.log).name,
        "calibration": args.calibration,
        **replay_description(maps, sources, plant, fitted is not None),
        "n_samples": int(res.t_s.size),
        "fit_p1_pct": finite(res.fit_p1_pct),
        "fit_p2_pct": finite(res.fit_p2_pct),
        "rmse_p1_pa": res.rmse_p1_pa,
        "rmse_p2_pa": res.rmse_p2_pa,
        "initial_state": replay_start(res, log.series, plant),
        "fields": list(cols),
        "columns": cols,
        "measurement_id": None,
        "calibration_id": None,
    }


def _validate_remote(
    args: argparse.Namespace, url: str, channels: Mapping[str, str] | None
) -> dict[str, Any]:
    cal_id = None
    if args.calibration:
        d = Path(args.calibration)
        if d.is_dir():
            rec = (
                read_json(d / "calibration.json", "calibration record")
                if (d / "calibration.json").is_file()
                else {}
            )
            cal_id = rec.get("calibration_id") if isinstance(rec, dict) else None
            if not cal_id:
                raise bad_input(
                    f"{args.calibration} was calibrated on this computer, not by the service: "
                    "validate it without --url, or calibrate with --url first"
                )
        else:
            cal_id = args.calibration  # a calibration id of the service
    with connect(url) as c:
        fm_id = upload_flowmap(c, args.flowmap, args.max_current_ma) if args.flowmap else None
        mid = upload_log(
            c, args.log, max_current_ma=args.max_current_ma, flowmap_id=None, channels=channels
        )
        body: dict[str, Any] = {"measurement_id": mid, "profile": args.profile}
        if cal_id:
            body["calibration_id"] = cal_id
        if fm_id:
            body["flowmap_id"] = fm_id
        with progress(args, 1, "replaying the log through the model", unit="log") as bar:
            res = c.validate(body)
            bar.update(1)
    return {
        "log": Path(args.log).name,
        "calibration": args.calibration,
        **{k: v for k, v in res.items() if k not in ("measurement_id", "calibration_id")},
        "measurement_id": mid,
        "calibration_id": cal_id,
    }


# -- parsers ----------------------------------------------------------------------------------


def add_commands(sub: Any) -> None:
    c = add_command(
        sub,
        "calibrate",
        help="calibrate the five valves from measured logs of one machine",
        description="Fits every valve's gain error and dead-band shift, and the plant's bulk "
        "modulus, entrained air, leakage and sensor delay, to one or several measured logs "
        "of one machine (CSV, MATLAB, HDF5, Parquet, TDMS or MF4), fitted together. Writes "
        "the calibrated map of each identified valve (valve<i>_calibrated.csv), the "
        "amplifier settings (amplifier.csv), the fitted plant (plant.json), the whole "
        "result (calibration.json), the deployable parameter set (controller.json and the C "
        "header controller.h), a plot of each valve's fit (valve<i>.png) and a summary with "
        "the uncertainties (report.txt).",
        examples=[
            "progvalve calibrate rig.csv --max-current-ma 800 --out cal   # commands in mA",
            "progvalve calibrate mon.csv tue.mf4 --flowmap vendor.csv --out cal   # two logs",
            "progvalve calibrate rig.parquet --channels map.json --out cal   # logger's names",
            "progvalve calibrate rig.csv --url http://127.0.0.1:8000 --out cal   # on a service",
        ],
    )
    c.add_argument("logs", nargs="+", metavar="LOG", help="measured log files of the machine")
    c.add_argument("--out", required=True, help="output directory")
    c.add_argument(
        "--flowmap", help="catalogue flow-map CSV of the valves (default: the shipped map)"
    )
    c.add_argument(
        "--max-current-ma",
        type=float,
        help="full-scale coil current: reads u*_ma commands (and a current_ma map), gives the "
        "amplifier settings in mA",
    )
    c.add_argument(
        "--channels", help='JSON file mapping project names to the log\'s own: {"t_s": "Zeit"}'
    )
    c.add_argument("--lag-ms", type=float, help="the valves' lag from their data sheet (default 6)")
    c.add_argument("--hysteresis-pct", type=float, help="the valves' play, full width (default 2)")
    c.set_defaults(func=lambda a: run_command(_cmd_calibrate, a))

    v = add_command(
        sub,
        "validate",
        help="replay a log through the model: fit %% per chamber and a plot",
        description="Replays a measured log's angle and commands through the valve and "
        "chamber model and compares the predicted chamber pressures with the measured ones. "
        f"The {FIT_MEANING}. With --calibration the calibrated maps and the fitted plant "
        "replay the log; with --flowmap (or neither) the catalogue map and the nominal plant. "
        "Prints the fits as JSON; writes validation.png, validation.json and validation.csv.",
        examples=[
            "progvalve validate fresh.csv --calibration cal --out val   # after calibrate",
            "progvalve validate fresh.csv --flowmap vendor.csv --out val-catalogue",
            "progvalve validate fresh.csv --calibration cal --profile ideal --out val-ideal",
        ],
    )
    v.add_argument("log", help="measured log file (best one the calibration did not see)")
    v.add_argument(
        "--calibration",
        help="output directory of progvalve calibrate (with --url also a calibration id)",
    )
    v.add_argument("--flowmap", help="a catalogue flow-map CSV for all five valves")
    v.add_argument(
        "--profile",
        choices=["rig", "ideal"],
        default="rig",
        help="rig (default: valve lag, air, leakage, reliefs) or ideal (eq. 2 and 3 alone)",
    )
    v.add_argument("--max-current-ma", type=float, help="full-scale coil current of u*_ma logs")
    v.add_argument("--channels", help="JSON file mapping project names to the log's own")
    v.add_argument("--out", default="out/validation", help="output directory")
    v.set_defaults(func=lambda a: run_command(_cmd_validate, a))
