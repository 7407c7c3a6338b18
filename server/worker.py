"""Code that runs inside the worker processes (the local pool's, or a Dask cluster's).

Imported by the workers, so it imports the domain library and numpy only (no web framework,
no 3D scene). Three jobs: :func:`run_job` (one :func:`progvalve.simulate` call),
:func:`calibrate_job` and :func:`tune_job`. Each gets its inputs in one picklable record and
returns a picklable result; nothing here reads the store. Progress leaves the worker through
the job's :class:`~progvalve_server.channel.JobLink` at most every ``progress_interval_s`` of wall
time, and cancellation arrives through it (polled about every 50 ms of wall time). A run's last live
values also come back in its result, so even a run of a few milliseconds reports them.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import os
import time
import traceback
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, BinaryIO

import numpy as np

import progvalve
from progvalve.calibration import (
    calibrate,
    calibrate_logs,
    calibrated_set,
    calibration_provenance,
    estimate_dict,
    log_coverage_dict,
)
from progvalve.flowmap import FlowMap, parse_flowmap_csv
from progvalve.tuning import CostWeights, evaluate, tune, validation_dict
from progvalve_server import orphans, series_archive
from progvalve_server.channel import JobLink, LinkClient

PROGRESS_EVERY_SIM_S = 0.05
"""Simulated-time grid of the progress hook: live rows come at multiples of 50 ms of simulated
time. The engine runs in chunks of as many of these as take about the progress interval of
wall time (``hook_wall_s`` of :func:`progvalve.simulate`), so a compiled 12 s run stops for
its hooks a few times, not 240, and a slow run still gives live values many times a
second."""
CANCEL_POLL_S = 0.05
"""Wall-clock interval between two looks at the cancellation flag."""


@dataclass(frozen=True)
class JobInputs:
    """Everything a worker needs for one run (picklable)."""

    run_id: str
    config: dict[str, Any]
    flowmap_csv: bytes | None
    """The catalogue map's original CSV; None = the library's default map."""
    flowmap_name: str
    max_current_ma: float | None
    progress_interval_s: float
    link: JobLink | None = None
    """Where progress ``(fraction, row)`` goes and cancellation comes from; None = neither."""
    valve_flowmaps: tuple[tuple[bytes, str, float | None] | None, ...] | None = None
    """(CSV, name, max current) of the map the controller uses for each valve (None = the
    catalogue map), from the run's ``valve_flowmap_ids``; the true valves keep the catalogue."""


@dataclass(frozen=True)
class JobResult:
    """Outcome of one job; the series come back already compressed (a ``pvs1`` archive,
    :mod:`progvalve_server.series_archive`)."""

    status: str
    metrics: dict[str, Any] | None
    error: str | None
    wall_s: float
    series_npz: bytes | None = None
    n_rows: int = 0
    final: dict[str, Any] | None = None
    """The last live values, ``{"fraction": f, "row": {...}}`` (None if none were logged)."""


WORKER_NICENESS = 10
"""Workers run at a lower CPU priority than the API process, which stays responsive
(``PROGVALVE_WORKER_NICENESS`` in a worker's environment overrides it)."""
NICENESS_ENV = "PROGVALVE_WORKER_NICENESS"


def init_worker() -> None:
    """Start-up of a pool process: lower its priority, exit when the service dies, and load
    the compiled kernels if their cache (``PROGVALVE_CACHE_DIR``) is built. It never waits
    for a build: until the service's build (:mod:`progvalve_server.engine`) is done, runs go
    on the uncompiled engine, with the same results (:func:`progvalve.warmup.run_steps`)."""
    niceness = WORKER_NICENESS
    with contextlib.suppress(ValueError):
        niceness = int(os.environ.get(NICENESS_ENV, WORKER_NICENESS))
    if hasattr(os, "nice") and niceness > 0:
        with contextlib.suppress(OSError):
            os.nice(niceness)
    orphans.watch_parent()
    try:
        from progvalve.sim import warm_up
        from progvalve.warmup import build_state, start_background_build

        if build_state().ready_for_runs:
            warm_up()
        else:  # the service's build runs; one is started only if it does not
            start_background_build()
    except Exception:  # no compiled core here: runs use the readable engine
        traceback.print_exc()


def ping() -> int:
    """A no-op job that starts a worker process ahead of the first run."""
    return 0


