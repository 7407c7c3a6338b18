"""Property-based fuzzing of the HTTP API against its own OpenAPI document (schemathesis).

Every operation of ``/openapi.json`` gets schemathesis's coverage cases (boundary and
just-invalid values of each parameter, methods the path lacks) and a bounded number of random
valid and invalid requests, in process through ASGI. No response may be a server error; each
must use a documented status code and content type and match its documented schema. Path ids
are random strings, and for half of the requests the id of a stored map, run or batch, so the
operations also run on real records. Runs are real simulations cut to 0.05 s
(:func:`tests.server.jobtargets.quick_job`).

Checks that compare the run config's value ranges with the schema (``positive_data_acceptance``,
``negative_data_rejection``) are left out: the schema gives types and defaults, and
``RunConfig.from_dict`` owns the ranges (its 422 names the field).
"""

from __future__ import annotations

import itertools
import os
import re
import time
from collections.abc import Iterator
from typing import Any

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from schemathesis import GenerationMode, checks
from schemathesis.python import asgi as schemathesis_asgi

from server.config import Settings
from server.main import create_app
from tests.server.conftest import DEFAULT_CSV, make_settings
from tests.server.jobtargets import quick_job

EXAMPLES = int(os.environ.get("PROGVALVE_FUZZ_EXAMPLES", "25"))
"""Generated requests per operation and mode (valid, invalid); about 30 s in all at 25."""

CHECKS = [
    checks.not_a_server_error,
    checks.status_code_conformance,
    checks.content_type_conformance,
    checks.response_headers_conformance,
    checks.response_schema_conformance,
    checks.allow_header_conformance,
]

REAL_IDS: dict[str, list[str]] = {}
"""Path parameter name → ids of stored records, filled by the fixture."""
_counter = itertools.count()


def _seed_records(client: TestClient) -> dict[str, list[str]]:
    fm = client.post("/api/flowmaps", files={"file": ("real.csv", DEFAULT_CSV)}).json()
    run = client.post("/api/runs", json={"duration_s": 1.0, "flowmap_id": fm["id"]}).json()
    batch = client.post("/api/batches", json={"sweep": {"payload_kg": [0, 10]}}).json()
    deadline = time.monotonic() + 60
    while client.get(f"/api/batches/{batch['id']}").json()["status"] != "done" or (
        client.get(f"/api/runs/{run['id']}").json()["status"] != "done"
    ):
        assert time.monotonic() < deadline
        time.sleep(0.05)
    return {"flowmap_id": [fm["id"]], "run_id": [run["id"]], "batch_id": [batch["id"]]}


HTTP_METHODS = ("get", "put", "post", "delete", "patch")


def _operations() -> list[str]:
    """``METHOD /path`` of every documented operation (an app that is never started)."""
    doc = create_app(Settings(scene=False)).openapi()
    return [
        f"{m.upper()} {p}" for p, item in doc["paths"].items() for m in item if m in HTTP_METHODS
    ]


OPERATIONS = _operations()


@pytest.fixture(scope="module")
def api_schema(tmp_path_factory: pytest.TempPathFactory) -> Iterator[schemathesis.BaseSchema]:
    data_dir = tmp_path_factory.mktemp("fuzz")
    with TestClient(create_app(make_settings(data_dir, scene=False), job_target=quick_job)) as c:
        REAL_IDS.update(_seed_records(c))
    # schemathesis starts (and at the end stops) the app's lifespan itself; the 3D scene is
    # on, so its endpoints answer rather than 503
    app = create_app(make_settings(data_dir), job_target=quick_job)
    loaded = schemathesis.openapi.from_asgi("/openapi.json", app)
    try:
        yield loaded
    finally:
        schemathesis_asgi.shutdown_lifespans()


def _with_real_ids(case: schemathesis.Case[Any]) -> None:
    """Every second request on an existing record (never deleting the seeded ones)."""
    params: dict[str, Any] | None = case.path_parameters
    if not params or case.method.upper() == "DELETE" or next(_counter) % 2:
        return
    for name in params:
        if name in REAL_IDS:
            params[name] = REAL_IDS[name][0]


@pytest.mark.parametrize("operation", OPERATIONS)
def test_operation_matches_its_openapi_document(
    api_schema: schemathesis.BaseSchema, operation: str
) -> None:
    method, path = operation.split(" ", 1)
    op = api_schema[path][method]
    # the coverage phase: boundary and just-invalid values of every parameter, and methods
    # the path does not have, generated deterministically
    modes = [GenerationMode.POSITIVE, GenerationMode.NEGATIVE]
    config = api_schema.config.generation_for(operation=op)
    for case in api_schema.iter_coverage_cases(
        op, generation_modes=modes, generation_config=config
    ):
        _with_real_ids(case)
        case.call_and_validate(checks=[*CHECKS, checks.unsupported_method])
    # the fuzzing phase: random valid and invalid requests
    cases = st.one_of(
        op.as_strategy(GenerationMode.POSITIVE), op.as_strategy(GenerationMode.NEGATIVE)
    )

    @settings(
        max_examples=2 * EXAMPLES,
        deadline=None,
        database=None,
        suppress_health_check=list(HealthCheck),
    )
    @given(case=cases)
    def check(case: schemathesis.Case[Any]) -> None:
        _with_real_ids(case)
        case.call_and_validate(checks=CHECKS)

    check()


def test_methods_a_path_lacks_get_405_with_the_right_allow(
    api_schema: schemathesis.BaseSchema,
) -> None:
    doc = api_schema.raw_schema
    with schemathesis_asgi.get_client(api_schema.app) as client:  # the running app
        for path, item in doc["paths"].items():
            documented = {m.upper() for m in item if m in HTTP_METHODS}
            url = re.sub(r"\{(\w+)\}", lambda m: REAL_IDS.get(m[1], ["x-none"])[0], path)
            for method in sorted({"GET", "PUT", "POST", "DELETE", "PATCH"} - documented):
                r = client.request(method, url)
                assert r.status_code == 405, (method, path, r.text)
                allowed = {m.strip() for m in r.headers["allow"].split(",")}
                assert documented <= allowed <= documented | {"HEAD"}, (method, path, allowed)
                assert r.json() == {"detail": "Method Not Allowed"}
