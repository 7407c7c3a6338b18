"""The service on a Dask cluster: ``PROGVALVE_DASK_SCHEDULER`` names a ``LocalCluster`` that
this test starts; runs go to its workers, with live progress and cancellation, and a batch
gives the same metrics as on the local pool."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from progvalve.jit import cache_dir
from tests.server.conftest import wait_batch, wait_live, wait_run
from tests.server.serverproc import running_server, server_env

pytestmark = pytest.mark.slow  # a Dask cluster and two served apps

BATCH = {
    "base": {"duration_s": 2.0, "sensor_noise_q_rad": 1e-4},
    "sweep": {"payload_kg": [0, 5, 10, 15, 20, 25, 30, 35, 40, 45], "seed": [3, 4]},
}
"""20 runs; sensor noise makes each depend on its seed."""
SLOW = {"duration_s": 600.0, "adaptation": {"flow_errors": "per_valve"}}
"""A run long enough to be cancelled while it runs (about a minute of wall time)."""


@pytest.fixture(scope="module")
def dask_cluster() -> Iterator[Any]:
    distributed = pytest.importorskip("dask.distributed")
    cluster = distributed.LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=False,
        protocol="tcp",
        host="127.0.0.1",
        dashboard_address=":0",
    )
    try:
        yield cluster
    finally:
        cluster.close()


def _batch_metrics(http: httpx.Client) -> list[dict[str, Any]]:
    r = http.post("/api/batches", json=BATCH)
    assert r.status_code == 202, r.text
    batch_id = r.json()["id"]
    batch = wait_batch(http, batch_id, 300)
    assert batch["counts"]["done"] == 20, batch["counts"]
    runs = [http.get(f"/api/runs/{rid}").json() for rid in batch["run_ids"]]
    return [{"config": r["config"], "metrics": r["metrics"]} for r in runs]


def test_batch_and_cancel_on_a_dask_cluster(tmp_path: Path, dask_cluster: Any) -> None:
    # The service's default kernel cache is in its data dir. It starts as a copy of the tests'
    # cache (compiling the kernels again would take minutes); every other place a cache could
    # be (numba's, the user's) is an empty folder of the test's, and stays empty.
    shared = cache_dir()
    own = tmp_path / "local" / "kernel-cache" / shared.name
    if shared.is_dir():
        shutil.copytree(shared, own)
    elsewhere = tmp_path / "home"
    own_cache = server_env(
        HOME=str(elsewhere), XDG_CACHE_HOME=str(elsewhere / ".cache"),
        NUMBA_CACHE_DIR=str(elsewhere / "numba"),
    )  # fmt: skip
    own_cache.pop("PROGVALVE_CACHE_DIR", None)
    with (
        running_server(tmp_path / "local", tmp_path / "local.log", env=own_cache) as local,
        httpx.Client(base_url=local.url, timeout=30.0) as http,
    ):
        on_pool = _batch_metrics(http)
        # the workers, and the API process that loads the validation replay, found (or
        # compiled) the kernels in the data dir's cache, nowhere else
        assert list(own.rglob("*.nbi"))
        assert not list(elsewhere.rglob("*.nbi")) and not list(elsewhere.rglob("*.nbc"))

    env = server_env(
        PROGVALVE_DASK_SCHEDULER=str(dask_cluster.scheduler_address), PROGVALVE_WORKERS="2"
    )
    with (
        running_server(tmp_path / "dask", tmp_path / "dask.log", env=env) as server,
        httpx.Client(base_url=server.url, timeout=30.0) as http,
    ):
        on_dask = _batch_metrics(http)
        assert on_dask == on_pool
        prefixes = dask_cluster.scheduler.task_prefixes
        assert "run_job" in prefixes  # the runs went to the cluster's workers
        assert sum(prefixes["run_job"].state_counts.values()) >= 20

        # a run on the cluster reports live progress and stops when cancelled
        rid = http.post("/api/runs", json=SLOW).json()["id"]
        running = wait_live(http, rid, 120)
        assert running["status"] == "running" and running["live"]["t_s"] >= 0
        assert http.post(f"/api/runs/{rid}/cancel").status_code == 202
        run = wait_run(http, rid, 120)
        assert run["status"] == "cancelled", run
        assert server.proc.poll() is None