SERIES_COMPRESS_LEVEL = 1
"""zlib level of a measured log's stored series: float series shrink about as much at 1 as
at the default 6 (within 1 %), in half the time."""


def write_series(series: Mapping[str, np.ndarray], out: BinaryIO) -> None:
    """Write a measured log's series to ``out`` as an ``.npz`` archive (a zip of ``.npy`` arrays,
    deflated, column order kept), as ``np.savez_compressed`` writes them but at
    :data:`SERIES_COMPRESS_LEVEL`. Each column is deflated as it is written, so nothing but
    the archive's output grows: written to a file, it needs no copy of the series."""
    with zipfile.ZipFile(
        out, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=SERIES_COMPRESS_LEVEL
    ) as z:
        for name, values in series.items():
            with z.open(f"{name}.npy", "w", force_zip64=True) as f:
                np.lib.format.write_array(
                    f, np.asarray(values, dtype=np.float64), allow_pickle=False
                )


def compress_series(series: Mapping[str, np.ndarray]) -> bytes:
    """A run's series as stored: ``pvs1`` bytes (:func:`progvalve_server.series_archive.pack`:
    each series at the precision it carries, byte-shuffled blocks compressed with zstd)."""
    return series_archive.pack(series)


def series_names(data: bytes) -> list[str]:
    """Names of the series in a stored archive (either format), in stored order."""
    return list(series_archive.archive_fields(data))


def load_series(data: bytes, names: Sequence[str] | None = None) -> dict[str, np.ndarray]:
    """The series of a stored archive (either format) as float64; only ``names`` if given."""
    return series_archive.load(data, names)


def _flowmap(inputs: JobInputs) -> FlowMap | None:
    if inputs.flowmap_csv is None:
        return None
    return parse_flowmap_csv(
        inputs.flowmap_csv,
        name=inputs.flowmap_name,
        max_current_ma=inputs.max_current_ma,
        max_bytes=max(len(inputs.flowmap_csv), 1),
    )


def _controller_maps(inputs: JobInputs, catalogue: FlowMap | None) -> tuple[FlowMap, ...] | None:
    """The per-valve maps the controller believes, or None (it uses the catalogue map)."""
    if not inputs.valve_flowmaps:
        return None
    base = catalogue if catalogue is not None else progvalve.load_default_flowmap()
    return tuple(
        base
        if src is None
        else parse_flowmap_csv(src[0], name=src[1], max_current_ma=src[2], max_bytes=len(src[0]))
        for src in inputs.valve_flowmaps
    )


class _Poller:
    """The job's view of its link: throttled progress out, throttled cancellation checks."""

    def __init__(self, link: JobLink | None, interval_s: float) -> None:
        self.client = LinkClient(link)
        self.interval_s = interval_s
        self.last_sent = -1.0e9
        self.last_poll = -1.0e9
        self.cancelled = False

    def progress(self, payload: Any, *, force: bool = False) -> None:
        now = time.perf_counter()
        if force or now - self.last_sent >= self.interval_s:
            self.last_sent = now
            self.client.send(payload)

    def cancel(self) -> bool:
        if not self.cancelled:
            now = time.perf_counter()
            if now - self.last_poll >= CANCEL_POLL_S:
                self.last_poll = now
                self.cancelled = self.client.cancelled()
        return self.cancelled


def run_job(inputs: JobInputs) -> JobResult:
    """Run one simulation; any error ends as a failed result, never as an exception."""
    wall0 = time.perf_counter()
    link = _Poller(inputs.link, inputs.progress_interval_s)
    last: list[Any] = [None, None]

    def progress(fraction: float, row: Mapping[str, float]) -> None:
        # the final values come back with the result (``final``), not through the link
        last[0], last[1] = fraction, row
        if time.perf_counter() - link.last_sent < inputs.progress_interval_s or fraction >= 1.0:
            return
        link.progress((float(fraction), {k: float(v) for k, v in row.items()}), force=True)

    def final() -> dict[str, Any] | None:
        if last[1] is None:
            return None
        return {"fraction": float(last[0]), "row": {k: float(v) for k, v in last[1].items()}}

    try:
        if link.cancel():
            return JobResult(
                "cancelled", None, "cancelled before start", time.perf_counter() - wall0
            )
        catalogue = _flowmap(inputs)
        result = progvalve.simulate(
            inputs.config,
            flowmap=catalogue,
            controller_maps=_controller_maps(inputs, catalogue),
            progress=progress,
            cancel=link.cancel,
            progress_every_s=PROGRESS_EVERY_SIM_S,
            hook_wall_s=min(inputs.progress_interval_s, CANCEL_POLL_S),
        )
        n_rows = len(result.series.get("t_s", ()))
        return JobResult(
            status=result.status,
            metrics=dict(result.metrics),
            error=result.error,
            wall_s=time.perf_counter() - wall0,
            series_npz=compress_series(result.series) if n_rows else None,
            n_rows=n_rows,
            final=final(),
        )
    except Exception as exc:  # a bug or a divergence must end the run, not the worker
        detail = traceback.format_exception_only(type(exc), exc)[-1].strip()
        return JobResult(
            "failed",
            None,
            f"simulation error: {detail}",
            time.perf_counter() - wall0,
            final=final(),
        )
    finally:
        link.client.close()


