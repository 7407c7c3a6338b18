"""Bad input: 422 naming the field or the CSV line and column, 413, 404, 409, never 500,
and nothing stored after a refused request."""

from __future__ import annotations

from typing import Any

import pytest
from fastapi.testclient import TestClient

from progvalve_server.config import Settings
from progvalve_server.sweeps import field_loc
from tests.server.conftest import DEFAULT_CSV, snapshot, wait_run

HEADER_LINE = 5  # four comment lines, then the header


def only_error(r: Any, status: int = 422) -> dict[str, Any]:
    assert r.status_code == status, r.text
    detail = r.json()["detail"]
    assert isinstance(detail, list) and len(detail) == 1, detail
    item: dict[str, Any] = detail[0]
    assert item["msg"]
    return item


@pytest.mark.parametrize(
    ("config", "field"),
    [
        ({"payload_kg": -1}, "payload_kg"),
        ({"payload_kg": 100}, "payload_kg"),
        ({"duration_s": 0}, "duration_s"),
        ({"controller": "lqr"}, "controller"),
        ({"gains": {"k1": 0}}, "gains.k1"),
        ({"gains": {"k2": -5}}, "gains.k2"),
        ({"valves": [{}, {}, {"gain_error": 5}, {}, {}]}, "valves[2].gain_error"),
        ({"valves": [{}, {}, {"gain_error": "x"}, {}, {}]}, "valves[2].gain_error"),
        ({"trajectory": {"v_max_rad_s": 0}}, "trajectory.v_max_rad_s"),
        ({"modes": "eco"}, "modes"),
        ({"no_such_field": 1}, "no_such_field"),
        ({"seed": 1.5}, "seed"),
    ],
)
def test_run_config_422_names_the_field(
    client: TestClient, config: dict[str, Any], field: str
) -> None:
    before = snapshot(client)
    item = only_error(client.post("/api/runs", json=config))
    assert item["field"] == field
    assert item["type"] == "config_error"
    assert snapshot(client) == before


def test_nan_is_refused_not_500(client: TestClient) -> None:
    body = b'{"payload_kg": NaN}'
    item = only_error(
        client.post("/api/runs", content=body, headers={"content-type": "application/json"})
    )
    assert item["field"] == "payload_kg"
    item = only_error(
        client.post(
            "/api/runs",
            content=b'{"duration_s": Infinity}',
            headers={"content-type": "application/json"},
        )
    )
    assert item["field"] == "duration_s"


def test_malformed_bodies(client: TestClient) -> None:
    for body in (b"[1, 2]", b"{not json", b'"x"'):
        r = client.post("/api/runs", content=body, headers={"content-type": "application/json"})
        assert r.status_code == 422, body
        assert isinstance(r.json()["detail"], list)
    assert client.post("/api/runs").status_code == 422


def test_unknown_flowmap_in_run(client: TestClient) -> None:
    before = snapshot(client)
    item = only_error(client.post("/api/runs", json={"flowmap_id": "fm-nope"}))
    assert item["field"] == "flowmap_id"
    assert snapshot(client) == before


def _bad_csv(line_no: int, new_line: str) -> bytes:
    lines = DEFAULT_CSV.decode().split("\n")
    lines[line_no - 1] = new_line
    return "\n".join(lines).encode()


@pytest.mark.parametrize(
    ("data", "line", "column"),
    [
        (_bad_csv(HEADER_LINE + 3, "10,3.5,abc"), HEADER_LINE + 3, "q_lpm"),
        (_bad_csv(HEADER_LINE + 3, "10,-3.5,0"), HEADER_LINE + 3, "dp_bar"),
        (_bad_csv(HEADER_LINE + 3, "150,3.5,0"), HEADER_LINE + 3, "command_pct"),
        (_bad_csv(HEADER_LINE + 3, "10,3.5,-1"), HEADER_LINE + 3, "q_lpm"),
        (_bad_csv(HEADER_LINE + 12, "55,3.5,0.1"), HEADER_LINE + 12, "q_lpm"),
        (_bad_csv(HEADER_LINE, "command_pct,dp_bar,flow"), HEADER_LINE, None),
    ],
    ids=[
        "not-a-number",
        "negative-dp",
        "command-over-100",
        "negative-flow",
        "flow-decreasing-in-command",
        "missing-column",
    ],
)
def test_csv_422_names_line_and_column(
    client: TestClient, data: bytes, line: int, column: str | None
) -> None:
    before = snapshot(client)
    r = client.post("/api/flowmaps", files={"file": ("bad.csv", data, "text/csv")})
    item = only_error(r)
    assert item["type"] == "flowmap_error"
    assert item["line"] == line
    assert item["column"] == column
    assert f"line {line}" in item["msg"]
    assert snapshot(client) == before


