"""Serving and running another checkout's code from this virtualenv, side by side.

A benchmark that compares two versions of the code (``--base DIR``, e.g. a ``git archive``
of ``main`` unpacked in DIR) runs each with ``PYTHONPATH`` set to its checkout and to its
``tools/mypy`` link (``progvalve_server`` is the checkout's ``server/``), so that both the
library and the service come from that checkout, not from this virtualenv's editable install.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a script: the tests' server helper is importable
    sys.path.insert(0, str(REPO))
from tests.server.serverproc import server_env  # noqa: E402

WARM_SCRIPT = """\
import time
t0 = time.perf_counter()
try:  # a checkout that builds its engine in a builder process: the whole of it
    from progvalve.warmup import wait_for_build
    wait_for_build()
except ImportError:
    pass
from progvalve.sim import warm_up
from progvalve_server.routers.validations import warm_up as warm_replay
warm_up()
warm_replay()
print(time.perf_counter() - t0)
"""
"""Compiles (or loads) a checkout's whole engine in its kernel cache, the validation replay
included (which an older service compiled in its API process at start)."""


TIME_RUNS = """
for c in cfgs.values():
    simulate(c)
walls = {k: [] for k in cfgs}
for _ in range(reps):
    for k, c in cfgs.items():
        t0 = time.perf_counter()
        simulate(c)
        walls[k].append(time.perf_counter() - t0)
print(json.dumps(walls))
"""
"""The tail of a timing script run in a checkout's own process: with ``cfgs`` (name → run
config), ``reps``, ``simulate``, ``time`` and ``json`` defined before it, every config once to
warm up, then ``reps`` rounds of each in turn (so the machine's load falls on all alike); prints
the wall times (s) per name as JSON."""


def code_env(code: Path, cache_root: Path | None = None, **extra: str) -> dict[str, str]:
    """The environment that runs ``code``'s progvalve and progvalve_server, with its kernel
    cache at ``cache_root`` (unset: the service's default under its data dir)."""
    if cache_root is not None:
        extra["PROGVALVE_CACHE_DIR"] = str(cache_root)
    env = server_env(**extra)
    if cache_root is None:
        env.pop("PROGVALVE_CACHE_DIR", None)
    env["PYTHONPATH"] = os.pathsep.join(
        [str(code), str(code / "tools" / "mypy"), os.environ.get("PYTHONPATH", "")]
    )
    return env


def run_in_code(code: Path, script: str, *args: str, cache_root: Path | None = None) -> Any:
    """Run ``script`` (``python -c``, with ``args``) in a process of ``code``'s own library
    only (``PYTHONPATH`` its checkout), from its directory; returns the JSON its last line of
    output prints. ``cache_root`` sets ``PROGVALVE_CACHE_DIR`` unless the environment does:
    the kernel cache is keyed by a hash of the kernel sources, so codes may share one."""
    env = {**os.environ, "PYTHONPATH": str(code), "PYTHONDONTWRITEBYTECODE": "1"}
    if cache_root is not None:
        env.setdefault("PROGVALVE_CACHE_DIR", str(cache_root))
    out = subprocess.run(
        [sys.executable, "-c", script, *args],
        env=env,
        cwd=code,
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def warm_cache(code: Path, cache_root: Path) -> float:
    """Compile ``code``'s engine into ``cache_root`` (or load it there); returns wall s."""
    out = subprocess.run(
        [sys.executable, "-c", WARM_SCRIPT],
        env=code_env(code, cache_root),
        cwd=code,
        capture_output=True,
        text=True,
        timeout=1800,
        check=True,
    )
    return float(out.stdout.strip().splitlines()[-1])
