"""Driver of the compiled core: pack, run in chunks, build the :class:`SimResult`.

:func:`simulate_fast` is what ``progvalve.simulate(..., engine="fast")`` calls. It packs the run
(:mod:`.pack`), runs the kernel (:func:`progvalve.fast._loop.run_chunk`) and returns the same
result object as the reference loop, metrics computed by the same function.

Hooks. Without ``progress`` and ``cancel`` the whole run is one kernel call. With them the run
is cut after every sample k that is a multiple of ``round(progress_every_s / dt)``: exactly
where the reference loop checks ``cancel()``, so a cancelled run stops at the same sample with
the same message; ``progress`` is called at the same samples as by the reference loop, with the
same values. The state is carried from chunk to chunk, so the result does not depend on the
chunking.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from progvalve.arc import ThetaBounds
from progvalve.boom import BoomParams
from progvalve.config import RunConfig
from progvalve.errors import EngineUnavailableError
from progvalve.fast import layout as lay
from progvalve.fast.pack import PackedRun, pack_run
from progvalve.flowmap import FlowMap
from progvalve.metrics import compute_metrics
from progvalve.sim import SERIES_NAMES, CancelFn, ProgressFn, SimResult, Status, true_theta

__all__ = ["available", "kernel_function", "run_packed", "simulate_fast", "warm_up"]

_INSTALL_HINT = "the fast engine needs numba: pip install 'progvalve[fast]' (or numba>=0.60)"


def available() -> bool:
    """True when numba can be imported (the fast engine can run)."""
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


@functools.cache
def kernel_function() -> Callable[..., tuple[int, int]]:
    """The compiled ``run_chunk`` (loads numba and the on-disk cache on first use).

    Raises
    ------
    EngineUnavailableError
        If numba is not installed.
    """
    try:
        import numba  # noqa: F401
    except ImportError as exc:
        raise EngineUnavailableError(_INSTALL_HINT) from exc
    from progvalve.fast._loop import run_chunk

    return run_chunk


def warm_up() -> float:
    """Compile the kernel, or load it from the cache, by running 10 ms; returns wall s."""
    from progvalve.flowmap import load_default_flowmap

    t0 = time.perf_counter()
    simulate_fast(RunConfig(duration_s=0.01), BoomParams(), (load_default_flowmap(),) * 5)
    return time.perf_counter() - t0


def run_packed(
    pk: PackedRun, k_begin: int, k_end: int, state: np.ndarray, log: np.ndarray
) -> tuple[int, int]:
    """One kernel call over samples ``k_begin … k_end − 1`` (see ``run_chunk``)."""
    run_chunk = kernel_function()
    return run_chunk(pk.par, pk.maps, pk.traj_coef, pk.noise, state, log, k_begin, k_end)


def simulate_fast(
    cfg: RunConfig,
    boom: BoomParams,
    maps: tuple[FlowMap, ...],
    progress: ProgressFn | None = None,
    cancel: CancelFn | None = None,
    progress_every_s: float = 0.5,
) -> SimResult:
    """One run on the compiled core; the arguments of :func:`progvalve.simulate`.

    ``cfg`` must be validated against ``boom``; ``maps`` holds the five catalogue maps.
    """
    kernel_function()  # fail early, before any work, if numba is missing
    wall0 = time.perf_counter()
    pk = pack_run(cfg, boom, maps)
    n = pk.n_samples
    dt = cfg.dt_control_s
    every = max(1, round(progress_every_s / dt))
    state = pk.state0.copy()
    log = np.empty((lay.N_SERIES, pk.n_log))
    status: Status = "done"
    error: str | None = None
    hooks = progress is not None or cancel is not None
    k = 0
    while True:
        # with hooks, stop after the next sample that is a multiple of `every`
        k_end = min(-(-k // every) * every + 1, n + 1) if hooks else n + 1
        code, k_stop = run_packed(pk, k, k_end, state, log)
        k_last = k_end - 1 if code == lay.RUN_PAUSED else k_stop
        i_log = int(state[lay.S_I_LOG])
        if (
            progress is not None
            and k_last % cfg.log_every == 0
            and (k_last // cfg.log_every) % every == 0
        ):
            row = {name: float(log[c, i_log - 1]) for c, name in enumerate(SERIES_NAMES)}
            progress(k_last / n, row)
        if code == lay.RUN_DONE:
            break
        if code == lay.RUN_NONFINITE:
            status, error = "failed", f"state became non-finite at t = {k_last * dt + dt:.4f} s"
            break
        if code == lay.RUN_DIVERGED:
            status = "failed"
            error = f"chamber pressure diverged beyond 10× supply at t = {k_last * dt + dt:.4f} s"
            break
        if cancel is not None and cancel():
            status, error = "cancelled", f"cancelled at t = {k_last * dt:.4f} s"
            break
        k = k_end
    i_log = int(state[lay.S_I_LOG])
    series = {name: log[c, :i_log] for c, name in enumerate(SERIES_NAMES)}
    metrics: dict[str, Any] = compute_metrics(
        series, energy_j=float(state[lay.S_ENERGY]), pump_volume_m3=float(state[lay.S_PUMP_VOLUME])
    )
    metrics["theta_true"] = true_theta(boom, cfg)
    bounds = ThetaBounds.from_config(boom, cfg)
    metrics["theta_bounds"] = {
        "lo": list(bounds.lo),
        "hi": list(bounds.hi),
        "q": [bounds.q_lo, bounds.q_hi],
    }
    return SimResult(
        config=cfg,
        status=status,
        metrics=metrics,
        series=series,
        error=error,
        wall_s=time.perf_counter() - wall0,
        info={"engine": "fast"},
    )
