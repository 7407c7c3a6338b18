"""``progvalve tune`` and ``progvalve export``: the gain search, and the deployable parameter
set of a calibration, a tuning, both together, or the catalogue with the default gains.

The search is :func:`progvalve.tuning.tune`, the set :func:`progvalve.deploy.parameter_set`,
the functions the service calls; with ``--url`` the service runs the search and serves its
stored sets.
"""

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
    flowmap_sha256,
    note,
    out_dir,
    progress,
    read_flowmap,
    read_json,
    run_command,
    service_url,
    upload_flowmap,
    wait_job,
    write_json,
    write_text,
)
from progvalve.jsonsafe import finite

RESULT_KEYS = (
    "gains",
    "adaptation",
    "cost",
    "default_cost",
    "improvement",
    "validation",
    "best_metrics",
    "default_metrics",
    "history",
)
"""What ``tuning.json`` holds: the fields of the service's tuning record once done (history:
the cost of every evaluation, in order)."""


def _scenario(path: str, what: str) -> dict[str, Any]:
    from progvalve.config import RunConfig

    raw = read_json(path, what)
    if not isinstance(raw, dict):
        raise bad_input(f"{path}: a run config is a JSON object")
    RunConfig.from_dict(raw)  # a bad field: 2, naming it
    return raw


def _cmd_tune(args: argparse.Namespace) -> int:
    from progvalve.config import RunConfig
    from progvalve.deploy import controller_header
    from progvalve.tuning import CostWeights, check_tuning

    raw = _scenario(args.config, "run config")
    val_raw = _scenario(args.validate_on, "run config") if args.validate_on else None
    cfg = RunConfig.from_dict(raw)
    weights = CostWeights(tracking=args.tracking, energy=args.energy, chatter=args.chatter)
    if not 1 <= args.max_evals <= 200:
        raise bad_input(f"--max-evals must be within 1 … 200, got {args.max_evals}")
    check_tuning(cfg, weights, args.max_factor)  # names max_factor, weights, scenario.*
    out = out_dir(args.out)
    url = service_url(args)
    if url:
        result, doc, header, tuning_id = _tune_remote(args, url, raw, val_raw, weights)
    else:
        result, doc = _tune_here(args, cfg, val_raw, weights)
        header, tuning_id = controller_header(doc), None
    result = {"tuning_id": tuning_id, **{k: result.get(k) for k in RESULT_KEYS}}
    write_json(out / "scenario.json", RunConfig.from_dict(raw).to_dict())
    write_json(out / "tuning.json", finite(result))
    write_json(out / "gains.json", {"gains": result["gains"], "adaptation": result["adaptation"]})
    write_json(out / "controller.json", doc)
    write_text(out / "controller.h", header)
    from progvalve.plots import plot_tuning

    history = [{"cost": c if c is not None else math.nan} for c in result["history"] or []]
    plot_tuning(history, float(result["default_cost"]), out / "cost.png")
    print(json.dumps({"gains": result["gains"], "adaptation": result["adaptation"]}))
    note(
        args,
        f"cost {result['cost']:.4g} against {result['default_cost']:.4g} with the default gains "
        f"({100 * result['improvement']:.1f} % lower) after {len(result['history'])} evaluations",
    )
    if result.get("validation"):
        v = result["validation"]
        note(
            args,
            f"on the validation scenario: {v['cost_tuned']:.4g} against {v['cost_default']:.4g}",
        )
    note(
        args,
        f"wrote {out}/: gains.json, tuning.json, scenario.json, cost.png, "
        "controller.json, controller.h",
    )
    return EXIT_DONE


def _tune_here(
    args: argparse.Namespace, cfg: Any, val_raw: dict[str, Any] | None, weights: Any
) -> tuple[dict[str, Any], dict[str, Any]]:
    from progvalve.config import RunConfig
    from progvalve.tuning import evaluate, tune, tuned_config, validation_dict

    fm, data = read_flowmap(args.flowmap, args.max_current_ma)
    with progress(args, args.max_evals, "tuning", unit="run") as bar:

        def step(i: int, n: int, cost: float, best: float) -> None:
            bar.n = i
            bar.set_postfix(best=f"{best:.4g}", refresh=True)

        res = tune(
            cfg,
            weights=weights,
            max_factor=args.max_factor,
            max_evals=args.max_evals,
            flowmap=fm if args.flowmap else None,
            progress=step,
        )
    full = res.to_dict()
    result: dict[str, Any] = {**full, "history": [h["cost"] for h in full["history"]]}
    result["validation"] = None
    if val_raw is not None:
        vcfg = RunConfig.from_dict(val_raw)
        tuned, default = evaluate(vcfg, res.gains, res.adaptation, weights, flowmap=fm)
        result["validation"] = validation_dict(tuned, default)
    doc = _tuning_set(tuned_config(cfg, full), fm, data, cfg.to_dict())
    return result, doc


