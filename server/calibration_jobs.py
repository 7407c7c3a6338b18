"""Calibration jobs: validate a request, store it, run it on the executor, store its result.

A calibration fits the five valves' gain errors and dead-band shifts to stored runs (logged at
every sample, :func:`progvalve.calibration.calibrate`) or to stored measured logs of one
machine, fitted together (:func:`progvalve.calibration.calibrate_logs`), stores one
calibrated flow map per identified valve and derives amplifier settings. The fit runs in a worker
(:func:`progvalve_server.worker.calibrate_job`) on the same executor as the runs; this module only
reads its inputs from the store and writes the outcome back. Calibrations run one at a time (the
others wait, ``queued``); at most :data:`MAX_ACTIVE` may be queued or running, more gets 429.
Calibrations left queued or running by a previous process are queued again at start.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import Future
from typing import Any, TypeVar

from progvalve.valves import RIG_HYSTERESIS_PCT, RIG_LAG_S
from progvalve_server import services, worker
from progvalve_server.exceptions import ConflictError, InvalidInputError, NotFoundError
from progvalve_server.jobs import JobRunner, SerialJobService, check_job_room, job_result
from progvalve_server.security import neutralise_csv
from progvalve_server.storage import CalibrationRecord, JobKind, Repository, RunRecord, utc_now

KIND: JobKind = "calibrations"
MAX_ACTIVE = 4
"""Most calibrations queued or running at once."""


def _true_valves(runs: Sequence[RunRecord]) -> list[dict[str, float]] | None:
    """The runs' simulated valve errors when they all share them (the 'true' settings)."""
    valves = [
        tuple((v.gain_error, v.deadband_shift_pct) for v in r.run_config.valves) for r in runs
    ]
    if not valves or any(v != valves[0] for v in valves):
        return None
    return [{"gain_error": g, "deadband_shift_pct": s} for g, s in valves[0]]


def _practice_valves(logs: Sequence[Any]) -> list[dict[str, float]] | None:
    """The true valves of practice logs (made on the simulated rig) when they all share them."""
    valves = [(m.meta.get("practice") or {}).get("valves") for m in logs]
    if not valves or valves[0] is None or any(v != valves[0] for v in valves):
        return None
    return [
        {"gain_error": float(v["gain_error"]), "deadband_shift_pct": float(v["deadband_shift_pct"])}
        for v in valves[0]
    ]


def _catalogue_map(repo: Any, asked: str | None, inherited: str | None, whose: str) -> str | None:
    """The catalogue map of a calibration: ``asked`` (which must exist), else the one its
    source was made with (``inherited``, None = the default map), which must still exist."""
    if asked is not None:
        if not repo.flowmap_exists(asked):
            raise InvalidInputError(("body", "flowmap_id"), f"unknown flow map {asked!r}")
        return asked
    if inherited is not None and not repo.flowmap_exists(inherited):
        raise InvalidInputError(
            ("body", "flowmap_id"),
            f"{whose} flow map {inherited!r} was deleted; name a catalogue map",
        )
    return inherited


T = TypeVar("T")


def _all_of(ids: Sequence[str], get: Callable[[str], T], what: str) -> list[T]:
    """The stored records of ``ids`` (404 naming every one that is not stored)."""
    found: list[T] = []
    missing: list[str] = []
    for i in ids:
        try:
            found.append(get(i))
        except NotFoundError:
            missing.append(i)
    if missing:
        raise NotFoundError(what, ", ".join(missing))
    return found


def _one_map(flowmap_ids: Sequence[str | None], problem: str) -> None:
    """422 unless the sources share one catalogue map (None: the library default)."""
    used = sorted({u or "" for u in flowmap_ids})
    if len(used) > 1:
        names = ", ".join(u or "default" for u in used)
        raise InvalidInputError(
            ("body", "flowmap_id"), f"{problem} ({names}); name the catalogue map with flowmap_id"
        )


