"""Fixtures of the service tests: apps on temporary data dirs, helpers to wait for runs."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from progvalve.flowmap import load_default_flowmap
from progvalve.units import M3_S_PER_GPM, PA_PER_PSI
from progvalve_server.config import Settings
from progvalve_server.main import create_app
from tests.waiting import HttpClient, eventually, get_json, wait_status

REPO = Path(__file__).resolve().parents[2]
# The in-process apps are reached by TestClient as http://testserver: a name the host guard
# (progvalve_server.security.HostGuard) accepts only when it is listed, as a deployment lists
# its public names. Servers in subprocesses do not inherit it (serverproc.server_env).
os.environ.setdefault("PROGVALVE_ALLOWED_HOSTS", "testserver")
DEFAULT_CSV = (REPO / "data" / "flowmaps" / "generic-poppet-30lpm.csv").read_bytes()
SHORT = {"duration_s": 1.0}
"""A run that takes about 0.2 s of wall time."""
LONG = {"duration_s": 600.0, "log_every": 100}
"""A run that is still running a while after it started: the longest the API takes, about a
second compiled (a 60 s run ends in about 90 ms), its log thinned so that it stores little."""


def make_settings(data_dir: Path, **overrides: Any) -> Settings:
    values: dict[str, Any] = {"data_dir": data_dir, "workers": 1, "prestart_workers": False}
    values.update(overrides)
    return Settings(**values)


@pytest.fixture
def settings(tmp_path: Path) -> Settings:
    return make_settings(tmp_path)


@pytest.fixture
def client(settings: Settings) -> Iterator[TestClient]:
    """A fresh app per test (no simulations expected: the pool starts only if needed)."""
    with TestClient(create_app(settings)) as c:
        yield c


@pytest.fixture(scope="module")
def run_client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    """One app per module for tests that run simulations (the worker starts once)."""
    data_dir = tmp_path_factory.mktemp("store")
    with TestClient(create_app(make_settings(data_dir, prestart_workers=True))) as c:
        yield c


def wait_run(client: HttpClient, run_id: str, timeout_s: float = 60.0) -> dict[str, Any]:
    """The run once it has finished (done, failed or cancelled)."""
    return wait_status(client, f"/api/runs/{run_id}", timeout_s)


def wait_batch(client: HttpClient, batch_id: str, timeout_s: float = 60.0) -> dict[str, Any]:
    """The batch once every run of it has finished."""
    return wait_status(client, f"/api/batches/{batch_id}", timeout_s, statuses=("done",))


def wait_live(client: HttpClient, run_id: str, timeout_s: float = 30.0) -> dict[str, Any]:
    """The run once its worker reports a live row (it is simulating)."""
    return eventually(
        lambda: get_json(client, f"/api/runs/{run_id}"),
        timeout_s,
        until=lambda run: run["live"] is not None,
        what=f"{run_id} to report a live row",
    )


def psi_gpm_csv() -> bytes:
    """The default catalogue map re-expressed in psi and US gal/min."""
    fm = load_default_flowmap()
    lines = ["# default map converted to psi / gpm", "command_pct,dp_psi,q_gpm"]
    for dp, row in zip(fm.dp_pa.tolist(), fm.q_m3_s.tolist(), strict=True):
        for u, q in zip(fm.command_pct.tolist(), row, strict=True):
            lines.append(f"{u:.15g},{dp / PA_PER_PSI:.15g},{q / M3_S_PER_GPM:.15g}")
    return ("\n".join(lines) + "\n").encode()


LIVE_RUN_FIELDS = ("progress", "engine")
"""Fields of a run's row that move by themselves while it runs (how far it has got, how far
the engine's build has got): no request changes them, so :func:`snapshot` leaves them out."""


def snapshot(client: TestClient) -> dict[str, Any]:
    """Everything listable, to check that a refused request stored nothing (the runs' rows
    without their :data:`LIVE_RUN_FIELDS`: a run may be executing meanwhile)."""
    runs = client.get("/api/runs", params={"limit": 1000}).json()
    return {
        "flowmaps": client.get("/api/flowmaps").json(),
        "runs": [{k: v for k, v in r.items() if k not in LIVE_RUN_FIELDS} for r in runs],
        "batches": client.get("/api/batches").json(),
    }