def _tuning_set(cfg: Any, fm: Any, data: bytes | None, scenario: dict[str, Any]) -> dict[str, Any]:
    from progvalve.deploy import parameter_set

    return parameter_set(
        catalogue=fm,
        catalogue_id=None,
        catalogue_sha256=flowmap_sha256(data),
        valve_maps=[fm] * 5,
        valve_sources=["catalogue"] * 5,
        config=cfg,
        provenance={"source": "tuning", "scenario": scenario},
    )


def _tune_remote(
    args: argparse.Namespace,
    url: str,
    raw: dict[str, Any],
    val_raw: dict[str, Any] | None,
    weights: Any,
) -> tuple[dict[str, Any], dict[str, Any], str, str]:
    import dataclasses

    with connect(url) as c:
        scenario = dict(raw)
        if args.flowmap:
            scenario["flowmap_id"] = upload_flowmap(c, args.flowmap, args.max_current_ma)
        body = {
            "scenario": scenario,
            "weights": dataclasses.asdict(weights),
            "max_evals": args.max_evals,
            "max_factor": args.max_factor,
            "validate_on": val_raw,
        }
        tid = c.create_tuning(body)["id"]
        rec = wait_job(args, c, "tunings", tid, f"tuning {tid}")
        doc = c.controller_json("tunings", tid)
        header = c.controller_h("tunings", tid).decode("utf-8")
    return rec, doc, header, tid


# -- export -----------------------------------------------------------------------------------


def _cmd_export(args: argparse.Namespace) -> int:
    out = out_dir(args.out)
    url = service_url(args)
    if url:
        doc, header = _export_remote(args, url)
    else:
        doc, header = _export_here(args)
    files = []
    if args.format in ("json", "both"):
        files.append(write_json(out / "controller.json", doc))
    if args.format in ("h", "both"):
        files.append(write_text(out / "controller.h", header))
    sources = sorted({v["source"] for v in doc["valves"]})
    note(
        args,
        f"parameter set of {doc['provenance'].get('source')}: valve maps "
        f"{', '.join(sources)}, gains from {doc['provenance'].get('gains_from', '?')}",
    )
    note(args, "wrote " + ", ".join(str(f) for f in files))
    return EXIT_DONE


def _job_id(value: str, what: str, key: str) -> str:
    """A service's job id: the value itself, or the id an output directory recorded."""
    d = Path(value)
    if not d.is_dir():
        return value
    rec = read_json(d / f"{what}.json", f"{what} record") if (d / f"{what}.json").is_file() else {}
    job = rec.get(key) if isinstance(rec, dict) else None
    if not job:
        raise bad_input(
            f"{value} was made on this computer, not by the service: export it without --url"
        )
    return str(job)


def _export_remote(args: argparse.Namespace, url: str) -> tuple[dict[str, Any], str]:
    if args.calibration and args.tuning:
        raise bad_input(
            "the service keeps a calibration's and a tuning's sets apart; combine them "
            "without --url, from the output directories of calibrate and tune"
        )
    if not (args.calibration or args.tuning):
        raise bad_input("with --url, name a stored set: --calibration ID or --tuning ID")
    if args.calibration:
        kind, job = "calibrations", _job_id(args.calibration, "calibration", "calibration_id")
    else:
        kind, job = "tunings", _job_id(args.tuning, "tuning", "tuning_id")
    with connect(url) as c:
        return c.controller_json(kind, job), c.controller_h(kind, job).decode("utf-8")


