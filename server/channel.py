"""Live link between the API process and a job in a worker: progress up, cancellation down.

The API process listens on 127.0.0.1 (:class:`multiprocessing.connection.Listener` with a
random authentication key, :class:`LinkHub`). A job given a :class:`JobLink` connects when it
starts (:class:`LinkClient`), names its job, sends ``("progress", payload)`` messages and, when
polled, reads the ``"cancel"`` message the hub sends to stop it. This works the same for the
local pool's processes and for the workers of a Dask cluster on this machine. A job that cannot
connect (a worker on another host) runs without live progress and can be cancelled only before
it starts; its final values still come back with its result.

Standard library only: the worker processes import this module.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Client, Connection, Listener
from typing import Any

log = logging.getLogger("progvalve.server.channel")

CANCEL = "cancel"
"""The message that asks a job to stop."""


@dataclass(frozen=True)
class JobLink:
    """Where a job reports to (picklable): the hub's address, its key and the job's id."""

    address: tuple[str, int]
    authkey: bytes
    job_id: str


class LinkClient:
    """The job's end of a link; every method is a no-op when there is no connection."""

    def __init__(self, link: JobLink | None) -> None:
        self._conn: Connection | None = None
        self._cancelled = False
        if link is None:
            return
        try:
            self._conn = Client(link.address, authkey=link.authkey)
            self._conn.send(("hello", link.job_id))
        except Exception:  # unreachable hub: run without a link
            self._conn = None

    def send(self, payload: Any) -> None:
        """Send a progress payload (dropped when the hub is gone)."""
        if self._conn is None:
            return
        try:
            self._conn.send(("progress", payload))
        except (OSError, EOFError):
            self._conn = None

    def cancelled(self) -> bool:
        """True once the hub has asked this job to stop."""
        if self._cancelled or self._conn is None:
            return self._cancelled
        try:
            while self._conn.poll(0):
                if self._conn.recv() == CANCEL:
                    self._cancelled = True
        except (OSError, EOFError):
            self._conn = None
        return self._cancelled

    def close(self) -> None:
        if self._conn is not None:
            with contextlib.suppress(OSError):
                self._conn.close()
            self._conn = None


class LinkHub:
    """The API process's end: accepts the jobs' connections and hands on their messages.

    ``on_progress(job_id, payload)`` is called from the hub's reader threads (one per
    connected job; they only wait on sockets).
    """

    def __init__(self, on_progress: Callable[[str, Any], None]) -> None:
        self._on_progress = on_progress
        self._authkey = os.urandom(32)
        self._listener = Listener(("127.0.0.1", 0), authkey=self._authkey)
        addr = self._listener.address
        self.address: tuple[str, int] = (str(addr[0]), int(addr[1]))
        self._lock = threading.Lock()
        self._conns: dict[str, tuple[Connection, threading.Lock]] = {}
        self._cancelled: set[str] = set()
        self._closed = False
        self._thread = threading.Thread(target=self._accept, name="progvalve-links", daemon=True)
        self._thread.start()

    def link(self, job_id: str) -> JobLink:
        return JobLink(self.address, self._authkey, job_id)

    def cancel(self, job_id: str) -> None:
        """Ask a job to stop, now if it is connected, else as soon as it connects."""
        with self._lock:
            self._cancelled.add(job_id)
            entry = self._conns.get(job_id)
        if entry is not None:
            self._send_cancel(*entry)

    def forget(self, job_id: str) -> None:
        """The job has finished: drop its cancellation request."""
        with self._lock:
            self._cancelled.discard(job_id)

    def close(self) -> None:
        with self._lock:
            self._closed = True
            conns = list(self._conns.values())
        with contextlib.suppress(Exception):  # wake the accept loop up
            Client(self.address, authkey=self._authkey).close()
        self._thread.join(timeout=5.0)
        self._listener.close()
        for conn, _ in conns:
            with contextlib.suppress(OSError):
                conn.close()

    @staticmethod
    def _send_cancel(conn: Connection, lock: threading.Lock) -> None:
        with lock, contextlib.suppress(OSError, EOFError):
            conn.send(CANCEL)

    def _accept(self) -> None:
        while True:
            try:
                conn = self._listener.accept()
            except Exception:  # a client with a wrong key, or the listener closed
                with self._lock:
                    if self._closed:
                        return
                continue
            with self._lock:
                if self._closed:
                    conn.close()
                    return
            threading.Thread(
                target=self._read, args=(conn,), name="progvalve-link", daemon=True
            ).start()

    def _read(self, conn: Connection) -> None:
        job_id: str | None = None
        try:
            kind, job_id = conn.recv()
            if kind != "hello" or not isinstance(job_id, str):
                return
            lock = threading.Lock()
            with self._lock:
                self._conns[job_id] = (conn, lock)
                cancel = job_id in self._cancelled
            if cancel:
                self._send_cancel(conn, lock)
            while True:
                kind, payload = conn.recv()
                if kind == "progress":
                    try:
                        self._on_progress(job_id, payload)
                    except Exception:
                        log.exception("could not handle the progress of %s", job_id)
        except (EOFError, OSError, ValueError, TypeError):
            pass
        finally:
            if job_id is not None:
                with self._lock:
                    entry = self._conns.get(job_id)
                    if entry is not None and entry[0] is conn:
                        del self._conns[job_id]
            with contextlib.suppress(OSError):
                conn.close()