def test_csv_not_utf8_and_empty(client: TestClient) -> None:
    item = only_error(client.post("/api/flowmaps", files={"file": ("x.csv", b"\xff\xfe\x00")}))
    assert item["line"] == 1
    item = only_error(client.post("/api/flowmaps", files={"file": ("x.csv", b"")}))
    assert item["type"] == "flowmap_error"


def test_upload_form_errors(client: TestClient) -> None:
    assert client.post("/api/flowmaps").status_code == 422
    r = client.post(
        "/api/flowmaps", files={"file": ("x.csv", DEFAULT_CSV)}, data={"max_current_ma": "nan"}
    )
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", "max_current_ma"]
    r = client.post(
        "/api/flowmaps", files={"file": ("x.csv", DEFAULT_CSV)}, data={"max_current_ma": "-3"}
    )
    assert r.status_code == 422


def test_upload_over_limit_413(client: TestClient, settings: Settings) -> None:
    before = snapshot(client)
    limit = settings.max_upload_bytes
    just_over = DEFAULT_CSV + b"#" * (limit - len(DEFAULT_CSV) + 1)
    r = client.post("/api/flowmaps", files={"file": ("big.csv", just_over)})
    assert r.status_code == 413, r.text
    assert str(limit) in r.json()["detail"]
    huge = b"#" * (3 * limit)
    r = client.post("/api/flowmaps", files={"file": ("huge.csv", huge)})
    assert r.status_code == 413
    assert "detail" in r.json()
    assert snapshot(client) == before
    exactly = DEFAULT_CSV + b"#" * (limit - len(DEFAULT_CSV))
    assert client.post("/api/flowmaps", files={"file": ("ok.csv", exactly)}).status_code == 201


@pytest.mark.parametrize(
    ("method", "path"),
    [
        ("GET", "/api/flowmaps/fm-nope"),
        ("DELETE", "/api/flowmaps/fm-nope"),
        ("GET", "/api/flowmaps/fm-nope/csv"),
        ("GET", "/api/runs/run-nope"),
        ("DELETE", "/api/runs/run-nope"),
        ("POST", "/api/runs/run-nope/cancel"),
        ("GET", "/api/runs/run-nope/series"),
        ("GET", "/api/runs/run-nope/series.csv"),
        ("GET", "/api/runs/run-nope/events"),
        ("GET", "/api/batches/batch-nope"),
        ("POST", "/api/batches/batch-nope/cancel"),
        ("GET", "/api/batches/batch-nope/table.csv"),
    ],
)
def test_unknown_ids_404(client: TestClient, method: str, path: str) -> None:
    r = client.request(method, path)
    assert r.status_code == 404
    assert "not found" in r.json()["detail"]


def test_query_validation(client: TestClient) -> None:
    assert client.get("/api/runs", params={"limit": 0}).status_code == 422
    assert client.get("/api/runs", params={"status": "sleeping"}).status_code == 422


def test_delete_flowmap_in_use_409(client: TestClient) -> None:
    fm = client.post("/api/flowmaps", files={"file": ("m.csv", DEFAULT_CSV)}).json()
    # the app of this fixture starts no workers until a run is dispatched; a long run keeps
    # the map in use while we try to delete it
    run = client.post("/api/runs", json={"flowmap_id": fm["id"], "duration_s": 60}).json()
    before = snapshot(client)
    r = client.delete(f"/api/flowmaps/{fm['id']}")
    assert r.status_code == 409
    assert run["id"] in r.json()["detail"]
    assert client.get(f"/api/flowmaps/{fm['id']}").status_code == 200
    assert snapshot(client)["flowmaps"] == before["flowmaps"]
    assert client.post(f"/api/runs/{run['id']}/cancel").status_code == 202
    assert wait_run(client, run["id"])["status"] == "cancelled"
    assert client.delete(f"/api/flowmaps/{fm['id']}").status_code == 204


def test_delete_flowmap_a_run_believes_for_one_valve_409(client: TestClient) -> None:
    fm = client.post("/api/flowmaps", files={"file": ("m.csv", DEFAULT_CSV)}).json()
    ids = [None, None, fm["id"], None, None]  # valve 3's map only, the catalogue is the default
    run = client.post("/api/runs", json={"duration_s": 60, "valve_flowmap_ids": ids}).json()
    assert client.get(f"/api/runs/{run['id']}").json()["valve_flowmap_ids"] == ids
    r = client.delete(f"/api/flowmaps/{fm['id']}")
    assert r.status_code == 409 and run["id"] in r.json()["detail"]
    assert client.post(f"/api/runs/{run['id']}/cancel").status_code == 202
    assert wait_run(client, run["id"])["status"] == "cancelled"
    assert client.delete(f"/api/flowmaps/{fm['id']}").status_code == 204


