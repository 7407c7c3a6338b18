"""Tuning jobs: validate a request, store it, run it on the executor, store its result.

A tuning searches the ARC gains of a scenario (:func:`progvalve.tuning.tune`) in a worker
(:func:`progvalve_server.worker.tune_job`) on the same executor as the runs. Its progress comes back
through the job's link and is stored with the tuning, so ``GET /api/tunings/{id}`` shows it
while it runs; a cancel request reaches the worker the same way, and the best gains found so
far are kept. Tunings run one at a time (the others wait, ``queued``); at most
:data:`MAX_ACTIVE` may be queued or running, more gets 429. A tuning's scenario is limited to
:data:`MAX_TUNING_DURATION_S` of simulated time. Tunings left queued or running by a previous
process are queued again at start.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from concurrent.futures import Future
from typing import Any

from progvalve import RunConfig
from progvalve.tuning import CostWeights
from progvalve_server import services, worker
from progvalve_server.exceptions import ConflictError, InvalidInputError
from progvalve_server.jobs import JobRunner, SerialJobService, check_job_room, job_result
from progvalve_server.storage import ACTIVE_STATUSES, JobKind, Repository, TuningRecord, utc_now

KIND: JobKind = "tunings"
MAX_ACTIVE = 4
"""Most tunings queued or running at once."""
MAX_TUNING_DURATION_S = 60.0
"""Longest ``duration_s`` of a tuning's scenario (each evaluation simulates it once)."""


def parse_weights(raw: Mapping[str, Any] | None) -> CostWeights:
    """The cost weights of a request (422 naming an unknown or bad weight)."""
    raw = raw or {}
    known = {f.name for f in dataclasses.fields(CostWeights)}
    values: dict[str, float] = {}
    for key, v in raw.items():
        if key not in known:
            raise InvalidInputError(
                ("body", "weights", key), f"unknown weight; known: {', '.join(sorted(known))}"
            )
        if isinstance(v, bool) or not isinstance(v, int | float) or not 0 <= v < 1e6:
            raise InvalidInputError(("body", "weights", key), f"must be a number >= 0, got {v!r}")
        values[key] = float(v)
    return CostWeights(**values)


def _scenario(
    raw: Mapping[str, Any],
    where: str,
    max_duration_s: float,
    limits: services.RunLimits | None = None,
) -> RunConfig:
    try:
        cfg = services.parse_config(raw)
    except InvalidInputError as exc:
        exc.loc = ("body", where, *exc.loc[1:])
        raise
    services.check_cost(cfg, limits, lambda f: ("body", where, f))
    if cfg.duration_s > max_duration_s:
        raise InvalidInputError(
            ("body", where, "duration_s"),
            f"must be at most {max_duration_s:g} s on this server, got {cfg.duration_s!r}",
        )
    return cfg


class TuningJobs(SerialJobService):
    """The service's tunings: creation, execution through the runner, cancel and lookup."""

    def __init__(self, repo: Repository, runner: JobRunner) -> None:
        super().__init__(repo, runner, KIND)

    # ---------------------------------------------------------------------- requests

    def create(
        self,
        scenario: Mapping[str, Any],
        weights: Mapping[str, Any] | None,
        max_evals: int,
        max_factor: float,
        validate_on: Mapping[str, Any] | None,
        *,
        max_duration_s: float,
        limits: services.RunLimits | None = None,
    ) -> TuningRecord:
        """Validate (nothing stored on refusal), store and queue a tuning."""
        repo = self._repo
        cfg = _scenario(scenario, "scenario", max_duration_s, limits)
        val = _scenario(validate_on, "validate_on", max_duration_s, limits) if validate_on else None
        w = parse_weights(weights)
        if cfg.duration_s > MAX_TUNING_DURATION_S:
            raise InvalidInputError(
                ("body", "scenario", "duration_s"),
                f"a tuning's scenario may last at most {MAX_TUNING_DURATION_S:g} s, "
                f"got {cfg.duration_s!r}",
            )
        for c, where in ((cfg, "scenario"), (val, "validate_on")):
            if c is not None and c.flowmap_id is not None and not repo.flowmap_exists(c.flowmap_id):
                raise InvalidInputError(
                    ("body", where, "flowmap_id"), f"unknown flow map {c.flowmap_id!r}"
                )
        check_job_room(repo, KIND, MAX_ACTIVE)
        rec = TuningRecord(
            id=services.new_id("tune"),
            status="queued",
            request={
                "scenario": cfg.to_dict(),
                "weights": dataclasses.asdict(w),
                "max_evals": max_evals,
                "max_factor": max_factor,
                "validate_on": None if val is None else val.to_dict(),
            },
            progress={"evaluation": 0, "n": max_evals, "best_cost": None},
            created_at=utc_now(),
        )
        repo.add_tuning(rec)
        self._serial.push(rec.id)
        return rec

    def get(self, tuning_id: str) -> TuningRecord:
        return self._repo.get_tuning(tuning_id)

    def list(self, limit: int = 100) -> list[TuningRecord]:
        return self._repo.list_tunings(limit)

    def cancel(self, tuning_id: str) -> TuningRecord:
        """Stop a tuning: at once if it waits, else its worker stops after the current run."""
        rec = self._repo.get_tuning(tuning_id)
        if rec.status not in ACTIVE_STATUSES:
            raise ConflictError(f"tuning {tuning_id!r} has already finished ({rec.status})")
        if self._serial.remove(tuning_id):
            self._repo.finish_job(KIND, tuning_id, "cancelled", None, "cancelled before start")
        else:
            self._runner.cancel_job(tuning_id)
        return self._repo.get_tuning(tuning_id)

    # --------------------------------------------------------------------- execution

    def _source(self, cfg: Mapping[str, Any] | None) -> worker.FlowMapSource | None:
        fm_id = None if cfg is None else cfg.get("flowmap_id")
        return None if fm_id is None else services.flowmap_source(self._repo, fm_id)

    def _launch(self, tune_id: str) -> Future[Any] | None:
        repo = self._repo
        if not repo.start_job(KIND, tune_id):
            return None
        req = repo.get_tuning(tune_id).request

        def on_progress(payload: Any) -> None:
            if isinstance(payload, dict):
                repo.set_tuning_progress(tune_id, payload)

        inputs = worker.TuningInputs(
            tuning_id=tune_id,
            scenario=req["scenario"],
            weights=req["weights"],
            max_evals=int(req["max_evals"]),
            max_factor=float(req["max_factor"]),
            validate_on=req.get("validate_on"),
            scenario_map=self._source(req["scenario"]),
            validate_map=self._source(req.get("validate_on")),
            link=self._runner.link(tune_id, on_progress),
        )
        return self._runner.submit_task(worker.tune_job, inputs)

    def _complete(
        self, tune_id: str, future: Future[Any] | None, error: BaseException | None
    ) -> None:
        self._runner.forget_job(tune_id)
        outcome: tuple[str, dict[str, Any]] | None = job_result(
            self._repo, KIND, tune_id, future, error
        )
        if outcome is None:
            return
        status, result = outcome
        self._repo.finish_job(
            KIND, tune_id, "cancelled" if status == "cancelled" else "done", result, None
        )
