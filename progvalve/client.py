"""A small HTTP client of the progvalve service, for batch scripts and notebooks.

Needs ``httpx`` (``pip install 'progvalve[server]'``); it is imported when a client is made,
so ``import progvalve`` stays free of it. Example::

    from progvalve.client import Client

    with Client("http://127.0.0.1:8000") as c:
        fm = c.upload_flowmap("catalogue.csv")
        run = c.wait(c.create_run({"flowmap_id": fm["id"], "payload_kg": 25})["id"])
        print(run["metrics"]["e_final_rad"])
        s = c.series(run["id"], fields=["t_s", "e_rad"])
        batch = c.wait_batch(c.create_batch({"duration_s": 4},
                                            {"controller": ["arc", "drc"]})["id"])
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import httpx

__all__ = ["ApiError", "Client"]

FINISHED = ("done", "failed", "cancelled")


class ApiError(RuntimeError):
    """The service answered with an error status; ``detail`` is its JSON ``detail``."""

    def __init__(self, status_code: int, detail: Any, body: Any = None) -> None:
        self.status_code = status_code
        self.detail = detail
        self.body = body
        """The whole JSON answer (e.g. ``existing`` beside ``detail`` of a 409), if any."""
        super().__init__(f"HTTP {status_code}: {detail}")

    @property
    def existing_id(self) -> str | None:
        """The id of the stored record a 409 for a duplicate upload names, else None."""
        if self.status_code != 409 or not isinstance(self.body, dict):
            return None
        existing = self.body.get("existing")
        return existing.get("id") if isinstance(existing, dict) else None


class Client:
    """Client of one service instance.

    Parameters
    ----------
    base_url:
        Where the service listens, e.g. ``http://127.0.0.1:8000``.
    timeout_s:
        Timeout of one HTTP request, s.
    transport:
        Optional ``httpx`` transport (tests pass an in-process one).
    """

    def __init__(
        self,
        base_url: str = "http://127.0.0.1:8000",
        *,
        timeout_s: float = 30.0,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        import httpx

        self._http = httpx.Client(
            base_url=base_url.rstrip("/"), timeout=timeout_s, transport=transport
        )

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _request(self, method: str, path: str, **kwargs: Any) -> Any:
        r = self._http.request(method, path, **kwargs)
        if r.status_code >= 400:
            try:
                body = r.json()
                detail = body.get("detail") if isinstance(body, dict) else body
            except ValueError:
                body, detail = None, r.text
            raise ApiError(r.status_code, detail, body)
        if r.status_code == 204 or not r.content:
            return None
        if r.headers.get("content-type", "").startswith("application/json"):
            return r.json()
        return r.text

    def _bytes(self, method: str, path: str, **kwargs: Any) -> bytes:
        """The body of an answer as bytes (a file the service serves)."""
        r = self._http.request(method, path, **kwargs)
        if r.status_code >= 400:
            try:
                body = r.json()
                detail = body.get("detail") if isinstance(body, dict) else body
            except ValueError:
                body, detail = None, r.text
            raise ApiError(r.status_code, detail, body)
        return r.content

    # ------------------------------------------------------------------------ calls

    def health(self) -> dict[str, Any]:
        """``{"status": "ok", "version": ...}``."""
        out: dict[str, Any] = self._request("GET", "/api/health")
        return out

    def upload_flowmap(
        self,
        source: str | os.PathLike[str] | bytes,
        *,
        name: str | None = None,
        max_current_ma: float | None = None,
    ) -> dict[str, Any]:
        """Upload a flow-map CSV (a path or the bytes); returns the stored map."""
        if isinstance(source, bytes):
            data, filename = source, f"{name or 'flowmap'}.csv"
        else:
            path = Path(source)
            data, filename = path.read_bytes(), path.name
        form: dict[str, str] = {}
        if name is not None:
            form["name"] = name
        if max_current_ma is not None:
            form["max_current_ma"] = repr(float(max_current_ma))
        out: dict[str, Any] = self._request(
            "POST", "/api/flowmaps", files={"file": (filename, data, "text/csv")}, data=form
        )
        return out

    def flowmap_csv(self, flowmap_id: str) -> bytes:
        """The stored CSV of a flow map, byte for byte."""
        return self._bytes("GET", f"/api/flowmaps/{flowmap_id}/csv")

    def get_flowmap(self, flowmap_id: str) -> dict[str, Any]:
        """A stored map: metadata and grid."""
        out: dict[str, Any] = self._request("GET", f"/api/flowmaps/{flowmap_id}")
        return out

    def flowmaps(self) -> list[dict[str, Any]]:
        """The stored flow maps (without grids)."""
        out: list[dict[str, Any]] = self._request("GET", "/api/flowmaps")
        return out

    def create_run(self, config: Mapping[str, Any] | None = None, **fields: Any) -> dict[str, Any]:
        """Queue a run from a run config (``fields`` are merged in); returns ``{id, status}``."""
        body = {**(config or {}), **fields}
        out: dict[str, Any] = self._request("POST", "/api/runs", json=body)
        return out

    def get_run(self, run_id: str) -> dict[str, Any]:
        """The run: status, progress, config, metrics, error, provenance."""
        out: dict[str, Any] = self._request("GET", f"/api/runs/{run_id}")
        return out

    def cancel(self, run_id: str) -> dict[str, Any]:
        """Ask a queued or running run to stop."""
        out: dict[str, Any] = self._request("POST", f"/api/runs/{run_id}/cancel")
        return out

    def wait(self, run_id: str, *, timeout_s: float = 600.0, poll_s: float = 0.2) -> dict[str, Any]:
        """Poll until the run is done, failed or cancelled; returns it. TimeoutError if not."""
        deadline = time.monotonic() + timeout_s
        while True:
            run = self.get_run(run_id)
            if run["status"] in FINISHED:
                return run
            if time.monotonic() > deadline:
                raise TimeoutError(f"run {run_id} still {run['status']} after {timeout_s} s")
            time.sleep(poll_s)

    def series(
        self, run_id: str, *, fields: Iterable[str] | None = None, every: int = 1
    ) -> dict[str, np.ndarray]:
        """The logged series as numpy arrays (missing values as NaN)."""
        params: dict[str, Any] = {"every": every}
        if fields is not None:
            params["fields"] = ",".join(fields)
        body = self._request("GET", f"/api/runs/{run_id}/series", params=params)
        return {
            name: np.array([np.nan if v is None else v for v in values], dtype=np.float64)
            for name, values in body["columns"].items()
        }

    def create_batch(
        self, base: Mapping[str, Any] | None, sweep: Mapping[str, Iterable[Any]]
    ) -> dict[str, Any]:
        """Queue a sweep (cartesian product of ``sweep`` applied to ``base``)."""
        body = {"base": dict(base or {}), "sweep": {k: list(v) for k, v in sweep.items()}}
        out: dict[str, Any] = self._request("POST", "/api/batches", json=body)
        return out

    def get_batch(self, batch_id: str) -> dict[str, Any]:
        """Batch status, counts per state and the metrics table."""
        out: dict[str, Any] = self._request("GET", f"/api/batches/{batch_id}")
        return out

    def wait_batch(
        self, batch_id: str, *, timeout_s: float = 3600.0, poll_s: float = 0.5
    ) -> dict[str, Any]:
        """Poll until no run of the batch is queued or running; returns the batch."""
        deadline = time.monotonic() + timeout_s
        while True:
            batch = self.get_batch(batch_id)
            if batch["status"] == "done":
                return batch
            if time.monotonic() > deadline:
                raise TimeoutError(
                    f"batch {batch_id} not finished after {timeout_s} s: {batch['counts']}"
                )
            time.sleep(poll_s)

    def series_csv(self, run_id: str) -> bytes:
        """A run's logged series as the service's CSV."""
        return self._bytes("GET", f"/api/runs/{run_id}/series.csv")

    # ------------------------------------------------------------- measured logs

    def upload_measurement(
        self,
        source: str | os.PathLike[str],
        *,
        name: str | None = None,
        max_current_ma: float | None = None,
        flowmap_id: str | None = None,
        channels: Mapping[str, str] | None = None,
        allow_duplicate: bool = False,
    ) -> dict[str, Any]:
        """Upload a measured log (any format the service reads); returns the stored log.
        A file already stored raises :class:`ApiError` 409 whose ``existing_id`` names it."""
        import json

        path = Path(source)
        form: dict[str, str] = {}
        if name is not None:
            form["name"] = name
        if max_current_ma is not None:
            form["max_current_ma"] = repr(float(max_current_ma))
        if flowmap_id is not None:
            form["flowmap_id"] = flowmap_id
        if channels:
            form["channels"] = json.dumps(dict(channels))
        if allow_duplicate:
            form["allow_duplicate"] = "true"
        with path.open("rb") as f:
            out: dict[str, Any] = self._request(
                "POST", "/api/measurements", files={"file": (path.name, f)}, data=form
            )
        return out

    def get_measurement(self, measurement_id: str) -> dict[str, Any]:
        """A stored log's metadata."""
        out: dict[str, Any] = self._request("GET", f"/api/measurements/{measurement_id}")
        return out

    def measurement_file(self, measurement_id: str) -> bytes:
        """A stored log's file, byte for byte as it was uploaded (or made)."""
        return self._bytes("GET", f"/api/measurements/{measurement_id}/file")

    def practice(self, body: Mapping[str, Any]) -> dict[str, Any]:
        """Run the excitation plan on the simulated rig and store the log
        (``POST /api/measurements/practice``); returns the stored log with ``practice``."""
        out: dict[str, Any] = self._request(
            "POST", "/api/measurements/practice", json=dict(body), timeout=600.0
        )
        return out

    def validate(self, body: Mapping[str, Any]) -> dict[str, Any]:
        """Replay a stored log through the model (``POST /api/validations``)."""
        out: dict[str, Any] = self._request("POST", "/api/validations", json=dict(body))
        return out

    def excitation_csv(self, **params: Any) -> bytes:
        """The excitation plan as CSV (``duration_s``, ``rate_hz``, ``time_unit``,
        ``angle_unit``)."""
        return self._bytes("GET", "/api/excitation.csv", params=params)

    # ------------------------------------------------------ calibrations and tunings

    def create_calibration(self, body: Mapping[str, Any]) -> dict[str, Any]:
        """Queue a calibration (``run_ids`` or ``measurement_ids``); returns ``{id, status}``."""
        out: dict[str, Any] = self._request("POST", "/api/calibrations", json=dict(body))
        return out

    def get_calibration(self, calibration_id: str) -> dict[str, Any]:
        out: dict[str, Any] = self._request("GET", f"/api/calibrations/{calibration_id}")
        return out

    def create_tuning(self, body: Mapping[str, Any]) -> dict[str, Any]:
        """Queue a tuning; returns ``{id, status}``."""
        out: dict[str, Any] = self._request("POST", "/api/tunings", json=dict(body))
        return out

    def get_tuning(self, tuning_id: str) -> dict[str, Any]:
        out: dict[str, Any] = self._request("GET", f"/api/tunings/{tuning_id}")
        return out

    def wait_job(
        self,
        kind: str,
        job_id: str,
        *,
        timeout_s: float = 3600.0,
        poll_s: float = 0.25,
        on_poll: Callable[[dict[str, Any]], None] | None = None,
    ) -> dict[str, Any]:
        """Poll a calibration or tuning (``kind`` ``calibrations`` or ``tunings``) until it is
        done, failed or cancelled; ``on_poll(record)`` sees every answer."""
        deadline = time.monotonic() + timeout_s
        while True:
            rec: dict[str, Any] = self._request("GET", f"/api/{kind}/{job_id}")
            if on_poll is not None:
                on_poll(rec)
            if rec["status"] in FINISHED:
                return rec
            if time.monotonic() > deadline:
                raise TimeoutError(f"{kind} {job_id} still {rec['status']} after {timeout_s} s")
            time.sleep(poll_s)

    def amplifier_csv(self, calibration_id: str) -> bytes:
        """A calibration's amplifier settings as CSV."""
        return self._bytes("GET", f"/api/calibrations/{calibration_id}/amplifier.csv")

    def controller_json(self, kind: str, job_id: str) -> dict[str, Any]:
        """The deployable parameter set of a calibration or tuning (``kind``)."""
        out: dict[str, Any] = self._request("GET", f"/api/{kind}/{job_id}/controller.json")
        return out

    def controller_h(self, kind: str, job_id: str) -> bytes:
        """The same set as a C header."""
        return self._bytes("GET", f"/api/{kind}/{job_id}/controller.h")
