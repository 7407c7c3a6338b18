"""Property-based fuzzing of the HTTP API against its own OpenAPI document (schemathesis).

Every operation of ``/openapi.json`` gets schemathesis's coverage cases (boundary and
just-invalid values of each parameter, methods the path lacks) and a bounded number of random
valid and invalid requests, in process through ASGI. No response may be a server error; each
must use a documented status code and content type and match its documented schema. Path ids
are random strings, and for half of the requests the id of a stored map, run or batch, so the
operations also run on real records. Runs are real simulations cut to 0.05 s
(:func:`tests.server.jobtargets.quick_job`).

Integers the document leaves unbounded (the run config's ``seed``, ``log_every``, ...) are
generated within ±2**80, beyond what 64 bits hold, negative ones included.

Checks that compare the run config's value ranges with the schema (``positive_data_acceptance``,
``negative_data_rejection``) are left out: the schema gives types and defaults, and
``RunConfig.from_dict`` owns the ranges (its 422 names the field).
"""

from __future__ import annotations

import copy
import importlib.util
import itertools
import json
import math
import os
import re
import sys
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from schemathesis import GenerationMode, checks
from schemathesis.python import asgi as schemathesis_asgi

import progvalve
from progvalve import RunConfig
from progvalve.errors import ConfigError
from progvalve.jsonsafe import finite
from progvalve.tuning import CostWeights, check_tuning, tune
from progvalve_server import services
from progvalve_server.config import Settings
from progvalve_server.exceptions import InvalidInputError
from progvalve_server.main import create_app
from progvalve_server.worker import JobInputs, run_job
from tests.server.conftest import DEFAULT_CSV, REPO, make_settings
from tests.server.jobtargets import quick_job
from tests.server.serverproc import running_server
from tests.waiting import wait_status

pytestmark = pytest.mark.slow  # schemathesis over every operation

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
    # a cold worker compiles the kernels first
    wait_status(client, f"/api/batches/{batch['id']}", 600, statuses=("done",))
    assert wait_status(client, f"/api/runs/{run['id']}", 600)["status"] == "done"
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
    loaded = schemathesis.openapi.from_dict(with_wide_integers(copy.deepcopy(app.openapi())))
    loaded.app = app
    loaded.location = "/openapi.json"
    try:
        yield loaded
    finally:
        schemathesis_asgi.shutdown_lifespans()


WIDE_INTEGER = 2**80
"""Bounds given to integers the document leaves unbounded (seed, log_every, ...), so that the
generated requests include integers beyond 64 bits, negative ones and the 2**63 edges."""


def with_wide_integers(node: Any) -> Any:
    """The OpenAPI document with ±2**80 bounds on every unbounded integer schema."""
    if isinstance(node, dict):
        bounded = {"minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum"} & node.keys()
        if node.get("type") == "integer" and not bounded:
            node["minimum"], node["maximum"] = -WIDE_INTEGER, WIDE_INTEGER
        for value in node.values():
            with_wide_integers(value)
    elif isinstance(node, list):
        for value in node:
            with_wide_integers(value)
    return node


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


# ------------------------------------------- accepted configs run, or fail for a physical reason

_DEFAULT_CONFIG = RunConfig().to_dict()


def _leaf_paths(value: Any, prefix: str = "") -> list[str]:
    if isinstance(value, dict):
        return [p for k, v in value.items() for p in _leaf_paths(v, f"{prefix}{k}.")]
    if isinstance(value, list):
        return [p for i, v in enumerate(value) for p in _leaf_paths(v, f"{prefix[:-1]}[{i}].")]
    return [prefix[:-1]] if isinstance(value, int | float) and not isinstance(value, bool) else []


NUMERIC_PATHS = [p for p in _leaf_paths(_DEFAULT_CONFIG) if p != "duration_s"]
EXTREME_NUMBERS = st.one_of(
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=False, allow_infinity=False),
    st.sampled_from(
        [0, -1, 1, 2**63 - 1, 2**63, -(2**63), 10**400, -(10**400), 1e-300, 5e-324, 1e308, -1e308]
    ),
    st.floats(min_value=-2.0, max_value=2.0),
)
"""Numbers a client may send: huge and negative integers, any finite float, small values."""


@st.composite
def short_configs(draw: st.DrawFn, max_fields: int = 4) -> dict[str, Any]:
    """A run config of at most 0.03 s with up to ``max_fields`` numeric fields set to
    arbitrary numbers."""
    config: dict[str, Any] = {
        "duration_s": draw(st.floats(min_value=0.0, max_value=0.03)),
        "controller": draw(st.sampled_from(["arc", "drc", "pid"])),
        "modes": draw(st.sampled_from(["auto", "standard"])),
        "adaptation": {"flow_errors": draw(st.sampled_from(["lumped", "per_valve"]))},
        # the boom moves from the start: errors that only motion reaches are reached
        "trajectory": {"hold_s": draw(st.floats(min_value=0.0, max_value=0.01))},
    }
    for path in draw(st.lists(st.sampled_from(NUMERIC_PATHS), max_size=max_fields, unique=True)):
        set_path(config, path, draw(EXTREME_NUMBERS))
    return config


