"""Compiled sampling loop: 1 kHz controller, zero-order hold, RK4 plant, log (SPEC §6).

:func:`run_chunk` is ``_Run.run`` of :mod:`progvalve.sim` for the samples
``k_begin ≤ k < k_end``: the controller sees the (noisy) measurement, its five commands go
through the valves' play and lag and are held for ``plant_substeps`` classic RK4 steps, each
followed by the hard end stops and the cavitation clamp; the supply flow is integrated by the
trapezoidal rule per substep. Everything a later chunk needs stays in ``state``, so a run can be
split into chunks (for progress and cancel hooks) with results identical to one call.

One saving keeps the arithmetic identical: the valve flows of the first RK4 stage are the
logged flows of the sample (same state, same held command), so they are computed once. The
hold interval itself is :func:`progvalve.fast._plant.hold_interval`.

This is the one compiled function that takes arrays: it holds them for the whole call and
passes raw pointers to everything else (:func:`progvalve.fast._jit.as_ptr`).
"""

from __future__ import annotations

import math

from progvalve.fast._control import arc_step, pid_step, reference
from progvalve.fast._jit import as_ptr, kernel
from progvalve.fast._plant import apply_command, derivative, hold_interval, hold_valves
from progvalve.fast.layout import (
    CTRL_PID,
    L_E,
    L_MODE,
    L_P1,
    L_P2,
    L_PL,
    L_PUMP,
    L_Q,
    L_Q1,
    L_Q2,
    L_QD,
    L_QDOT,
    L_T,
    L_THETA,
    L_THETAQ,
    L_U,
    L_Z1,
    L_Z2,
    L_Z3,
    O_MODE,
    O_THETA,
    O_THETAQ,
    O_U,
    O_Z1,
    O_Z2,
    O_Z3,
    P_A1,
    P_A2,
    P_CONTROLLER,
    P_DT,
    P_LOG_EVERY,
    P_N,
    P_NOISE_P,
    P_NOISE_Q,
    P_TEN_PS,
    RUN_DIVERGED,
    RUN_DONE,
    RUN_NONFINITE,
    RUN_PAUSED,
    S_ENERGY,
    S_I_LOG,
    S_PUMP_VOLUME,
    S_X,
    FloatArray,
)


@kernel
def run_chunk(
    par: FloatArray,
    maps: FloatArray,
    traj_coef: FloatArray,
    noise: FloatArray,
    state: FloatArray,
    log: FloatArray,
    k_begin: int,
    k_end: int,
) -> tuple[int, int]:
    """Advance the run over samples ``k_begin … k_end − 1``; returns (status, sample).

    ``status`` is RUN_PAUSED (sample = ``k_end``, continue from there), RUN_DONE (the last
    sample n was logged), RUN_NONFINITE or RUN_DIVERGED (the state after sample ``sample``'s
    hold interval is not finite, or a pressure exceeds 10× supply). The arrays are those of
    :class:`progvalve.fast.pack.PackedRun`, C-contiguous float64; ``log`` has shape
    (N_SERIES, n // log_every + 1); ``state`` and the scratch part of ``maps`` are updated in
    place.
    """
    p, m, s, tr = as_ptr(par), as_ptr(maps), as_ptr(state), as_ptr(traj_coef)
    n = int(p[P_N])
    log_every = int(p[P_LOG_EVERY])
    dt = p[P_DT]
    ten_ps = p[P_TEN_PS]
    a1, a2 = p[P_A1], p[P_A2]
    nq, npr = p[P_NOISE_Q], p[P_NOISE_P]
    has_noise = noise.shape[0] > 0
    is_pid = int(p[P_CONTROLLER]) == CTRL_PID
    x0, x1, x2, x3 = s[S_X], s[S_X + 1], s[S_X + 2], s[S_X + 3]
    pump_volume = s[S_PUMP_VOLUME]
    energy = s[S_ENERGY]
    i_log = int(s[S_I_LOG])
    status = RUN_PAUSED
    k_stop = k_end
    for k in range(k_begin, k_end):
        t = k * dt
        qd, qd_dot, qd_ddot, qd_dddot = reference(p, tr, t)
        qm, qdm, p1m, p2m = x0, x1, x2, x3
        if has_noise:
            qm += nq * noise[k, 0]
            p1m += npr * noise[k, 1]
            p2m += npr * noise[k, 2]
        if is_pid:
            pid_step(p, m, s, qm, qdm, qd, qd_dot)
        else:
            arc_step(p, m, s, t, qm, qdm, p1m, p2m, qd, qd_dot, qd_ddot, qd_dddot)
        apply_command(p, s)
        hold_valves(p, m, s)
        if k == n:
            # the last sample is logged, not integrated
            _, _, _, _, qv2, qv4, q1, q2 = derivative(p, m, t, x0, x1, x2, x3)
            supply = qv2 + qv4
            y0, y1, y2, y3 = x0, x1, x2, x3
        else:
            y0, y1, y2, y3, pump_volume, energy, q1, q2, supply = hold_interval(
                p, m, t, x0, x1, x2, x3, pump_volume, energy
            )
        if k % log_every == 0:
            log[L_T, i_log] = t
            log[L_Q, i_log] = x0
            log[L_QD, i_log] = qd
            log[L_E, i_log] = x0 - qd
            log[L_QDOT, i_log] = x1
            log[L_P1, i_log] = x2
            log[L_P2, i_log] = x3
            log[L_PL, i_log] = x2 * a1 - x3 * a2
            for c in range(5):
                log[L_U + c, i_log] = s[O_U + c]
            log[L_Q1, i_log] = q1
            log[L_Q2, i_log] = q2
            log[L_MODE, i_log] = s[O_MODE]
            for c in range(4):
                log[L_THETA + c, i_log] = s[O_THETA + c]
            log[L_THETAQ, i_log] = s[O_THETAQ]
            log[L_PUMP, i_log] = supply
            log[L_Z1, i_log] = s[O_Z1]
            log[L_Z2, i_log] = s[O_Z2]
            log[L_Z3, i_log] = s[O_Z3]
            i_log += 1
        if k == n:
            status = RUN_DONE
            k_stop = k
            break
        x0, x1, x2, x3 = y0, y1, y2, y3
        if not (
            math.isfinite(x0) and math.isfinite(x1) and math.isfinite(x2) and math.isfinite(x3)
        ):
            status = RUN_NONFINITE
            k_stop = k
            break
        if x2 > ten_ps or x3 > ten_ps:
            status = RUN_DIVERGED
            k_stop = k
            break
    s[S_X] = x0
    s[S_X + 1] = x1
    s[S_X + 2] = x2
    s[S_X + 3] = x3
    s[S_PUMP_VOLUME] = pump_volume
    s[S_ENERGY] = energy
    s[S_I_LOG] = i_log
    return status, k_stop
