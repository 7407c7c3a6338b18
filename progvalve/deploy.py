"""A deployable controller parameter set: everything the controller on the machine needs.

:func:`controller_document` gathers, from the library's own objects, the catalogue map's
identity, each valve's (calibrated) flow map as a table, the amplifier settings, the gains and
adaptation rates, the parameter bounds of paper Assumptions 1-3 and where they came from, with
the unit of every number (docs/service/api.md, §Deployable parameter sets).
:func:`controller_header` prints the same document as a C header: ``static const`` arrays,
``#define``\\ s for their sizes and a comment with the provenance, every number with the 17
significant digits that give back the same double.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from progvalve import __version__
from progvalve.arc import ThetaBounds
from progvalve.boom import BoomParams
from progvalve.calibration import AmplifierSettings, amplifier_settings
from progvalve.config import Adaptation, Gains, RunConfig
from progvalve.errors import ConfigError
from progvalve.flowmap import FlowMap
from progvalve.valves import N_VALVES, VALVE_NAMES
from progvalve.vocabulary import FIELD_UNITS

FORMAT = "progvalve-controller/1"
"""Name and version of the document's layout."""

UNITS: dict[str, str] = {
    "valves[].command_pct": "%",
    "valves[].dp_pa": "Pa",
    "valves[].q_m3_s": "m³/s",
    "amplifier[].threshold_pct": "%",
    "amplifier[].max_pct": "%",
    "amplifier[].rated_flow_lpm": "L/min",
    "amplifier[].rated_dp_bar": "bar",
    "amplifier[].rated_command_pct": "%",
    "amplifier[].threshold_ma": "mA",
    "amplifier[].max_ma": "mA",
    "amplifier[].rated_command_ma": "mA",
    **FIELD_UNITS,
    "adaptation.theta0[0]": "1",
    "adaptation.theta0[1]": "rad/s²",
    "adaptation.theta0[2]": "m³/s",
    "adaptation.theta0[3]": "m³/s",
    "adaptation.gamma_valve": "1/s",
    "theta_bounds.lo[0]": "1",
    "theta_bounds.lo[1]": "rad/s²",
    "theta_bounds.lo[2]": "m³/s",
    "theta_bounds.lo[3]": "m³/s",
    "theta_bounds.hi[0]": "1",
    "theta_bounds.hi[1]": "rad/s²",
    "theta_bounds.hi[2]": "m³/s",
    "theta_bounds.hi[3]": "m³/s",
    "theta_bounds.q": "m³/s",
    "plant.beta_e_pa": "Pa",
    "plant.beta_e_std_pa": "Pa",
    "plant.air_fraction": "1",
    "plant.air_fraction_std": "1",
    "plant.leakage_m3_s_pa": "m³/(s·Pa)",
    "plant.leakage_std_m3_s_pa": "m³/(s·Pa)",
    "plant.sensor_delay_s": "s",
    "plant.sensor_delay_std_s": "s",
    "plant.lag_s": "s",
    "plant.hysteresis_pct": "%",
}
"""Unit of every number of the document, by its path (``[]``: each entry of a list)."""