# ------------------------------------------------------------------------- calibrations

FlowMapSource = tuple[bytes, str, float | None]
"""(CSV bytes, name, max current in mA) of a stored map."""


def _parse(src: FlowMapSource | None) -> FlowMap:
    if src is None:
        return progvalve.load_default_flowmap()
    return parse_flowmap_csv(src[0], name=src[1], max_current_ma=src[2], max_bytes=len(src[0]))


@dataclass(frozen=True)
class CalibrationInputs:
    """A calibration's inputs: the runs' compressed series and the catalogue map."""

    calibration_id: str
    run_ids: tuple[str, ...]
    series_npz: tuple[bytes, ...]
    catalogue: FlowMapSource | None
    """None = the library's default map."""
    catalogue_label: str
    """How the provenance comment names the catalogue map (its id and sha256)."""
    max_current_ma: float | None
    measured: bool = False
    """``series_npz`` holds measured logs' SI series (``run_ids`` their measurement ids),
    fitted together by :func:`progvalve.calibration.calibrate_logs` with the valves' ``lag_s``
    and ``hysteresis_pct``."""
    lag_s: float = 0.0
    hysteresis_pct: float = 0.0


@dataclass(frozen=True)
class CalibrationOutput:
    """What a calibration found: estimates, calibrated maps' CSV (None where not identified),
    amplifier settings. The API process stores the maps."""

    valves: list[dict[str, Any]]
    n_samples: int
    rms_residual_lpm: float
    map_csv: tuple[str | None, ...]
    map_names: tuple[str, ...]
    amplifier_settings: list[dict[str, Any]]
    amplifier_csv: str
    catalogue_sha256: str
    plant: dict[str, float] | None = None
    """From measured logs: the plant parameters fitted with the valves
    (:meth:`progvalve.calibration.LogCalibration.plant_parameters`)."""
    logs: list[dict[str, Any]] | None = None
    """From measured logs: per log, its windows, modes and per-valve coverage
    (:class:`progvalve.calibration.LogCoverage`)."""


def calibrate_job(inputs: CalibrationInputs) -> CalibrationOutput:
    """Fit the five valves to the runs' series (:func:`progvalve.calibration.calibrate`) or to
    the measured logs (:func:`progvalve.calibration.calibrate_logs`), and derive the maps and
    settings of :func:`progvalve.calibration.calibrated_set`."""
    catalogue = _parse(inputs.catalogue)
    series = [load_series(blob) for blob in inputs.series_npz]
    plant: dict[str, float] | None = None
    logs: list[dict[str, Any]] | None = None
    if inputs.measured:
        fit = calibrate_logs(
            series, catalogue, lag_s=inputs.lag_s, hysteresis_pct=inputs.hysteresis_pct
        )
        result, plant = fit.result, fit.plant_parameters()
        logs = [log_coverage_dict(c) for c in fit.logs]
    else:
        result = calibrate(series, catalogue)
    source = (
        ("measurements" if len(inputs.run_ids) > 1 else "measurement")
        if inputs.measured
        else "runs"
    )
    provenance = calibration_provenance(
        inputs.run_ids, source, inputs.catalogue_label, inputs.calibration_id
    )
    out = calibrated_set(
        result, catalogue, provenance=provenance, max_current_ma=inputs.max_current_ma
    )
    names = tuple(
        f"{catalogue.name} calibrated valve {est.valve} ({inputs.calibration_id})"
        for est in result.valves
    )
    return CalibrationOutput(
        valves=[estimate_dict(e) for e in result.valves],
        n_samples=result.n_samples,
        rms_residual_lpm=result.rms_residual_lpm,
        map_csv=tuple(None if fm is None else fm.to_csv() for fm in out.maps),
        map_names=names,
        amplifier_settings=[dataclasses.asdict(a) for a in out.amplifier],
        amplifier_csv=out.amplifier_csv,
        catalogue_sha256=hashlib.sha256(catalogue.to_csv().encode()).hexdigest(),
        plant=plant,
        logs=logs,
    )