@pytest.mark.parametrize(
    ("body", "loc", "field"),
    [
        ({"sweep": {"payload_kg": [0, 99]}}, ["body", "sweep", "payload_kg"], "payload_kg"),
        (
            {"sweep": {"valves[7].gain_error": [0.1]}},
            ["body", "sweep", "valves[7].gain_error"],
            "valves[7].gain_error",
        ),
        (
            {"sweep": {"valves[2].gain_error": [0.0, 9.0]}},
            ["body", "sweep", "valves[2].gain_error"],
            "valves[2].gain_error",
        ),
        ({"sweep": {"gains.k9": [1]}}, ["body", "sweep", "gains.k9"], "gains.k9"),
        ({"sweep": {"gains..k1": [1]}}, ["body", "sweep", "gains..k1"], "gains..k1"),
        ({"sweep": {"controller": []}}, ["body", "sweep", "controller"], "controller"),
        (
            {"base": {"gains": {"k3": 0}}, "sweep": {"payload_kg": [0]}},
            ["body", "base", "gains", "k3"],
            "gains.k3",
        ),
        ({"sweep": {"flowmap_id": ["fm-nope"]}}, ["body", "sweep", "flowmap_id"], "flowmap_id"),
    ],
)
def test_batch_422_names_the_path(
    client: TestClient, body: dict[str, Any], loc: list[Any], field: str
) -> None:
    before = snapshot(client)
    item = only_error(client.post("/api/batches", json=body))
    assert item["loc"] == loc
    assert item["field"] == field
    assert snapshot(client) == before


def test_batch_too_large(client: TestClient) -> None:
    before = snapshot(client)
    body = {"sweep": {"payload_kg": list(range(40)), "seed": list(range(40))}}
    item = only_error(client.post("/api/batches", json=body))
    assert item["loc"] == ["body", "sweep"]
    assert "1600" in item["msg"]
    assert snapshot(client) == before
    r = client.post("/api/batches", json={"sweep": {"payload_kg": "abc"}})
    assert r.status_code == 422


# ------------------------------------------- values the engine or the store would refuse

BIG = 2**63
ENGINE_REFUSED: list[tuple[dict[str, Any], str]] = [
    ({"seed": -1}, "seed"),
    ({"seed": BIG}, "seed"),
    ({"seed": -BIG - 1}, "seed"),
    ({"seed": 10**30}, "seed"),
    ({"seed": 1e308}, "seed"),
    ({"duration_s": 10**400}, "duration_s"),
    ({"gains": {"k3": -(10**400)}}, "gains.k3"),
    ({"plant_substeps": 1e308}, "plant_substeps"),
    ({"plant_substeps": 0}, "plant_substeps"),
    ({"plant_integrator": "euler"}, "plant_integrator"),
    ({"log_every": -BIG - 1}, "log_every"),
    ({"sensor_noise_q_rad": 1e308}, "sensor_noise_q_rad"),
    ({"sensor_noise_p_pa": 1e308}, "sensor_noise_p_pa"),
    ({"duration_s": 0.0005}, "duration_s"),
    ({"duration_s": 0.004, "dt_control_s": 0.005}, "duration_s"),
    ({"trajectory": {"a_max_rad_s2": 5e-324}}, "trajectory.a_max_rad_s2"),
    ({"trajectory": {"jerk_max_rad_s3": 1e308}}, "trajectory.jerk_max_rad_s3"),
    ({"trajectory": {"q_end_rad": 1e308}}, "trajectory.q_end_rad"),
    # they used to overflow or divide by zero inside the model (squares of eq. 13 and 30)
    ({"gains": {"z3_scale_n": 1e-300}}, "gains.z3_scale_n"),
    ({"gains": {"eps_p": 1e300}}, "gains.eps_p"),
    (
        {"trajectory": {"v_max_rad_s": 1e300, "a_max_rad_s2": 1e300, "jerk_max_rad_s3": 1e300}},
        "trajectory.v_max_rad_s",
    ),
    ({"uncertainty": {"flow_error_bound_lpm": 1e300}}, "uncertainty.flow_error_bound_lpm"),
    ({"uncertainty": {"fast_flow_bound_lpm": 1e300}}, "uncertainty.fast_flow_bound_lpm"),
]


@pytest.mark.parametrize(("config", "field"), ENGINE_REFUSED)
def test_values_the_engine_or_store_would_refuse_get_422(
    client: TestClient, config: dict[str, Any], field: str
) -> None:
    before = snapshot(client)
    r = client.post("/api/runs", json=config)
    assert r.status_code == 422, r.text
    items = r.json()["detail"]
    item = items[0]
    assert item["field"] == field and item["type"] == "config_error", item
    # every bad field of the config is named, each once (the library stops at the first)
    fields = [i["field"] for i in items]
    assert len(set(fields)) == len(fields) and set(fields) <= leaf_paths(config), items
    r = client.post("/api/batches", json={"base": config, "sweep": {"payload_kg": [0]}})
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["field"] == field
    if "." not in field:  # the same value as one of a sweep's values
        base = {k: v for k, v in config.items() if k != field}
        r = client.post("/api/batches", json={"base": base, "sweep": {field: [config[field]]}})
        assert r.status_code == 422, r.text
        assert r.json()["detail"][0]["loc"] == ["body", "sweep", field]
    assert snapshot(client) == before


