"""A bounded load test on loopback: 50 concurrent clients for 10 s against health, the run
list and a run, while two runs simulate; no request may fail. Latency is measured and
reported by ``benchmarks/bench_load.py`` (30 s), not asserted here."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import httpx

from tests.server.conftest import REPO
from tests.server.serverproc import running_server, server_env


def _bench() -> ModuleType:
    spec = importlib.util.spec_from_file_location(
        "bench_load", REPO / "benchmarks" / "bench_load.py"
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("bench_load", module)  # dataclasses look their module up
    spec.loader.exec_module(sys.modules["bench_load"])
    return sys.modules["bench_load"]


def test_fifty_clients_for_ten_seconds_without_an_error(tmp_path: Path) -> None:
    bench = _bench()
    env = server_env(PROGVALVE_WORKERS="2")
    with running_server(tmp_path / "store", tmp_path / "server.log", env=env) as server:
        out = bench.measure(server.url, clients=50, seconds=10.0, max_requests=5_000)
        assert httpx.get(f"{server.url}/api/health").json()["status"] == "ok"
    print({k: out[k] for k in ("requests", "errors", "throughput_rps", "all")})
    assert out["errors"] == 0, out["error_examples"]
    assert out["requests"] > 50
    assert out["runs_running_at_the_end"] == 2  # both workers simulated throughout
    assert set(out["by_endpoint"]) == {"health", "list", "get"}