class CalibrationJobs(SerialJobService):
    """The service's calibrations: creation, execution through the runner, and lookup."""

    def __init__(self, repo: Repository, runner: JobRunner, *, max_upload_bytes: int) -> None:
        self._max_upload_bytes = max_upload_bytes
        super().__init__(repo, runner, KIND)

    # ---------------------------------------------------------------------- requests

    def create(
        self,
        run_ids: Sequence[str],
        flowmap_id: str | None,
        max_current_ma: float | None,
        measurement_ids: Sequence[str] = (),
        lag_s: float = RIG_LAG_S,
        hysteresis_pct: float = RIG_HYSTERESIS_PCT,
    ) -> CalibrationRecord:
        """Validate the request (nothing stored on refusal), store it and queue it."""
        repo = self._repo
        if measurement_ids:
            return self._create_measured(
                run_ids, measurement_ids, flowmap_id, max_current_ma, lag_s, hysteresis_pct
            )
        if not run_ids:
            raise InvalidInputError(
                ("body", "run_ids"), "give at least one run id or one measurement id"
            )
        runs: list[RunRecord] = _all_of(run_ids, repo.get_run, "runs")
        not_done = [f"{r.id} ({r.status})" for r in runs if r.status != "done"]
        if not_done:
            raise ConflictError(
                f"runs must be done before calibrating from them: {', '.join(not_done)}"
            )
        sparse = [
            f"{r.id} (log_every={r.run_config.log_every})"
            for r in runs
            if r.run_config.log_every != 1
        ]
        if sparse:
            raise InvalidInputError(
                ("body", "run_ids"),
                "calibration needs runs logged at every sample (log_every=1); these were not: "
                + ", ".join(sparse),
            )
        no_series = [r.id for r in runs if repo.get_series(r.id) is None]
        if no_series:
            raise InvalidInputError(("body", "run_ids"), f"runs without series: {no_series}")
        if flowmap_id is None:
            _one_map([r.flowmap_id for r in runs], "the runs use different flow maps")
        flowmap_id = _catalogue_map(repo, flowmap_id, runs[0].flowmap_id, "the runs'")
        check_job_room(repo, KIND, MAX_ACTIVE)
        rec = CalibrationRecord(
            id=services.new_id("cal"),
            status="queued",
            request={
                "run_ids": list(run_ids),
                "flowmap_id": flowmap_id,
                "flowmap_sha256": services.flowmap_sha256(repo, flowmap_id),
                "max_current_ma": max_current_ma,
                "true_valves": _true_valves(runs),
            },
            created_at=utc_now(),
        )
        repo.add_calibration(rec)
        self._serial.push(rec.id)
        return rec

    def _create_measured(
        self,
        run_ids: Sequence[str],
        measurement_ids: Sequence[str],
        flowmap_id: str | None,
        max_current_ma: float | None,
        lag_s: float,
        hysteresis_pct: float,
    ) -> CalibrationRecord:
        """A calibration from stored measured logs of one machine, fitted together
        (docs/calibration.md, §Calibration from a measured log, §Several logs)."""
        repo = self._repo
        where = ("body", "measurement_ids")
        if run_ids:
            raise InvalidInputError(where, "give run_ids or measurement_ids, not both")
        twice = sorted({m for m in measurement_ids if list(measurement_ids).count(m) > 1})
        if twice:
            raise InvalidInputError(where, f"a measured log is given twice: {', '.join(twice)}")
        found = _all_of(measurement_ids, repo.get_measurement, "measurements")
        meas = found[0]
        if flowmap_id is None:
            _one_map([m.flowmap_id for m in found], "the logs name different catalogue maps")
        currents = {m.max_current_ma for m in found if m.max_current_ma is not None}
        if max_current_ma is None and len(currents) > 1:
            raise InvalidInputError(
                ("body", "max_current_ma"),
                f"the logs were read with different coil currents ({sorted(currents)} mA); "
                "give max_current_ma for the amplifier settings",
            )
        flowmap_id = _catalogue_map(repo, flowmap_id, meas.flowmap_id, "the measurements'")
        check_job_room(repo, KIND, MAX_ACTIVE)
        rec = CalibrationRecord(
            id=services.new_id("cal"),
            status="queued",
            request={
                "run_ids": [],
                "measurement_ids": list(measurement_ids),
                "flowmap_id": flowmap_id,
                "flowmap_sha256": services.flowmap_sha256(repo, flowmap_id),
                "max_current_ma": max_current_ma
                if max_current_ma is not None
                else (currents.pop() if currents else None),
                "lag_s": lag_s,
                "hysteresis_pct": hysteresis_pct,
                "true_valves": _practice_valves(found),
            },
            created_at=utc_now(),
        )
        repo.add_calibration(rec)
        self._serial.push(rec.id)
        return rec

    def get(self, calibration_id: str) -> CalibrationRecord:
        return self._repo.get_calibration(calibration_id)

    def list(self, limit: int = 100) -> list[CalibrationRecord]:
        return self._repo.list_calibrations(limit)

    def amplifier_csv(self, calibration_id: str) -> str:
        """The amplifier settings as CSV (409 until the calibration is done)."""
        rec = self._repo.get_calibration(calibration_id)
        if rec.status != "done" or rec.result is None:
            raise ConflictError(f"calibration {calibration_id!r} is {rec.status}")
        return str(rec.result["amplifier_csv"])

    # --------------------------------------------------------------------- execution

    def _launch(self, cal_id: str) -> Future[Any] | None:
        repo = self._repo
        if not repo.start_job(KIND, cal_id):
            return None
        req = repo.get_calibration(cal_id).request
        blobs = []
        for rid in req["run_ids"]:
            blob = repo.get_series(rid)
            if blob is None:
                raise RuntimeError(f"the series of run {rid} are gone")
            blobs.append(blob.data)
        measured = list(req.get("measurement_ids") or [])
        for mid in measured:
            with repo.open_measurement_series(mid) as f:
                if f is None:
                    raise RuntimeError(f"the measurement {mid} is gone")
                blobs.append(f.read())
        fm_id = req["flowmap_id"]
        inputs = worker.CalibrationInputs(
            calibration_id=cal_id,
            run_ids=tuple(req["run_ids"] or measured),
            series_npz=tuple(blobs),
            catalogue=None if fm_id is None else services.flowmap_source(repo, fm_id),
            catalogue_label=f"{fm_id or 'library default'} sha256 {req['flowmap_sha256']}",
            max_current_ma=req.get("max_current_ma"),
            measured=bool(measured),
            lag_s=float(req.get("lag_s", 0.0)),
            hysteresis_pct=float(req.get("hysteresis_pct", 0.0)),
        )
        return self._runner.submit_task(worker.calibrate_job, inputs)

    def _complete(
        self, cal_id: str, future: Future[Any] | None, error: BaseException | None
    ) -> None:
        repo = self._repo
        out: worker.CalibrationOutput | None = job_result(repo, KIND, cal_id, future, error)
        if out is None:
            return
        req = repo.get_calibration(cal_id).request
        flowmap_ids: list[str | None] = []
        for csv, name in zip(out.map_csv, out.map_names, strict=True):
            if csv is None:
                flowmap_ids.append(None)
                continue
            data = neutralise_csv(csv).encode()
            stored = services.store_flowmap(
                repo,
                data,
                name=name,
                max_current_ma=None,
                max_bytes=max(self._max_upload_bytes, len(data)),
                kind="calibrated",
            )
            flowmap_ids.append(stored.id)
        result = {
            "valves": out.valves,
            "n_samples": out.n_samples,
            "rms_residual_lpm": out.rms_residual_lpm,
            "flowmap_ids": flowmap_ids,
            "amplifier_settings": out.amplifier_settings,
            "amplifier_csv": neutralise_csv(out.amplifier_csv),
            "catalogue_flowmap_id": req["flowmap_id"],
            "catalogue_sha256": out.catalogue_sha256
            if req["flowmap_id"] is None
            else req["flowmap_sha256"],
            "plant": out.plant,
            "logs": None
            if out.logs is None
            else [
                {"measurement_id": mid, **log}
                for mid, log in zip(req.get("measurement_ids") or [], out.logs, strict=True)
            ],
        }
        repo.finish_job(KIND, cal_id, "done", result, None)