def controller_document(
    *,
    catalogue: FlowMap,
    catalogue_id: str | None,
    catalogue_sha256: str,
    valve_maps: Sequence[FlowMap],
    valve_sources: Sequence[str],
    amplifier: Sequence[AmplifierSettings],
    gains: Gains,
    adaptation: Adaptation,
    bounds: ThetaBounds,
    provenance: Mapping[str, Any],
    plant: Mapping[str, float] | None = None,
    datasheet: Mapping[str, float] | None = None,
) -> dict[str, Any]:
    """The parameter set as a JSON-ready dict (a pure function of its arguments).

    ``valve_maps`` are the five valves' maps (the calibrated map of an identified valve, else
    the catalogue), ``valve_sources`` says which, per valve (e.g. ``"calibrated"`` or
    ``"catalogue"``); ``provenance`` is merged after the progvalve version. ``plant`` is what
    a calibration from a measured log identified of the machine (effective bulk modulus,
    entrained air, leakage, sensor delay, with standard errors, and the valves' lag and play
    it assumed; :meth:`~progvalve.calibration.LogCalibration.plant_parameters`), ``null`` in
    the document when there is none. ``gains`` are those the controller runs with, every
    profile default resolved (:meth:`~progvalve.config.Gains.resolved`); ``datasheet`` the
    valves' lag and play the controller's loops were designed for
    (:meth:`~progvalve.config.Datasheet.resolved`), ``null`` when not given.
    """
    if len(valve_maps) != N_VALVES or len(valve_sources) != N_VALVES:
        raise ConfigError("valve_maps", f"need exactly {N_VALVES} valves, got {len(valve_maps)}")
    if len(amplifier) != N_VALVES:
        raise ConfigError("amplifier", f"need exactly {N_VALVES} valves, got {len(amplifier)}")
    valves = [
        {
            "valve": i + 1,
            "name": VALVE_NAMES[i],
            "source": valve_sources[i],
            "map_name": fm.name,
            "command_pct": [float(v) for v in fm.command_pct],
            "dp_pa": [float(v) for v in fm.dp_pa],
            "q_m3_s": [[float(v) for v in row] for row in fm.q_m3_s],
        }
        for i, fm in enumerate(valve_maps)
    ]
    return {
        "format": FORMAT,
        "provenance": {"progvalve_version": __version__, **dict(provenance)},
        "catalogue": {
            "flowmap_id": catalogue_id,
            "sha256": catalogue_sha256,
            "name": catalogue.name,
        },
        "valves": valves,
        "amplifier": [dataclasses.asdict(a) for a in amplifier],
        "gains": dataclasses.asdict(gains),
        "adaptation": {
            "gamma": list(adaptation.gamma),
            "gamma_q": adaptation.gamma_q,
            "theta0": list(adaptation.theta0),
            "flow_errors": adaptation.flow_errors,
            "gamma_valve": adaptation.gamma_valve,
        },
        "theta_bounds": bounds.to_dict(),
        "datasheet": None if datasheet is None else {k: float(v) for k, v in datasheet.items()},
        "plant": None if plant is None else {k: float(v) for k, v in plant.items()},
        "units": dict(UNITS),
    }


def parameter_set(
    *,
    catalogue: FlowMap,
    catalogue_id: str | None,
    catalogue_sha256: str,
    valve_maps: Sequence[FlowMap],
    valve_sources: Sequence[str],
    amplifier: Sequence[AmplifierSettings] | None = None,
    config: RunConfig | None = None,
    provenance: Mapping[str, Any],
    plant: Mapping[str, float] | None = None,
    boom: BoomParams | None = None,
) -> dict[str, Any]:
    """:func:`controller_document` with the gains (profile defaults resolved), adaptation
    rates, valve datasheet and parameter bounds of the run config ``config`` (default: the
    defaults) on ``boom`` (default: the reference
    boom), and the amplifier settings of the valves' maps where ``amplifier`` is None: the one
    assembly of a calibration's, a tuning's or a combined set, in the service and on the
    command line."""
    cfg = config or RunConfig()
    amps = (
        list(amplifier)
        if amplifier is not None
        else [amplifier_settings(fm, i + 1) for i, fm in enumerate(valve_maps)]
    )
    return controller_document(
        catalogue=catalogue,
        catalogue_id=catalogue_id,
        catalogue_sha256=catalogue_sha256,
        valve_maps=valve_maps,
        valve_sources=valve_sources,
        amplifier=amps,
        gains=cfg.gains.resolved(cfg.profile),
        adaptation=cfg.adaptation,
        bounds=ThetaBounds.from_config(boom or BoomParams(), cfg),
        provenance=provenance,
        plant=plant,
        datasheet=cfg.datasheet.resolved(cfg.profile),
    )


def document_maps(doc: Mapping[str, Any]) -> tuple[FlowMap, ...]:
    """The five valves' maps of a parameter set (:func:`controller_document`), as flow maps:
    the same numbers, so a replay or a run with them is the set's."""
    return tuple(
        FlowMap(
            name=str(v["map_name"]),
            command_pct=np.asarray(v["command_pct"], dtype=np.float64),
            dp_pa=np.asarray(v["dp_pa"], dtype=np.float64),
            q_m3_s=np.asarray(v["q_m3_s"], dtype=np.float64),
        )
        for v in doc["valves"]
    )


# -- C header -----------------------------------------------------------------------------


def c_identifier(text: str) -> str:
    """``text`` as a C identifier: letters, digits and ``_`` only, not starting with a digit."""
    ident = re.sub(r"[^A-Za-z0-9_]", "_", text)
    return ident if ident and not ident[0].isdigit() else f"_{ident}"


def c_number(v: float) -> str:
    """A double as a C literal that reads back as the same double (17 significant digits)."""
    if not math.isfinite(v):
        raise ConfigError("value", f"cannot write a non-finite number in C: {v!r}")
    return f"{v:.17g}" if any(c in f"{v:.17g}" for c in ".e") else f"{v:.17g}.0"


