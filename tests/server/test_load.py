"""A bounded load test on loopback: 50 concurrent clients for 10 s against health, the run
list and a run, while two runs simulate; no request may fail. Latency is measured and
reported by ``benchmarks/bench_load.py`` (30 s), not asserted here."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import httpx
import pytest
from fastapi.testclient import TestClient

from progvalve_server.main import create_app
from tests.server.conftest import DEFAULT_CSV, REPO, make_settings
from tests.server.serverproc import running_server, server_env


def _bench() -> ModuleType:
    found = importlib.util.spec_from_file_location(
        "bench_load", REPO / "benchmarks" / "bench_load.py"
    )
    assert found is not None and found.loader is not None
    module = importlib.util.module_from_spec(found)
    sys.modules.setdefault("bench_load", module)  # dataclasses look their module up
    found.loader.exec_module(sys.modules["bench_load"])
    return sys.modules["bench_load"]


@pytest.mark.slow
def test_fifty_clients_for_ten_seconds_without_an_error(tmp_path: Path) -> None:
    bench = _bench()
    # uncompiled kernels: the two 600 s runs keep both workers busy for the whole 10 s (the
    # compiled engine finishes each in about a second)
    env = server_env(PROGVALVE_WORKERS="2", NUMBA_DISABLE_JIT="1")
    with running_server(tmp_path / "store", tmp_path / "server.log", env=env) as server:
        out = bench.measure(server.url, clients=50, seconds=10.0, max_requests=5_000)
        assert httpx.get(f"{server.url}/api/health").json()["status"] == "ok"
    print({k: out[k] for k in ("requests", "errors", "throughput_rps", "all")})
    assert out["errors"] == 0, out["error_examples"]
    assert out["requests"] > 50
    assert out["runs_running_at_the_end"] == 2  # both workers simulated throughout
    assert set(out["by_endpoint"]) == {"health", "list", "get"}


def test_list_cache_serves_a_rendering_again_until_a_write_or_its_age(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    clock = [1000.0]
    monkeypatch.setattr("progvalve_server.response_cache.now_s", lambda: clock[0])
    with TestClient(create_app(make_settings(tmp_path, scene=False, list_cache_s=1.0))) as c:
        repo = c.app.state.progvalve.repo  # type: ignore[attr-defined]
        first = c.get("/api/flowmaps").json()
        fm = first[0]["id"]
        repo.delete_flowmap(fm)  # a change the HTTP layer does not see (as a worker's)
        assert c.get("/api/flowmaps").json() == first  # served again
        assert c.get("/api/flowmaps/" + fm).status_code == 404  # single records are fresh
        clock[0] += 1.5  # older than the cache time
        assert [f["id"] for f in c.get("/api/flowmaps").json()] == [f["id"] for f in first[1:]]
        r = c.post("/api/flowmaps", files={"file": ("a.csv", DEFAULT_CSV)})
        assert r.status_code == 201
        assert r.json()["id"] in {f["id"] for f in c.get("/api/flowmaps").json()}  # a write shows
        assert c.get("/api/flowmaps", params={"x": 1}).status_code == 200  # its own entry


def test_list_cache_can_be_turned_off(tmp_path: Path) -> None:
    with TestClient(create_app(make_settings(tmp_path, scene=False, list_cache_s=0.0))) as c:
        repo = c.app.state.progvalve.repo  # type: ignore[attr-defined]
        first = c.get("/api/flowmaps").json()
        repo.delete_flowmap(first[0]["id"])
        assert len(c.get("/api/flowmaps").json()) == len(first) - 1
