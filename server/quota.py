"""The store's quota: a write that would take the store past ``PROGVALVE_MAX_STORE_BYTES`` is
refused before it is made (docs/service/operations.md, §Store quota).

What counts is the live data of the SQLite file (its pages less the free ones, so a deleted
run frees its room at once) plus what the queued and running runs may still write: each run's
series is reserved when the run is accepted, at most 8 bytes per logged value (its values as
float64, which the compressed archive never exceeds by more than a few bytes per block) and a
little for its metrics, and the reservation ends with the run. So

* a run or batch whose reservation does not fit gets 507 before 202, and one larger than the
  whole quota 413;
* an upload (flow map, measured log) that does not fit gets 507 (413 if larger than the
  quota), with nothing stored;
* a run's result is stored only if it fits: otherwise the run ends ``failed`` ("could not
  store the result: ...") as on a full disk.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Iterable, Mapping
from typing import Any, Protocol

from progvalve_server.exceptions import PayloadTooLargeError, StorageError

log = logging.getLogger("progvalve.server")

SERIES_BYTES_PER_VALUE = 8
"""Most stored bytes per logged value: float64, compressed (neither zstd nor deflate grows a
block by more than a few bytes, which :data:`RUN_OVERHEAD_BYTES` covers)."""
RUN_OVERHEAD_BYTES = 64 * 1024
"""Reserved per run beyond its values: the archive's headers, metrics, final values."""


def run_reservation(logged_values: int) -> int:
    """Bytes reserved for the result of a run that logs ``logged_values`` values."""
    return logged_values * SERIES_BYTES_PER_VALUE + RUN_OVERHEAD_BYTES


class ActiveRuns(Protocol):
    """What the quota needs of the store."""

    def active_run_ids(self) -> set[str]: ...
    def run_config(self, run_id: str) -> dict[str, Any] | None: ...


class StoreQuota:
    """The quota of one store and the reservations of its queued and running runs.

    Parameters
    ----------
    max_bytes:
        The quota, bytes.
    reservation_of:
        Bytes to reserve for a stored run config (a run queued before a restart).
    """

    def __init__(self, max_bytes: int, reservation_of: Callable[[dict[str, Any]], int]) -> None:
        self.max_bytes = max_bytes
        self._reservation_of = reservation_of
        self._reserved: dict[str, int] = {}
        self._lock = threading.Lock()

    def pending(self, store: ActiveRuns) -> int:
        """Bytes reserved for the queued and running runs (finished ones are dropped)."""
        active = store.active_run_ids()
        with self._lock:
            for rid in [r for r in self._reserved if r not in active]:
                del self._reserved[rid]
            missing = [r for r in active if r not in self._reserved]
        for rid in missing:  # runs accepted by an earlier process
            config = store.run_config(rid)
            try:
                size = self._reservation_of(config) if config is not None else 0
            except Exception:  # an unreadable config reserves nothing; its run fails anyway
                log.warning("cannot size the stored config of run %s", rid, exc_info=True)
                size = 0
            with self._lock:
                self._reserved.setdefault(rid, size)
        with self._lock:
            return sum(self._reserved[r] for r in active if r in self._reserved)

    def check(self, what: str, nbytes: int, used: int, pending: int = 0) -> None:
        """Refuse ``what`` of ``nbytes`` bytes on a store holding ``used`` bytes with
        ``pending`` reserved: :class:`PayloadTooLargeError` (413) when it alone is over the
        quota, :class:`StorageError` (507) when it does not fit beside what is stored."""
        quota = self.max_bytes
        if nbytes > quota:
            raise PayloadTooLargeError(
                f"{what} needs about {nbytes:,} bytes, more than the whole store quota of "
                f"{quota:,} bytes (PROGVALVE_MAX_STORE_BYTES); nothing was stored"
            )
        if used + pending + nbytes > quota:
            held = f"the store holds {used:,} bytes"
            if pending:
                held += f" and {pending:,} more are reserved for queued and running runs"
            raise StorageError(
                f"{what} needs about {nbytes:,} bytes, but {held}, of a quota of {quota:,} "
                "bytes (PROGVALVE_MAX_STORE_BYTES); nothing was stored: delete runs, logs or "
                "maps you no longer need, or raise the quota",
                full=True,
            )

    def admit(
        self, store: ActiveRuns, used: int, runs: Mapping[str, int], what: str
    ) -> Callable[[], None]:
        """Reserve ``runs`` (id → bytes) if they fit (else :meth:`check`'s errors); returns
        the function that gives the reservations back (the runs were not stored after all)."""
        total = sum(runs.values())
        self.check(what, total, used, self.pending(store))
        with self._lock:
            self._reserved.update(runs)

        def undo() -> None:
            self.release(runs)

        return undo

    def release(self, run_ids: Iterable[str]) -> None:
        with self._lock:
            for rid in run_ids:
                self._reserved.pop(rid, None)