def _comment(text: str) -> str:
    """Text safe inside a ``/* */`` comment (no comment terminator, one line)."""
    return text.replace("*/", "* /").replace("\n", " ").replace("\r", " ")


def _array(name: str, values: Sequence[float]) -> str:
    return f"static const double {name}[{len(values)}] = {{{', '.join(map(c_number, values))}}};"


def controller_header(doc: Mapping[str, Any], guard: str = "PROGVALVE_CONTROLLER_H") -> str:
    """The document of :func:`controller_document` as a C header (C99)."""
    p = c_identifier("PV")
    guard = c_identifier(guard).upper()
    prov = doc["provenance"]
    lines = [
        "/* Controller parameter set for the programmable-valve boom, written by progvalve.",
        *(f" * {_comment(str(k))}: {_comment(str(v))}" for k, v in prov.items()),
        f" * catalogue flow map: {_comment(str(doc['catalogue']['flowmap_id']))} "
        f"sha256 {_comment(str(doc['catalogue']['sha256']))}",
        " * Units: flow maps command %, pressure drop Pa, flow m^3/s (q[i][j]: i-th dp, j-th",
        " * command); gains and rates SI as named in the JSON document of the same set.",
        " */",
        f"#ifndef {guard}",
        f"#define {guard}",
        "",
        f"#define {p}_N_VALVES {N_VALVES}",
    ]
    for v in doc["valves"]:
        n = v["valve"]
        lines.append(f"/* valve {n}: {_comment(v['name'])}, {_comment(v['source'])} map */")
        lines.append(f"#define {p}_V{n}_N_CMD {len(v['command_pct'])}")
        lines.append(f"#define {p}_V{n}_N_DP {len(v['dp_pa'])}")
        lines.append(_array(f"{p.lower()}_v{n}_command_pct", v["command_pct"]))
        lines.append(_array(f"{p.lower()}_v{n}_dp_pa", v["dp_pa"]))
        rows = ", ".join("{" + ", ".join(map(c_number, r)) + "}" for r in v["q_m3_s"])
        lines.append(
            f"static const double {p.lower()}_v{n}_q_m3_s"
            f"[{p}_V{n}_N_DP][{p}_V{n}_N_CMD] = {{{rows}}};"
        )
    amp_fields = [k for k in doc["amplifier"][0] if k != "valve"] if doc["amplifier"] else []
    for k in amp_fields:
        vals = [a[k] for a in doc["amplifier"]]
        if all(x is not None for x in vals):
            lines.append(_array(f"{p.lower()}_amp_{c_identifier(k)}", [float(x) for x in vals]))
    for k, v in doc["gains"].items():
        lines.append(f"#define {p}_GAIN_{c_identifier(k).upper()} {c_number(float(v))}")
    ad = doc["adaptation"]
    lines.append(_array(f"{p.lower()}_gamma", ad["gamma"]))
    lines.append(_array(f"{p.lower()}_theta0", ad["theta0"]))
    lines.append(f"#define {p}_GAMMA_Q {c_number(float(ad['gamma_q']))}")
    lines.append(f"#define {p}_GAMMA_VALVE {c_number(float(ad['gamma_valve']))}")
    lines.append(f"#define {p}_FLOW_ERRORS_PER_VALVE {int(ad['flow_errors'] == 'per_valve')}")
    tb = doc["theta_bounds"]
    lines.append(_array(f"{p.lower()}_theta_lo", tb["lo"]))
    lines.append(_array(f"{p.lower()}_theta_hi", tb["hi"]))
    lines.append(_array(f"{p.lower()}_theta_q_bounds", tb["q"]))
    if doc.get("datasheet"):
        lines.append("/* the valves' datasheet lag and play the loops were designed for (SI) */")
        for k, v in doc["datasheet"].items():
            lines.append(f"#define {p}_DATASHEET_{c_identifier(k).upper()} {c_number(float(v))}")
    if doc.get("plant"):
        lines.append("/* the machine's plant parameters identified with the valves (SI) */")
        for k, v in doc["plant"].items():
            name = f"{p}_PLANT_{c_identifier(k).upper()}"
            if v is None or not math.isfinite(float(v)):
                # a standard deviation the fit could not bound (its parameter at a bound of
                # its box, or not seen by the data): no number to define
                lines.append(f"/* {name}: not determined by the logs */")
            else:
                lines.append(f"#define {name} {c_number(float(v))}")
    lines += ["", f"#endif /* {guard} */", ""]
    return "\n".join(lines)


__all__ = [
    "FORMAT",
    "UNITS",
    "c_identifier",
    "c_number",
    "controller_document",
    "controller_header",
    "document_maps",
    "parameter_set",
]
