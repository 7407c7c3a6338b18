"""Calibrations and tunings: their storage and their background jobs.

Both are CPU-bound but short (a calibration of four 12 s runs fits in about 2 s, a 40-run
tuning on the compiled engine in a few seconds), so each one runs in a daemon thread of the
API process rather than in the simulation pool: the pool stays free for runs, and the job
can read the store directly. Their records live in two tables of the service's SQLite file
(``calibrations``, ``tunings``), created here with ``CREATE TABLE IF NOT EXISTS``.

Jobs of one kind run one at a time (the others wait, ``queued``); at most
:data:`MAX_ACTIVE` of each kind may be queued or running, more gets 429. A tuning's scenario is
limited to :data:`MAX_TUNING_DURATION_S` of simulated time. A job stops when the service
stops (its repository is closed); one that was running then is reported ``failed``
(``interrupted``) the next time the store is opened.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import sqlite3
import threading
from collections.abc import Mapping, Sequence
from typing import Any

from fastapi import Request

from progvalve import RunConfig
from progvalve.calibration import (
    ValveEstimate,
    amplifier_settings,
    amplifier_settings_csv,
    calibrate,
    calibrated_map,
)
from progvalve.flowmap import FlowMap, load_default_flowmap, parse_flowmap_csv
from progvalve.tuning import CostWeights, evaluate, tune
from progvalve.valves import N_VALVES
from server import db, services
from server.exceptions import ConflictError, InvalidInputError, NotFoundError, QueueFullError
from server.security import neutralise_csv
from server.storage import Repository, RunRecord, utc_now
from server.worker import load_series

log = logging.getLogger("progvalve.server")

SCHEMA = (
    """
    CREATE TABLE IF NOT EXISTS calibrations (
        id TEXT PRIMARY KEY,
        status TEXT NOT NULL,            -- queued, running, done, failed
        request_json TEXT NOT NULL,      -- run ids, catalogue map id/sha256, max current
        result_json TEXT,
        error TEXT,
        created_at TEXT NOT NULL,
        finished_at TEXT
    )
    """,
    """
    CREATE TABLE IF NOT EXISTS tunings (
        id TEXT PRIMARY KEY,
        status TEXT NOT NULL,            -- queued, running, done, failed, cancelled
        request_json TEXT NOT NULL,
        progress_json TEXT NOT NULL,
        result_json TEXT,
        error TEXT,
        created_at TEXT NOT NULL,
        finished_at TEXT
    )
    """,
)
ACTIVE = ("queued", "running")
MAX_ACTIVE = 4
"""Most calibrations (and, separately, tunings) queued or running at once."""
MAX_TUNING_DURATION_S = 60.0
"""Longest ``duration_s`` of a tuning's scenario (each evaluation simulates it once)."""


class AnalysisStore:
    """Records of calibrations and tunings, on the service's SQLite file."""

    def __init__(self, url: str) -> None:
        self._lock = threading.Lock()
        self._conn: sqlite3.Connection = db.open_connection(url)
        for stmt in SCHEMA:
            self._conn.execute(stmt)
        for table in ("calibrations", "tunings"):
            self._conn.execute(
                f"UPDATE {table} SET status = 'failed', error = 'interrupted' "
                "WHERE status IN ('queued', 'running')"
            )
        self.cancel_flags: dict[str, threading.Event] = {}
        self.slots = {"calibrations": threading.Lock(), "tunings": threading.Lock()}
        """One job of each kind at a time."""

    def close(self) -> None:
        with self._lock:
            self._conn.close()

    def _exec(self, sql: str, params: Sequence[Any] = ()) -> list[sqlite3.Row]:
        with self._lock:
            return self._conn.execute(sql, params).fetchall()

    # --------------------------------------------------------------------- generic rows

    def insert(self, table: str, rec: Mapping[str, Any]) -> None:
        cols = ", ".join(rec)
        marks = ", ".join("?" * len(rec))
        self._exec(f"INSERT INTO {table} ({cols}) VALUES ({marks})", list(rec.values()))

    def update(self, table: str, ident: str, **values: Any) -> None:
        sets = ", ".join(f"{k} = ?" for k in values)
        self._exec(f"UPDATE {table} SET {sets} WHERE id = ?", [*values.values(), ident])

    def get(self, table: str, ident: str, kind: str) -> dict[str, Any]:
        rows = self._exec(f"SELECT * FROM {table} WHERE id = ?", (ident,))
        if not rows:
            raise NotFoundError(kind, ident)
        return _row(rows[0])

    def check_capacity(self, table: str) -> None:
        """429 when :data:`MAX_ACTIVE` jobs of ``table`` are already queued or running."""
        n = int(
            self._exec(f"SELECT count(*) FROM {table} WHERE status IN ('queued', 'running')")[0][0]
        )
        if n >= MAX_ACTIVE:
            raise QueueFullError(
                f"{n} {table} are queued or running, the limit is {MAX_ACTIVE}; "
                "retry when one has finished"
            )

    def list(self, table: str, limit: int = 100) -> list[dict[str, Any]]:
        rows = self._exec(f"SELECT * FROM {table} ORDER BY rowid DESC LIMIT ?", (limit,))
        return [_row(r) for r in rows]


