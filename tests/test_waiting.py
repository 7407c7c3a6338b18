"""The tests' one polling helper: what it returns, and what it says when it gives up."""

from __future__ import annotations

import itertools

import pytest

from tests.waiting import WaitTimeoutError, eventually


def test_eventually_returns_the_first_truthy_value() -> None:
    counter = itertools.count()
    assert eventually(lambda: next(counter) >= 3 and "ready", 10, what="3", interval_s=0) == (
        "ready"
    )
    assert next(counter) == 4  # probed 0, 1, 2, 3, then no more


def test_eventually_with_until_returns_the_value_that_met_it() -> None:
    states = ({"status": s} for s in ("queued", "running", "done", "never read"))
    done = eventually(
        lambda: next(states), 10, until=lambda s: s["status"] == "done", what="d", interval_s=0
    )
    assert done == {"status": "done"}
    assert next(states) == {"status": "never read"}


def test_a_wait_that_fails_names_what_it_awaited_and_the_last_value() -> None:
    counter = itertools.count()
    with pytest.raises(WaitTimeoutError, match=r"waited 0\.05 s for run-1 to finish; last seen: "):
        eventually(
            lambda: {"status": "running", "probe": next(counter)},
            0.05,
            until=lambda s: s["status"] == "done",
            what="run-1 to finish",
            interval_s=0.01,
        )
    last = next(counter) - 1
    with pytest.raises(WaitTimeoutError) as exc:
        eventually(lambda: None, 0, what="x")
    assert str(exc.value).endswith("last seen: None")
    assert last >= 1  # probed more than once within the bound
    assert issubclass(WaitTimeoutError, AssertionError)  # pytest shows it as a failure


def test_the_last_value_shown_is_bounded() -> None:
    with pytest.raises(WaitTimeoutError) as exc:
        eventually(
            lambda: {"rows": list(range(10_000)), "log": "x" * 100_000},
            0,
            until=lambda _: False,
            what="x",
        )
    assert len(str(exc.value)) < 2_000


def test_ignored_exceptions_mean_not_yet_and_others_fail_at_once() -> None:
    attempts = itertools.count()

    def starting() -> str:
        if next(attempts) < 2:
            raise ConnectionRefusedError("still starting")
        return "up"

    assert eventually(starting, 10, what="up", ignoring=(OSError,), interval_s=0) == "up"

    def refused() -> str:
        raise ConnectionRefusedError("refused")

    with pytest.raises(WaitTimeoutError, match="ConnectionRefusedError: refused"):
        eventually(refused, 0, what="a server", ignoring=(OSError,))
    probes = itertools.count()

    def dead() -> bool:
        next(probes)
        raise AssertionError("the process ended")

    with pytest.raises(AssertionError, match="the process ended"):
        eventually(dead, 10, what="a process", ignoring=(OSError,))
    assert next(probes) == 1  # not probed again after the assertion
