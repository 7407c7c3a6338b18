"""A real ``progvalve serve`` in a subprocess, for the crash, start-up, security and load tests.

The server runs in its own session (process group), so a test can ``kill -9`` the server
process alone, as a crash would, and afterwards clean up whatever the group still holds.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path

import httpx

from tests.server.conftest import REPO
from tests.waiting import WaitTimeoutError, eventually


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def server_env(**overrides: str) -> dict[str, str]:
    """The test process's environment, with the repository importable and no stray settings."""
    env = {
        k: v
        for k, v in os.environ.items()
        if not k.startswith("PROGVALVE_") or k == "PROGVALVE_CACHE_DIR"  # the tests' kernels
    }
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])
    env["PROGVALVE_SCENE"] = "false"  # the 3D scene is not under test here
    env.update(overrides)
    return env


PROGVALVE = (sys.executable, "-m", "progvalve.cli")
"""The command line of the checkout, run by the test interpreter."""


def serve_command(
    port: int, data_dir: Path, *extra: str, program: Sequence[str] = PROGVALVE
) -> list[str]:
    return [
        *program,
        "serve",
        "--port",
        str(port),
        "--data-dir",
        str(data_dir),
        *extra,
    ]


class ServerProcess:
    """A started ``progvalve serve``; ``url`` once healthy."""

    def __init__(
        self,
        data_dir: Path,
        log: Path,
        *,
        env: dict[str, str] | None = None,
        prefix: Sequence[str] = (),
        extra: Sequence[str] = (),
        cwd: Path = REPO,
        program: Sequence[str] = PROGVALVE,
    ) -> None:
        self.port = free_port()
        self.log = log
        with log.open("ab") as out:
            self.proc = subprocess.Popen(
                [*prefix, *serve_command(self.port, data_dir, *extra, program=program)],
                cwd=cwd,
                env=env or server_env(),
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        self.pgid = self.proc.pid
        self.url = f"http://127.0.0.1:{self.port}"

    def wait_healthy(self, timeout_s: float = 60.0) -> None:
        """Until ``GET /api/health`` answers 200; fails at once if the process has ended."""

        def healthy() -> bool:
            assert self.proc.poll() is None, self.log.read_text()
            return httpx.get(f"{self.url}/api/health", timeout=1.0).status_code == 200

        try:
            eventually(
                healthy,
                timeout_s,
                ignoring=(httpx.TransportError,),
                what=f"the server on port {self.port} to answer /api/health",
                interval_s=0.1,
            )
        except WaitTimeoutError as exc:
            raise WaitTimeoutError(f"{exc}\n{self.log.read_text()}") from None

    def kill9(self) -> None:
        """SIGKILL the server process only (its workers are left to notice by themselves)."""
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=10)

    def group_alive(self) -> bool:
        """True while any process of the server's process group is alive."""
        try:
            os.killpg(self.pgid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:  # pragma: no cover - a zombie or a foreign group
            return True
        return True

    def stop(self) -> int:
        """SIGTERM and wait; then make sure nothing of the group is left. Returns the code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.cleanup()
        return self.proc.returncode

    def cleanup(self) -> None:
        """Kill whatever is left in the server's process group."""
        with contextlib.suppress(WaitTimeoutError):  # the rest is killed
            eventually(lambda: not self.group_alive(), 5.0, what="the server's processes to exit")
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.pgid, signal.SIGKILL)


@contextlib.contextmanager
def running_server(
    data_dir: Path,
    log: Path,
    *,
    env: dict[str, str] | None = None,
    cwd: Path = REPO,
    program: Sequence[str] = PROGVALVE,
    timeout_s: float = 60.0,
) -> Iterator[ServerProcess]:
    """``progvalve serve`` (``program``: the checkout's by default), healthy, then stopped."""
    server = ServerProcess(data_dir, log, env=env, cwd=cwd, program=program)
    try:
        server.wait_healthy(timeout_s)
        yield server
    finally:
        server.stop()
