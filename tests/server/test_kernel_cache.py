"""The service's own process loads its kernels (the validation replay) from the service's
kernel cache, the one its builder and workers use, not from wherever the environment of its
import pointed numba."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fastapi.testclient import TestClient

from progvalve.jit import active_cache_dir, refresh_cache_dir
from progvalve.sim import run_samples
from progvalve.validation import replay_chambers
from progvalve_server.main import create_app
from tests.server.conftest import make_settings


def cached_in(kernel: Any) -> Path:
    """Where numba caches ``kernel``'s compiled versions."""
    return Path(kernel._cache._cache_path)


def test_the_service_process_uses_the_cache_its_settings_name(tmp_path: Path) -> None:
    before = active_cache_dir()
    cache = tmp_path / "service-cache"
    # a Dask scheduler (never contacted: no run is posted) keeps the service from building
    # the engine in the empty cache; the cache its own process uses is set all the same
    settings = make_settings(
        tmp_path / "store", cache_dir=cache, dask_scheduler="tcp://127.0.0.1:9"
    )
    try:
        with TestClient(create_app(settings)) as client:
            assert client.get("/api/health").status_code == 200
            expected = cache.resolve() / before.name
            assert active_cache_dir() == expected
            for k in (replay_chambers, run_samples):
                assert cached_in(k).is_relative_to(expected), k
    finally:
        refresh_cache_dir(before.parent)
    assert active_cache_dir() == before
    assert cached_in(run_samples).is_relative_to(before)