def set_path(config: dict[str, Any], path: str, value: Any) -> None:
    """Set ``a.b[2].c`` in a partial config, filling lists from the defaults."""
    node: Any = config
    default: Any = _DEFAULT_CONFIG
    parts = re.findall(r"[^.\[\]]+|\[\d+\]", path)
    for part, nxt in zip(parts, [*parts[1:], None], strict=True):
        key: Any = int(part[1:-1]) if part.startswith("[") else part
        default = default[key]
        if nxt is None:
            node[key] = value
        else:
            if isinstance(node, dict) and key not in node:
                node[key] = copy.deepcopy(default) if isinstance(default, list) else {}
            node = node[key]


def _accepted(config: dict[str, Any]) -> RunConfig | None:
    """The config if the API's validation accepts it (what ``POST /api/runs`` checks)."""
    try:
        cfg = services.parse_config(config)
    except InvalidInputError:
        return None
    return cfg if cfg.duration_s <= Settings().max_duration_s else None


@settings(max_examples=EXAMPLES * 8, deadline=None, database=None)
@given(config=short_configs())
def test_every_accepted_run_config_runs_or_fails_for_a_physical_reason(
    config: dict[str, Any],
) -> None:
    cfg = _accepted(config)
    if cfg is None:
        return
    inputs = JobInputs(
        run_id="run-prop",
        config=cfg.to_dict(),
        flowmap_csv=None,
        flowmap_name="",
        max_current_ma=None,
        progress_interval_s=1.0,
    )
    result = run_job(inputs)  # the worker's own code path
    assert result.status in ("done", "failed"), result
    assert not (result.error or "").startswith("simulation error"), (config, result.error)
    json.dumps(finite(result.metrics), allow_nan=False)  # storable as it is reported


@st.composite
def tuning_requests(draw: st.DrawFn) -> dict[str, Any]:
    scenario = draw(short_configs(max_fields=1))
    scenario["duration_s"] = draw(st.floats(min_value=0.01, max_value=1.2))
    scenario.setdefault("trajectory", {})["hold_s"] = draw(st.floats(0.0, 0.6))
    weights = {
        k: draw(st.one_of(st.just(0.0), st.floats(0.0, 1e6)))
        for k in draw(st.lists(st.sampled_from(["tracking", "energy", "chatter"]), unique=True))
    }
    max_factor = draw(
        st.one_of(*[st.floats(1.01, 8.0)] * 4, st.floats(0.5, 200.0), st.just(1.0000000000000002))
    )
    return {"scenario": scenario, "weights": weights, "max_factor": max_factor}


@settings(max_examples=EXAMPLES, deadline=None, database=None)
@given(request=tuning_requests())
def test_every_accepted_tuning_runs_without_an_exception(request: dict[str, Any]) -> None:
    cfg = _accepted(request["scenario"])
    if cfg is None:
        return
    weights = CostWeights(**request["weights"])
    try:
        check_tuning(cfg, weights, request["max_factor"])
    except ConfigError:
        return
    base = progvalve.simulate(cfg)
    if base.status != "done":  # refused when it starts, with the reason: not a code error
        return
    res = tune(cfg, weights=weights, max_factor=request["max_factor"], max_evals=2)
    assert math.isfinite(res.cost) and math.isfinite(res.improvement)


# ------------------------------------------------------- random bodies on a real server


def _bench_module(name: str) -> ModuleType:
    found = importlib.util.spec_from_file_location(name, REPO / "benchmarks" / f"{name}.py")
    assert found is not None and found.loader is not None
    module = importlib.util.module_from_spec(found)
    sys.modules.setdefault(name, module)
    found.loader.exec_module(sys.modules[name])
    return sys.modules[name]


def test_random_bodies_on_every_post_route_get_no_5xx_and_keep_the_connection(
    tmp_path: Path,
) -> None:
    bench = _bench_module("bench_fuzz_bodies")
    with running_server(tmp_path / "store", tmp_path / "server.log") as server:
        out = bench.measure(server.url, n_bodies=EXAMPLES * 12, seed=7)
    assert out["responses_5xx"] == 0, out["examples"]
    assert out["dropped_connections"] == 0, out["examples"]
    assert sum(out["statuses"].values()) == EXAMPLES * 12
    assert "/api/flowmaps" in out["routes"] and "/api/tunings" in out["routes"]
