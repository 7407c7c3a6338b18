"""The built wheel, installed outside the checkout, serves the dashboard, a flow map and a run.

``pip wheel --no-deps`` builds the wheel from a copy of the checkout's packaged files, and pip
installs it into a venv of its own. The venv borrows the dependencies of the test environment
through a ``.pth`` file (no download), but progvalve, progvalve_server, the dashboard and the
shipped maps come from the wheel only: the service runs from a directory outside the checkout,
with no ``PYTHONPATH``.

The venv is made anew on every run, always at the same place under the tests' kernel cache, and
its files keep the times the wheel gives them: numba keys its cache on a source file's path and
time, so the kernels the installed copy's build has compiled stay valid from run to run. The
installed copy has a cache directory of its own beside the checkout's (progvalve.jit), so its
service builds its own engine and runs uncompiled meanwhile, as a fresh install does.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import sysconfig
import time
import zipfile
from datetime import datetime
from pathlib import Path

import httpx
import pytest

from progvalve.flowmap import load_default_flowmap
from tests.conftest import REPO
from tests.server.serverproc import running_server
from tests.waiting import wait_status

pytestmark = pytest.mark.slow

PACKAGED = ("pyproject.toml", "README.md", "LICENSE", "progvalve", "server", "web", "data")
"""What the wheel is built from (pyproject.toml's packages and their files)."""
RUN_BOUND_S = 900.0
"""Hang guard for the first run (uncompiled while the installed copy's engine builds)."""


def build_wheel(out: Path, work: Path) -> Path:
    """``pip wheel --no-deps`` of a copy of the checkout's packaged files; the wheel's path."""
    src = work / "src"
    src.mkdir(parents=True)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for name in PACKAGED:
        path = REPO / name
        if path.is_dir():
            shutil.copytree(path, src / name, ignore=ignore)
        else:
            shutil.copy2(path, src / name)
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", "-w", str(out), str(src)],
        check=True,
        capture_output=True,
        timeout=600,
    )
    (wheel,) = out.glob("progvalve-*.whl")
    return wheel


def install(wheel: Path, venv: Path) -> None:
    """A fresh venv at ``venv`` with ``wheel`` installed and the test environment's
    dependencies on its path; the installed files keep the wheel's times."""
    shutil.rmtree(venv, ignore_errors=True)
    subprocess.run(
        [sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120
    )
    python = venv / "bin" / "python"
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(python), "install", "--quiet",
         "--no-deps", "--no-index", str(wheel)],
        check=True, capture_output=True, timeout=300,
    )  # fmt: skip
    site = Path(run_in(venv, "import sysconfig; print(sysconfig.get_paths()['purelib'])"))
    deps = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    (site / "test-environment.pth").write_text("".join(f"{p}\n" for p in sorted(deps)))
    with zipfile.ZipFile(wheel) as z:
        for info in z.infolist():
            installed = site / info.filename
            if installed.is_file():
                stamp = datetime(*info.date_time).timestamp()
                os.utime(installed, (stamp, stamp))


def outside_env() -> dict[str, str]:
    """The tests' environment without PYTHONPATH and without settings, but with the tests'
    kernel cache."""
    return {
        k: v
        for k, v in os.environ.items()
        if k != "PYTHONPATH" and (not k.startswith("PROGVALVE_") or k == "PROGVALVE_CACHE_DIR")
    }


def run_in(venv: Path, code: str) -> str:
    """Run ``code`` with the venv's Python outside the checkout; its stdout."""
    proc = subprocess.run(
        [str(venv / "bin" / "python"), "-c", code],
        cwd=venv,
        env=outside_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.strip()


def stable_venv() -> Path:
    """Where this checkout's wheel venv is made (see the module docstring)."""
    cache_root = Path(os.environ["PROGVALVE_CACHE_DIR"])
    return cache_root / "wheel-test" / hashlib.sha256(str(REPO).encode()).hexdigest()[:12]


def test_the_wheel_holds_the_service_the_dashboard_and_the_maps(tmp_path: Path) -> None:
    wheel = build_wheel(tmp_path / "wheelhouse", tmp_path)
    names = set(zipfile.ZipFile(wheel).namelist())
    expected = {f"progvalve/{p.relative_to(REPO / 'progvalve')}" for p in py_files("progvalve")}
    expected |= {f"progvalve_server/{p.relative_to(REPO / 'server')}" for p in py_files("server")}
    expected |= {"progvalve_server/web/index.html", "progvalve_server/web/app.js"}
    expected |= {f"progvalve_server/web/js/{p.name}" for p in (REPO / "web" / "js").glob("*.js")}
    expected |= {
        f"progvalve_server/web/vendor/uplot/{p.name}"
        for p in (REPO / "web" / "vendor" / "uplot").iterdir()
    }
    expected |= {f"progvalve/data/{p.name}" for p in (REPO / "data" / "flowmaps").glob("*.csv")}
    assert {"progvalve/data/generic-poppet-30lpm.csv", "progvalve_server/main.py"} <= expected
    assert sorted(expected - names) == []
    assert not [n for n in names if n.startswith("server/")]  # no top-level package "server"
    top = {n.split("/")[0] for n in names if not n.startswith("progvalve-")}
    assert top == {"progvalve", "progvalve_server"}

    venv = stable_venv()
    install(wheel, venv)
    where = run_in(
        venv,
        "import importlib.resources, importlib.util, progvalve, progvalve_server; "
        "print(progvalve.__file__); print(progvalve_server.__file__); "
        "print(importlib.resources.files('progvalve.data')); "
        "print(importlib.util.find_spec('server'))",
    ).splitlines()
    for path in where[:3]:
        assert Path(path).resolve().is_relative_to(venv.resolve()), where
    assert where[3] == "None", where  # nothing named "server" is importable

    data_dir, work = tmp_path / "data", tmp_path / "elsewhere"
    work.mkdir()
    with (
        running_server(
            data_dir,
            tmp_path / "server.log",
            env=outside_env(),
            cwd=work,
            program=[str(venv / "bin" / "progvalve")],
        ) as server,
        httpx.Client(base_url=server.url, timeout=30.0) as http,
    ):
        page = http.get("/")
        assert page.status_code == 200 and "<title>progvalve" in page.text
        for path in ("app.js", "js/events.js", "vendor/uplot/uPlot.iife.min.js"):
            r = http.get(f"/ui/{path}")
            assert r.status_code == 200, path
            assert r.content == (REPO / "web" / path).read_bytes(), path
        maps = http.get("/api/flowmaps").json()
        shipped = [m for m in maps if m["source"] == "default"]
        assert len(shipped) == 1, maps
        grid = http.get(f"/api/flowmaps/{shipped[0]['id']}").json()["grid"]
        fm = load_default_flowmap()  # the checkout's own copy of the shipped map
        assert grid["dp_pa"] == fm.dp_pa.tolist()
        assert grid["command_pct"] == fm.command_pct.tolist()
        r = http.post("/api/runs", json={"duration_s": 1})
        assert r.status_code == 202, r.text
        t0 = time.monotonic()
        run = wait_status(http, f"/api/runs/{r.json()['id']}", RUN_BOUND_S)
        print(f"the installed service's first run took {time.monotonic() - t0:.1f} s")
        assert run["status"] == "done", run
        assert run["metrics"]["e_max_rad"] > 0
    assert "Traceback" not in (tmp_path / "server.log").read_text()


def py_files(top: str) -> list[Path]:
    return [p for p in (REPO / top).rglob("*.py") if "__pycache__" not in p.parts]