def _export_here(args: argparse.Namespace) -> tuple[dict[str, Any], str]:
    from progvalve.calibration import AmplifierSettings
    from progvalve.config import RunConfig
    from progvalve.deploy import controller_header, document_maps, parameter_set
    from progvalve.flowmap import parse_flowmap_csv
    from progvalve.tuning import tuned_config

    cfg = RunConfig()
    gains_from = "defaults"
    provenance: dict[str, Any] = {}
    if args.tuning:
        d = Path(args.tuning)
        for name in ("scenario.json", "tuning.json"):
            if not (d / name).is_file():
                raise bad_input(f"{args.tuning}: no {name}; give the --out directory of tune")
        scenario = read_json(d / "scenario.json", "scenario")
        cfg = tuned_config(RunConfig.from_dict(scenario), read_json(d / "tuning.json", "tuning"))
        gains_from = f"tuning {args.tuning}"
        provenance["scenario"] = scenario
    if args.calibration:
        d = Path(args.calibration)
        from progvalve.cli.calibrate import _calibration_doc

        cal = _calibration_doc(args.calibration)
        if not (d / "catalogue.csv").is_file():
            raise bad_input(
                f"{args.calibration}: no catalogue.csv; give the --out directory of calibrate"
            )
        cat_bytes = (d / "catalogue.csv").read_bytes()
        catalogue = parse_flowmap_csv(cat_bytes, name=str(cal["catalogue"]["name"]))
        doc = parameter_set(
            catalogue=catalogue,
            catalogue_id=cal["catalogue"]["flowmap_id"],
            catalogue_sha256=str(cal["catalogue"]["sha256"]),
            valve_maps=document_maps(cal),
            valve_sources=[str(v["source"]) for v in cal["valves"]],
            amplifier=[AmplifierSettings(**a) for a in cal["amplifier"]],
            config=cfg,
            provenance={
                **{k: v for k, v in cal["provenance"].items() if k != "progvalve_version"},
                "source": "calibration" + (" and tuning" if args.tuning else ""),
                "gains_from": gains_from,
                **provenance,
            },
            plant=cal.get("plant"),
        )
    else:
        fm, data = read_flowmap(args.flowmap, args.max_current_ma)
        doc = parameter_set(
            catalogue=fm,
            catalogue_id=None,
            catalogue_sha256=flowmap_sha256(data),
            valve_maps=[fm] * 5,
            valve_sources=["catalogue"] * 5,
            config=cfg,
            provenance={
                "source": "tuning" if args.tuning else "catalogue",
                "gains_from": gains_from,
                **provenance,
            },
        )
    return doc, controller_header(doc)


# -- parsers ----------------------------------------------------------------------------------


def add_commands(sub: Any) -> None:
    t = add_command(
        sub,
        "tune",
        help="tune the ARC gains of a scenario for tracking, energy and chatter",
        description="Searches k1, k2, k3, kp, the robust term and the adaptation rates of the "
        "scenario's run config, each within a factor of its value, for the lowest cost "
        "J = tracking·e_rms/e_ref + energy·E/E_ref + chatter·c/c_ref (each term 1 at the "
        "scenario's own gains). Writes the best gains (gains.json), the whole result "
        "(tuning.json), the scenario (scenario.json), the cost of every evaluation "
        "(cost.png) and the deployable set with the tuned gains (controller.json, "
        "controller.h). Prints the best gains as JSON.",
        examples=[
            'echo \'{"payload_kg": 25, "duration_s": 6.5}\' > scenario.json',
            "progvalve tune scenario.json --out tuned                    # weights 1, 0.2, 0.2",
            "progvalve tune scenario.json --energy 0 --chatter 0.5 --max-evals 60 --out tuned",
            "progvalve tune scenario.json --validate-on other.json --out tuned",
        ],
    )
    t.add_argument("config", help="run config JSON of the scenario to tune (or - for stdin)")
    t.add_argument("--out", required=True, help="output directory")
    t.add_argument("--tracking", type=float, default=1.0, help="weight of the rms tracking error")
    t.add_argument("--energy", type=float, default=0.2, help="weight of the supply energy")
    t.add_argument("--chatter", type=float, default=0.2, help="weight of the valve chatter")
    t.add_argument("--max-evals", type=int, default=40, help="most simulations (1 … 200)")
    t.add_argument(
        "--max-factor", type=float, default=4.0, help="each gain within ×/÷ this of its value"
    )
    t.add_argument("--validate-on", help="a second run config to check the tuned gains on")
    t.add_argument("--flowmap", help="catalogue flow-map CSV (default: the shipped map)")
    t.add_argument("--max-current-ma", type=float, help="max coil current of a current_ma map")
    t.set_defaults(func=lambda a: run_command(_cmd_tune, a))

    e = add_command(
        sub,
        "export",
        help="write a deployable parameter set (controller.json, controller.h)",
        description="Writes everything the controller on the machine needs: each valve's "
        "map, the amplifier settings, the gains and adaptation rates, the parameter bounds "
        "and the plant a calibration identified, as JSON and as a C header. From the output "
        "directories of calibrate and tune (together: the calibrated maps with the tuned "
        "gains), from the catalogue map with the default gains, or with --url the set the "
        "service stored for a calibration or a tuning.",
        examples=[
            "progvalve export --calibration cal --tuning tuned --out deploy   # both together",
            "progvalve export --flowmap vendor.csv --out deploy   # catalogue, default gains",
            "progvalve export --url http://127.0.0.1:8000 --calibration cal-3f2a9c0d1e4b "
            "--out deploy",
        ],
    )
    e.add_argument("--calibration", help="output directory of calibrate (with --url an id too)")
    e.add_argument("--tuning", help="output directory of tune (with --url an id too)")
    e.add_argument("--flowmap", help="catalogue map of a set without a calibration")
    e.add_argument("--max-current-ma", type=float, help="max coil current of a current_ma map")
    e.add_argument("--format", choices=["json", "h", "both"], default="both", help="which files")
    e.add_argument("--out", required=True, help="output directory")
    e.set_defaults(func=lambda a: run_command(_cmd_export, a))
