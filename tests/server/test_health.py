"""Health, OpenAPI document and layering."""

from __future__ import annotations

import subprocess
import sys

from fastapi.testclient import TestClient

import progvalve
from progvalve import RunConfig
from progvalve_server.schemas import BATCH_EXAMPLES, RUN_EXAMPLES
from progvalve_server.sweeps import expand
from tests.server.conftest import REPO


def test_health(client: TestClient) -> None:
    r = client.get("/api/health")
    assert r.status_code == 200
    body = r.json()
    assert (body["status"], body["version"], body["auth"]) == ("ok", progvalve.__version__, False)
    assert body["limits"]["max_duration_s"] == 600.0


def test_openapi_lists_the_contract(client: TestClient) -> None:
    doc = client.get("/openapi.json").json()
    paths = doc["paths"]
    for path, methods in {
        "/api/health": {"get"},
        "/api/flowmaps": {"get", "post"},
        "/api/flowmaps/{flowmap_id}": {"get", "delete"},
        "/api/flowmaps/{flowmap_id}/csv": {"get"},
        "/api/runs": {"get", "post"},
        "/api/runs/{run_id}": {"get", "delete"},
        "/api/runs/{run_id}/cancel": {"post"},
        "/api/runs/{run_id}/series": {"get"},
        "/api/runs/{run_id}/series.csv": {"get"},
        "/api/runs/{run_id}/events": {"get"},
        "/api/batches": {"get", "post"},
        "/api/batches/{batch_id}": {"get"},
        "/api/batches/{batch_id}/table.csv": {"get"},
    }.items():
        assert methods <= set(paths[path]), path
    body = paths["/api/runs"]["post"]["requestBody"]["content"]["application/json"]
    assert "payload_kg" in body["schema"]["properties"]
    assert body["schema"]["properties"]["payload_kg"]["default"] == RunConfig().payload_kg
    assert "ValveDeviation" in doc["components"]["schemas"]
    assert (
        "text/event-stream"
        in paths["/api/runs/{run_id}/events"]["get"]["responses"]["200"]["content"]
    )
    assert client.get("/docs").status_code == 200


def test_examples_are_valid() -> None:
    for example in RUN_EXAMPLES.values():
        RunConfig.from_dict(example["value"])
    for example in BATCH_EXAMPLES.values():
        value = example["value"]
        assert len(expand(value["base"], list(value["sweep"].items()), max_runs=100)) == 8


def test_domain_library_does_not_import_the_service() -> None:
    code = (
        "import sys, progvalve, progvalve.cli, progvalve.client, progvalve_server.worker\n"
        "bad = [m for m in ('fastapi', 'starlette', 'uvicorn', 'httpx', 'viser',"
        " 'progvalve_server.main')"
        " if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO)