def _row(r: sqlite3.Row) -> dict[str, Any]:
    out = dict(r)
    for key in list(out):
        if key.endswith("_json"):
            raw = out.pop(key)
            out[key[: -len("_json")]] = None if raw is None else json.loads(raw)
    return out


_store_lock = threading.Lock()


def get_store(request: Request) -> AnalysisStore:
    """The app's :class:`AnalysisStore`, opened on first use on the service's store."""
    app = request.app
    with _store_lock:
        store: AnalysisStore | None = getattr(app.state, "analysis_store", None)
        if store is None:
            settings = app.state.progvalve.settings
            store = AnalysisStore(settings.resolved_database_url)
            app.state.analysis_store = store
    return store


def _start_thread(name: str, target: Any, *args: Any) -> None:
    threading.Thread(target=target, args=args, name=name, daemon=True).start()


def _service_stopped(repo: Repository) -> bool:
    """True once the app's repository was closed (its lifespan ended)."""
    return bool(getattr(repo, "_closed", False))


# --------------------------------------------------------------------------- flow maps


def load_flowmap(repo: Repository, flowmap_id: str | None) -> tuple[FlowMap, str | None, str]:
    """(map, id, sha256) of a stored map, or of the library's default map for None."""
    if flowmap_id is None:
        return load_default_flowmap(), None, services.library_default_sha256()
    rec = repo.get_flowmap(flowmap_id)
    csv = repo.get_flowmap_csv(flowmap_id)
    fm = parse_flowmap_csv(
        csv, name=rec.name, max_current_ma=rec.max_current_ma, max_bytes=max(len(csv), 1)
    )
    return fm, rec.id, rec.sha256


def check_valve_flowmap_ids(repo: Repository, ids: Any) -> list[str | None]:
    """Validate a run's ``valve_flowmap_ids``: five stored map ids or nulls (422 otherwise)."""
    loc: tuple[str | int, ...] = ("body", "valve_flowmap_ids")
    if not isinstance(ids, list) or len(ids) != N_VALVES:
        raise InvalidInputError(
            loc, f"must be a list of {N_VALVES} flow-map ids or nulls, got {ids!r}"
        )
    out: list[str | None] = []
    for i, fm_id in enumerate(ids):
        if fm_id is not None and not isinstance(fm_id, str):
            raise InvalidInputError((*loc, i), f"must be a flow-map id or null, got {fm_id!r}")
        if fm_id is not None and not repo.flowmap_exists(fm_id):
            raise InvalidInputError((*loc, i), f"unknown flow map {fm_id!r}")
        out.append(fm_id)
    return out


# -------------------------------------------------------------------------- calibrations


def _estimate(est: ValveEstimate) -> dict[str, Any]:
    d = dataclasses.asdict(est)
    d["dp_range_bar"] = list(est.dp_range_bar)
    d["command_range_pct"] = list(est.command_range_pct)
    return d


def _true_valves(runs: Sequence[RunRecord]) -> list[dict[str, float]] | None:
    """The runs' simulated valve errors when they all share them (the 'true' settings)."""
    valves = [r.config.get("valves") for r in runs]
    if not valves or any(v != valves[0] for v in valves) or not isinstance(valves[0], list):
        return None
    return [
        {
            "gain_error": float(v.get("gain_error", 0.0)),
            "deadband_shift_pct": float(v.get("deadband_shift_pct", 0.0)),
        }
        for v in valves[0]
    ]


