"""Deployable parameter sets of calibrations and tunings: fetch the stored parts, build with
:func:`progvalve.deploy.controller_document`.

A calibration gives its calibrated maps (the catalogue map for a valve it could not identify),
its amplifier settings and the gains and rates of its source runs (the defaults when they
differ); a tuning gives its tuned gains and rates on its scenario's catalogue map.
"""

from __future__ import annotations

from typing import Any

import progvalve
from progvalve.calibration import AmplifierSettings
from progvalve.config import RunConfig
from progvalve.deploy import parameter_set
from progvalve.flowmap import FlowMap, parse_flowmap_csv
from progvalve.tuning import tuned_config
from progvalve.valves import N_VALVES
from progvalve_server import services
from progvalve_server.exceptions import ConflictError, NotFoundError
from progvalve_server.storage import Repository


def stored_flowmap(repo: Repository, flowmap_id: str | None) -> FlowMap:
    """A stored map as a :class:`FlowMap` (the library's default map for None)."""
    if flowmap_id is None:
        return progvalve.load_default_flowmap()
    data, name, max_ma = services.flowmap_source(repo, flowmap_id)
    return parse_flowmap_csv(data, name=name, max_current_ma=max_ma, max_bytes=max(len(data), 1))


def _runs_config(repo: Repository, run_ids: list[str]) -> tuple[RunConfig, bool]:
    """The config whose gains and rates the source runs share, and whether they share them."""
    configs = []
    for rid in run_ids:
        try:
            configs.append(RunConfig.from_dict(repo.get_run(rid).config))
        except NotFoundError:
            continue
    if not configs:
        return RunConfig(), False
    first = configs[0]
    same = all(c.gains == first.gains and c.adaptation == first.adaptation for c in configs)
    return (first if same else RunConfig()), same


def calibration_maps(repo: Repository, calibration_id: str) -> tuple[list[FlowMap], list[str]]:
    """A finished calibration's five maps and, per valve, ``calibrated`` or ``catalogue``
    (a valve it could not identify, or whose calibrated map was deleted since)."""
    rec = repo.get_calibration(calibration_id)
    if rec.status != "done" or rec.result is None:
        raise ConflictError(f"calibration {calibration_id!r} is {rec.status}")
    catalogue = stored_flowmap(repo, rec.result.get("catalogue_flowmap_id"))
    maps: list[FlowMap] = []
    sources: list[str] = []
    for fm_id in rec.result["flowmap_ids"]:
        if fm_id is not None and repo.flowmap_exists(fm_id):
            maps.append(stored_flowmap(repo, fm_id))
            sources.append("calibrated")
        else:
            maps.append(catalogue)
            sources.append("catalogue" if fm_id is None else "catalogue (calibrated map deleted)")
    return maps, sources


def calibration_document(repo: Repository, calibration_id: str) -> dict[str, Any]:
    """The parameter set of a finished calibration (409 before it is done)."""
    rec = repo.get_calibration(calibration_id)
    if rec.status != "done" or rec.result is None:
        raise ConflictError(f"calibration {calibration_id!r} is {rec.status}")
    res, req = rec.result, rec.request
    cat_id = res.get("catalogue_flowmap_id")
    catalogue = stored_flowmap(repo, cat_id)
    maps, sources = calibration_maps(repo, calibration_id)
    run_ids = list(req.get("run_ids") or [])
    cfg, shared = _runs_config(repo, run_ids)
    return parameter_set(
        catalogue=catalogue,
        catalogue_id=cat_id,
        # the stored map's bytes (the result's own hash is of the re-written CSV for the
        # library's default map)
        catalogue_sha256=str(req.get("flowmap_sha256") or services.flowmap_sha256(repo, cat_id)),
        valve_maps=maps,
        valve_sources=sources,
        amplifier=[AmplifierSettings(**a) for a in res["amplifier_settings"]],
        config=cfg,
        provenance={
            "source": "calibration",
            "calibration_id": rec.id,
            "created_at": rec.created_at,
            "finished_at": rec.finished_at,
            "source_runs": run_ids,
            "source_measurements": list(req.get("measurement_ids") or []),
            "calibrated_flowmap_ids": list(res["flowmap_ids"]),
            "gains_from": "source runs" if shared else "defaults",
        },
        plant=res.get("plant"),
    )


def tuning_document(repo: Repository, tuning_id: str) -> dict[str, Any]:
    """The parameter set of a finished tuning: its tuned gains on its scenario's map."""
    rec = repo.get_tuning(tuning_id)
    if rec.status != "done" or not rec.result:
        raise ConflictError(f"tuning {tuning_id!r} is {rec.status}")
    cfg = tuned_config(RunConfig.from_dict(rec.request["scenario"]), rec.result)
    catalogue = stored_flowmap(repo, cfg.flowmap_id)
    return parameter_set(
        catalogue=catalogue,
        catalogue_id=cfg.flowmap_id,
        catalogue_sha256=services.flowmap_sha256(repo, cfg.flowmap_id),
        valve_maps=[catalogue] * N_VALVES,
        valve_sources=["catalogue"] * N_VALVES,
        config=cfg,
        provenance={
            "source": "tuning",
            "tuning_id": rec.id,
            "created_at": rec.created_at,
            "finished_at": rec.finished_at,
            "source_runs": [],
            "source_measurements": [],
            "scenario": rec.request["scenario"],
        },
    )