def leaf_paths(config: dict[str, Any], prefix: str = "") -> set[str]:
    """The run-config paths of the values in ``config`` (``trajectory.v_max_rad_s``)."""
    out: set[str] = set()
    for k, v in config.items():
        path = f"{prefix}{k}"
        out |= leaf_paths(v, f"{path}.") if isinstance(v, dict) else {path}
    return out


def test_every_bad_field_of_a_run_config_is_named(client: TestClient) -> None:
    before = snapshot(client)
    body = {
        "payload_kg": -5,
        "trajectory": {"v_max_rad_s": 1e300, "a_max_rad_s2": 1e300, "jerk_max_rad_s3": 1e300},
        "valves": [{}, {}, {"gain_error": 5}, {}, {"deadband_shift_pct": 99}],
        "adaptation": {"gamma": [1, -1, 1, 1]},
    }
    r = client.post("/api/runs", json=body)
    assert r.status_code == 422, r.text
    items = r.json()["detail"]
    assert {i["field"] for i in items} == {
        "payload_kg",
        "valves[2].gain_error",
        "valves[4].deadband_shift_pct",
        "trajectory.v_max_rad_s",
        "trajectory.a_max_rad_s2",
        "trajectory.jerk_max_rad_s3",
        "adaptation.gamma[1]",
    }, items
    assert len(items) == 7
    for i in items:
        assert i["type"] == "config_error" and i["msg"], i
        assert i["loc"] == ["body", *field_loc(i["field"])], i
    assert snapshot(client) == before


def test_largest_seed_is_accepted(client: TestClient) -> None:
    r = client.post("/api/runs", json={"duration_s": 0.01, "seed": BIG - 1})
    assert r.status_code == 202, r.text
    assert client.get(f"/api/runs/{r.json()['id']}").json()["provenance"]["seed"] == BIG - 1
    assert client.post(f"/api/runs/{r.json()['id']}/cancel").status_code in (202, 409)


@pytest.mark.parametrize(
    ("body", "loc"),
    [
        ({"scenario": {"duration_s": 0.2}}, ["body", "scenario", "duration_s"]),
        (
            {"scenario": {"duration_s": 2, "trajectory": {"hold_s": 1.8}}},
            ["body", "scenario", "duration_s"],
        ),
        (
            {"scenario": {"duration_s": 2, "trajectory": {"q_end_rad": -0.3}}},
            ["body", "scenario", "trajectory", "q_end_rad"],
        ),
        ({"weights": {"tracking": 0, "energy": 0, "chatter": 0}}, ["body", "weights"]),
        ({"max_factor": 1.0000000000000002}, ["body", "max_factor"]),
        ({"max_factor": 1e308}, ["body", "max_factor"]),
        ({"max_evals": 2**63}, ["body", "max_evals"]),
    ],
)
def test_tunings_the_search_could_not_carry_out_get_422(
    client: TestClient, body: dict[str, Any], loc: list[Any] | None
) -> None:
    before = client.get("/api/tunings").json()
    r = client.post("/api/tunings", json={"scenario": {"duration_s": 2}, **body})
    assert r.status_code == 422, r.text
    if loc is not None:
        assert r.json()["detail"][0]["loc"] == loc
    assert client.get("/api/tunings").json() == before


def test_tuning_with_an_infinite_weight_gets_422(client: TestClient) -> None:
    body = b'{"scenario": {"duration_s": 2}, "weights": {"tracking": 1e999}}'
    r = client.post("/api/tunings", content=body, headers={"Content-Type": "application/json"})
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"][:2] == ["body", "weights"]


def test_chunked_upload_over_the_limit_gets_413(client: TestClient) -> None:
    before = snapshot(client)
    boundary = "b0undary"
    head = (
        f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="big.csv"\r\n'
        "Content-Type: text/csv\r\n\r\n"
    ).encode()

    def chunks() -> Any:  # a generator body: sent chunked, with no Content-Length
        yield head
        for _ in range(10):  # 10 MB
            yield b"#" * (1024 * 1024)
        yield f"\r\n--{boundary}--\r\n".encode()

    r = client.post(
        "/api/flowmaps",
        content=chunks(),
        headers={"Content-Type": f"multipart/form-data; boundary={boundary}"},
    )
    assert r.status_code == 413, r.text
    assert "over the limit" in r.json()["detail"]
    assert snapshot(client) == before