def create_calibration(
    store: AnalysisStore,
    repo: Repository,
    run_ids: Sequence[str],
    flowmap_id: str | None,
    max_current_ma: float | None,
    *,
    max_upload_bytes: int,
) -> dict[str, Any]:
    """Validate the request (nothing stored on refusal), store it and start its thread."""
    if not run_ids:
        raise InvalidInputError(("body", "run_ids"), "give at least one run id")
    runs: list[RunRecord] = []
    missing: list[str] = []
    for rid in run_ids:
        try:
            runs.append(repo.get_run(rid))
        except NotFoundError:
            missing.append(rid)
    if missing:
        raise NotFoundError("runs", ", ".join(missing))
    not_done = [f"{r.id} ({r.status})" for r in runs if r.status != "done"]
    if not_done:
        raise ConflictError(
            f"runs must be done before calibrating from them: {', '.join(not_done)}"
        )
    sparse = [
        f"{r.id} (log_every={r.config.get('log_every')})"
        for r in runs
        if int(r.config.get("log_every", 1)) != 1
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
        used = sorted({r.flowmap_id or "" for r in runs})
        if len(used) > 1:
            raise InvalidInputError(
                ("body", "flowmap_id"),
                f"the runs use different flow maps ({', '.join(u or 'default' for u in used)}); "
                "name the catalogue map with flowmap_id",
            )
        flowmap_id = runs[0].flowmap_id
        if flowmap_id is not None and not repo.flowmap_exists(flowmap_id):
            raise InvalidInputError(
                ("body", "flowmap_id"),
                f"the runs' flow map {flowmap_id!r} was deleted; name a catalogue map",
            )
    elif not repo.flowmap_exists(flowmap_id):
        raise InvalidInputError(("body", "flowmap_id"), f"unknown flow map {flowmap_id!r}")
    _, _, sha = load_flowmap(repo, flowmap_id)
    store.check_capacity("calibrations")
    rec = {
        "id": services.new_id("cal"),
        "status": "queued",
        "request_json": json.dumps(
            {
                "run_ids": list(run_ids),
                "flowmap_id": flowmap_id,
                "flowmap_sha256": sha,
                "max_current_ma": max_current_ma,
                "true_valves": _true_valves(runs),
            }
        ),
        "created_at": utc_now(),
    }
    store.insert("calibrations", rec)
    _start_thread(
        f"calibration-{rec['id']}", _run_calibration, store, repo, rec["id"], max_upload_bytes
    )
    return {"id": rec["id"], "status": "queued"}


def _run_calibration(
    store: AnalysisStore, repo: Repository, cal_id: str, max_upload_bytes: int
) -> None:
    try:
        with store.slots["calibrations"]:
            if _service_stopped(repo):
                raise RuntimeError("interrupted")
            _calibrate(store, repo, cal_id, max_upload_bytes)
    except Exception as exc:
        log.exception("calibration %s failed", cal_id)
        with contextlib.suppress(Exception):
            store.update(
                "calibrations",
                cal_id,
                status="failed",
                error=f"{type(exc).__name__}: {exc}",
                finished_at=utc_now(),
            )


def _calibrate(store: AnalysisStore, repo: Repository, cal_id: str, max_upload_bytes: int) -> None:
    store.update("calibrations", cal_id, status="running")
    req = store.get("calibrations", cal_id, "calibration")["request"]
    catalogue, cat_id, cat_sha = load_flowmap(repo, req["flowmap_id"])
    series = []
    for rid in req["run_ids"]:
        blob = repo.get_series(rid)
        if blob is None:
            raise RuntimeError(f"the series of run {rid} are gone")
        series.append(load_series(blob.data))
    result = calibrate(series, catalogue)
    provenance = (
        f" Provenance: calibration {cal_id} from runs {', '.join(req['run_ids'])}; "
        f"catalogue map {cat_id or 'library default'} sha256 {cat_sha}."
    )
    flowmap_ids: list[str | None] = []
    amps = []
    for est in result.valves:
        fm = catalogue
        if est.identified:
            cal = calibrated_map(catalogue, est, name=f"{catalogue.name} cal {est.valve}")
            cal = dataclasses.replace(cal, comments=(provenance, *cal.comments))
            data = neutralise_csv(cal.to_csv()).encode()
            stored = services.store_flowmap(
                repo,
                data,
                name=f"{catalogue.name} calibrated valve {est.valve} ({cal_id})",
                max_current_ma=None,
                max_bytes=max(max_upload_bytes, len(data)),
                kind="calibrated",
            )
            flowmap_ids.append(stored.id)
            fm = cal
        else:
            flowmap_ids.append(None)
        amps.append(amplifier_settings(fm, est.valve, max_current_ma=req.get("max_current_ma")))
    out = {
        "valves": [_estimate(e) for e in result.valves],
        "n_samples": result.n_samples,
        "rms_residual_lpm": result.rms_residual_lpm,
        "flowmap_ids": flowmap_ids,
        "amplifier_settings": [dataclasses.asdict(a) for a in amps],
        "amplifier_csv": neutralise_csv(amplifier_settings_csv(amps)),
        "catalogue_flowmap_id": cat_id,
        "catalogue_sha256": hashlib.sha256(catalogue.to_csv().encode()).hexdigest()
        if cat_id is None
        else cat_sha,
    }
    store.update(
        "calibrations",
        cal_id,
        status="done",
        result_json=json.dumps(out),
        finished_at=utc_now(),
    )


def calibration_out(rec: dict[str, Any]) -> dict[str, Any]:
    req = rec.get("request") or {}
    res = dict(rec.get("result") or {})
    res.pop("amplifier_csv", None)
    return {
        "id": rec["id"],
        "status": rec["status"],
        "error": rec.get("error"),
        "created_at": rec["created_at"],
        "finished_at": rec.get("finished_at"),
        "run_ids": req.get("run_ids", []),
        "flowmap_id": req.get("flowmap_id"),
        "flowmap_sha256": req.get("flowmap_sha256"),
        "true_valves": req.get("true_valves"),
        "valves": res.get("valves"),
        "flowmap_ids": res.get("flowmap_ids"),
        "amplifier_settings": res.get("amplifier_settings"),
        "n_samples": res.get("n_samples"),
        "rms_residual_lpm": res.get("rms_residual_lpm"),
    }


# ------------------------------------------------------------------------------ tunings


def _weights(raw: Mapping[str, Any] | None) -> CostWeights:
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


def create_tuning(
    store: AnalysisStore,
    repo: Repository,
    scenario: Mapping[str, Any],
    weights: Mapping[str, Any] | None,
    max_evals: int,
    max_factor: float,
    validate_on: Mapping[str, Any] | None,
    *,
    max_duration_s: float,
) -> dict[str, Any]:
    """Validate (nothing stored on refusal), store and start a tuning thread."""
    cfg = _scenario(scenario, "scenario", max_duration_s)
    val = _scenario(validate_on, "validate_on", max_duration_s) if validate_on else None
    w = _weights(weights)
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
    store.check_capacity("tunings")
    rec = {
        "id": services.new_id("tune"),
        "status": "queued",
        "request_json": json.dumps(
            {
                "scenario": cfg.to_dict(),
                "weights": dataclasses.asdict(w),
                "max_evals": max_evals,
                "max_factor": max_factor,
                "validate_on": None if val is None else val.to_dict(),
            }
        ),
        "progress_json": json.dumps({"evaluation": 0, "n": max_evals, "best_cost": None}),
        "created_at": utc_now(),
    }
    store.insert("tunings", rec)
    store.cancel_flags[rec["id"]] = threading.Event()
    _start_thread(f"tuning-{rec['id']}", _run_tuning, store, repo, rec["id"])
    return {"id": rec["id"], "status": "queued"}


def _scenario(raw: Mapping[str, Any], where: str, max_duration_s: float) -> RunConfig:
    try:
        cfg = services.parse_config(raw)
    except InvalidInputError as exc:
        exc.loc = ("body", where, *exc.loc[1:])
        raise
    if cfg.duration_s > max_duration_s:
        raise InvalidInputError(
            ("body", where, "duration_s"),
            f"must be at most {max_duration_s:g} s on this server, got {cfg.duration_s!r}",
        )
    return cfg


def _run_tuning(store: AnalysisStore, repo: Repository, tune_id: str) -> None:
    flag = store.cancel_flags.get(tune_id) or threading.Event()
    try:
        with store.slots["tunings"]:
            _tune(store, repo, tune_id, flag)
    except Exception as exc:
        if not flag.is_set():
            log.exception("tuning %s failed", tune_id)
        with contextlib.suppress(Exception):
            store.update(
                "tunings",
                tune_id,
                status="cancelled" if flag.is_set() else "failed",
                error=f"{type(exc).__name__}: {exc}",
                finished_at=utc_now(),
            )
    finally:
        store.cancel_flags.pop(tune_id, None)


def _tune(store: AnalysisStore, repo: Repository, tune_id: str, flag: threading.Event) -> None:
    history: list[float] = []
    if flag.is_set() or _service_stopped(repo):
        raise RuntimeError("cancelled before start" if flag.is_set() else "interrupted")
    store.update("tunings", tune_id, status="running")
    req = store.get("tunings", tune_id, "tuning")["request"]
    cfg = RunConfig.from_dict(req["scenario"])
    fm = None if cfg.flowmap_id is None else load_flowmap(repo, cfg.flowmap_id)[0]

    def progress(i: int, n: int, cost: float, best: float) -> None:
        history.append(float(cost))
        store.update(
            "tunings",
            tune_id,
            progress_json=json.dumps(
                {"evaluation": i, "n": n, "cost": cost, "best_cost": best, "history": history}
            ),
        )

    res = tune(
        cfg,
        weights=CostWeights(**req["weights"]),
        max_factor=float(req["max_factor"]),
        max_evals=int(req["max_evals"]),
        flowmap=fm,
        progress=progress,
        cancel=lambda: flag.is_set() or _service_stopped(repo),
    )
    out: dict[str, Any] = {
        "gains": dataclasses.asdict(res.gains),
        "adaptation": dataclasses.asdict(res.adaptation),
        "cost": res.cost,
        "default_cost": res.default_cost,
        "improvement": res.improvement,
        "history": res.history,
        "best_metrics": _scalars(res.best_metrics),
        "default_metrics": _scalars(res.default_metrics),
        "validation": None,
    }
    if req.get("validate_on") and not flag.is_set():
        vcfg = RunConfig.from_dict(req["validate_on"])
        vfm = None if vcfg.flowmap_id is None else load_flowmap(repo, vcfg.flowmap_id)[0]
        tuned, default = evaluate(
            vcfg, res.gains, res.adaptation, CostWeights(**req["weights"]), flowmap=vfm
        )
        out["validation"] = {
            "cost_tuned": tuned,
            "cost_default": default,
            "improvement": 1.0 - tuned / default if default else None,
        }
    store.update(
        "tunings",
        tune_id,
        status="cancelled" if flag.is_set() else "done",
        result_json=json.dumps(out),
        finished_at=utc_now(),
    )


def _scalars(metrics: Mapping[str, Any]) -> dict[str, float]:
    return {
        k: float(v)
        for k, v in metrics.items()
        if isinstance(v, int | float) and not isinstance(v, bool)
    }


def cancel_tuning(store: AnalysisStore, tune_id: str) -> dict[str, Any]:
    rec = store.get("tunings", tune_id, "tuning")
    if rec["status"] not in ACTIVE:
        raise ConflictError(f"tuning {tune_id!r} has already finished ({rec['status']})")
    flag = store.cancel_flags.get(tune_id)
    if flag is not None:
        flag.set()
    return tuning_out(store.get("tunings", tune_id, "tuning"))


def tuning_out(rec: dict[str, Any]) -> dict[str, Any]:
    req = rec.get("request") or {}
    res = rec.get("result") or {}
    prog = rec.get("progress") or {}
    return {
        "id": rec["id"],
        "status": rec["status"],
        "error": rec.get("error"),
        "created_at": rec["created_at"],
        "finished_at": rec.get("finished_at"),
        "progress": {
            "evaluation": prog.get("evaluation", 0),
            "n": prog.get("n", req.get("max_evals")),
            "best_cost": prog.get("best_cost"),
        },
        "history": [h["cost"] for h in res["history"]] if res else prog.get("history", []),
        "weights": req.get("weights"),
        "max_evals": req.get("max_evals"),
        "max_factor": req.get("max_factor"),
        "gains": res.get("gains"),
        "adaptation": res.get("adaptation"),
        "cost": res.get("cost"),
        "default_cost": res.get("default_cost"),
        "improvement": res.get("improvement"),
        "validation": res.get("validation"),
        "best_metrics": res.get("best_metrics"),
        "default_metrics": res.get("default_metrics"),
    }
