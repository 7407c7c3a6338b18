"""One server per data directory: an exclusive lock on ``<data_dir>/progvalve.lock``.

``progvalve serve`` takes the lock (:func:`fcntl.flock`, exclusive, not waiting) before it
opens the store, and holds it for as long as the process lives; the file then says who holds
it (``{"pid", "host", "port", "started_at"}``). A second server on the same directory finds
the lock taken and stops with a message naming the holder's PID and port, instead of
re-queueing the first one's running runs. The operating system releases the lock when the
holder's process ends in any way, ``kill -9`` included: a lock file left behind by a dead
process does not block the next start (its content is simply rewritten). The file is never
deleted, so two starts cannot end up locking two different files of the same name.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

LOCK_FILE = "progvalve.lock"


class DataDirInUseError(RuntimeError):
    """Another live process holds the data directory's lock."""


@dataclass
class DataDirLock:
    """The held lock of one data directory (release it with :meth:`release`, or let the
    process end)."""

    path: Path
    fd: int

    def release(self) -> None:
        if self.fd >= 0:
            with contextlib.suppress(OSError):
                fcntl.flock(self.fd, fcntl.LOCK_UN)
            os.close(self.fd)
            self.fd = -1


def _holder(fd: int) -> dict[str, Any]:
    """What the lock file says about its holder (empty when it says nothing readable)."""
    with contextlib.suppress(OSError, ValueError):
        os.lseek(fd, 0, os.SEEK_SET)
        data = json.loads(os.read(fd, 4096).decode("utf-8"))
        if isinstance(data, dict):
            return data
    return {}


def lock_data_dir(data_dir: Path, *, host: str, port: int) -> DataDirLock:
    """Take the exclusive lock of ``data_dir`` (created if needed) and record this process.

    Raises :class:`DataDirInUseError` naming the holder's PID and port when another process
    holds it, and :class:`OSError` when the file cannot be created.
    """
    data_dir.mkdir(parents=True, exist_ok=True)
    path = data_dir / LOCK_FILE
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)  # not inherited by child processes
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = _holder(fd)
        os.close(fd)
        pid = holder.get("pid", "unknown")
        where = f"{holder.get('host', '?')}:{holder.get('port', '?')}"
        raise DataDirInUseError(
            f"the data directory {data_dir.resolve()} is in use by another progvalve server "
            f"(PID {pid}, listening on {where}, since {holder.get('started_at', '?')}); stop "
            "it first, or give this one another --data-dir"
        ) from None
    except BaseException:
        os.close(fd)
        raise
    record = {
        "pid": os.getpid(),
        "host": host,
        "port": port,
        "started_at": datetime.now(UTC).isoformat(timespec="seconds"),
    }
    os.ftruncate(fd, 0)
    os.pwrite(fd, (json.dumps(record) + "\n").encode(), 0)
    return DataDirLock(path, fd)
