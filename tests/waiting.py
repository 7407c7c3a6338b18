"""Waiting for acknowledged state: one polling helper for every test.

A test never waits for time. It waits for something the system acknowledges (an API answer,
a log line, a message on a socket, a DOM state) with :func:`eventually`, which polls a probe
until its value is what the test expects and fails, at a generous bound, with what it waited
for and the last value it saw. The bound guards against a hang; it is not a speed check
(those are measured in ``benchmarks/``).

An assertion that something did *not* happen waits first for a positive event that proves
the system had the chance to act (a later request acknowledged, a frame drawn after it),
then asserts the absence.
"""

from __future__ import annotations

import reprlib
import time
from collections.abc import Callable, Collection
from typing import Any, Protocol, TypeVar

T = TypeVar("T")


class Answer(Protocol):
    """An HTTP response (``httpx`` or the test client's)."""

    def json(self) -> Any: ...


class HttpClient(Protocol):
    """What the waits need of a client: a served app's ``httpx.Client`` or a ``TestClient``."""

    def get(self, url: str) -> Answer: ...


POLL_S = 0.05
"""Pause between two probes: short against the waits, long against a probe's own cost."""
FINISHED = ("done", "failed", "cancelled")
"""Statuses a run, batch, calibration or tuning no longer leaves."""

_SHOW = reprlib.Repr()
_SHOW.maxstring = _SHOW.maxother = 600
_SHOW.maxdict = _SHOW.maxlist = 30
_SHOW.maxlevel = 4


class WaitTimeoutError(AssertionError):
    """What a test waited for did not happen within its bound."""


def eventually(
    probe: Callable[[], T],
    timeout_s: float,
    *,
    what: str,
    until: Callable[[T], object] | None = None,
    ignoring: tuple[type[BaseException], ...] = (),
    interval_s: float = POLL_S,
) -> T:
    """Call ``probe`` until its value is truthy (or satisfies ``until``); return that value.

    Parameters
    ----------
    probe
        Reads the state awaited (an API answer, a file, a page); called at least once. An
        assertion inside it fails the wait at once (a run that failed, a process that died).
    timeout_s
        Bound of the wait (s), generous: a hang guard on a busy 2-core machine.
    what
        What is awaited, for the failure message ("run-1 to finish").
    until
        The condition on the probe's value; by default the value's own truth.
    ignoring
        Exceptions of the probe that mean "not yet" (a server still starting refuses the
        connection); the last one is reported if the wait fails.
    interval_s
        Pause between probes (s).

    Raises
    ------
    WaitTimeoutError
        At ``timeout_s`` without the condition met: names ``what`` and the last value seen.
    """
    check: Callable[[T], object] = bool if until is None else until
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            value = probe()
        except ignoring as exc:
            seen: str = f"{type(exc).__name__}: {exc}"
        else:
            if check(value):
                return value
            seen = _SHOW.repr(value)
        if time.monotonic() >= deadline:
            raise WaitTimeoutError(f"waited {timeout_s:g} s for {what}; last seen: {seen}")
        time.sleep(interval_s)


def get_json(client: HttpClient, url: str) -> dict[str, Any]:
    """``GET url``: the JSON object answered."""
    answer: dict[str, Any] = client.get(url).json()
    return answer


def wait_status(
    client: HttpClient,
    url: str,
    timeout_s: float = 60.0,
    *,
    statuses: Collection[str] = FINISHED,
) -> dict[str, Any]:
    """GET ``url`` (a run, batch, calibration or tuning) until its ``status`` is one of
    ``statuses``; the last answer."""
    return eventually(
        lambda: get_json(client, url),
        timeout_s,
        until=lambda job: job.get("status") in statuses,
        what=f"{url} to be {' or '.join(statuses)}",
    )