# ------------------------------------------------------------------------------ tunings


@dataclass(frozen=True)
class TuningInputs:
    """A tuning's inputs: scenario, weights, search bounds and the maps its runs use."""

    tuning_id: str
    scenario: dict[str, Any]
    weights: dict[str, float]
    max_evals: int
    max_factor: float
    validate_on: dict[str, Any] | None
    scenario_map: FlowMapSource | None
    validate_map: FlowMapSource | None
    link: JobLink | None = None
    """Progress ``{evaluation, n, cost, best_cost, history}`` out, cancellation in."""
    progress_interval_s: float = 0.2


def tune_job(inputs: TuningInputs) -> tuple[str, dict[str, Any]]:
    """Search the ARC gains (:func:`progvalve.tuning.tune`); returns (status, result), status
    ``done`` or ``cancelled`` (the best gains so far are kept)."""
    link = _Poller(inputs.link, inputs.progress_interval_s)
    history: list[float] = []
    try:
        cfg = progvalve.RunConfig.from_dict(inputs.scenario)
        fm = None if inputs.scenario_map is None else _parse(inputs.scenario_map)
        weights = CostWeights(**inputs.weights)

        def progress(i: int, n: int, cost: float, best: float) -> None:
            history.append(float(cost))
            payload = {"evaluation": i, "n": n, "cost": cost, "best_cost": best}
            link.progress({**payload, "history": list(history)}, force=i >= n)

        try:
            res = tune(
                cfg,
                weights=weights,
                max_factor=inputs.max_factor,
                max_evals=inputs.max_evals,
                flowmap=fm,
                progress=progress,
                cancel=link.cancel,
            )
        except Exception:
            if link.cancel():  # stopped before a first result
                return "cancelled", {}
            raise
        out: dict[str, Any] = {**res.to_dict(), "validation": None}
        if inputs.validate_on is not None and not link.cancel():
            vcfg = progvalve.RunConfig.from_dict(inputs.validate_on)
            vfm = None if inputs.validate_map is None else _parse(inputs.validate_map)
            tuned, default = evaluate(vcfg, res.gains, res.adaptation, weights, flowmap=vfm)
            out["validation"] = validation_dict(tuned, default)
        return ("cancelled" if link.cancel() else "done"), out
    finally:
        link.client.close()


# ------------------------------------------------------------------------ practice logs


@dataclass(frozen=True)
class PracticeInputs:
    """A practice log's options (the keyword arguments of
    :func:`progvalve.excitation.practice_log`) and the catalogue map its valves deviate from."""

    options: dict[str, Any]
    catalogue: FlowMapSource | None


@dataclass(frozen=True)
class PracticeOutput:
    """The log as written, read back, and its truth; or the field and message of a refusal
    (the library's errors are not sent across processes as exceptions)."""

    text: str | None = None
    log: Any = None
    truth: dict[str, Any] | None = None
    error_field: str | None = None
    error: str | None = None


def practice_job(inputs: PracticeInputs) -> PracticeOutput:
    """Run the excitation plan on the simulated rig (:func:`progvalve.excitation.practice_log`)."""
    from progvalve.errors import ConfigError, ProgvalveError, SimulationError
    from progvalve.excitation import practice_log

    try:
        fm = None if inputs.catalogue is None else _parse(inputs.catalogue)
        p = practice_log(**inputs.options, flowmap=fm)
    except ConfigError as exc:
        return PracticeOutput(error_field=exc.field, error=exc.message)
    except (ProgvalveError, SimulationError) as exc:
        return PracticeOutput(error_field="", error=str(exc))
    return PracticeOutput(text=p.text, log=p.log, truth=p.truth())
