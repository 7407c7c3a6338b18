"""Online identification of each valve's gain error and dead-band shift (the paper's future
work; docs/model/controller.md, §Per-valve estimates).

Each real valve passes Q_i = (1 + g_i)·f_m(ΔP_i, u_i − s_i) (docs/model/valves.md). Above its
cracking point the catalogue map is linear in the command between grid points, so

    Q_i = a_i f_m(ΔP_i, u_i) − b_i ∂f_m/∂u(ΔP_i, u_i),   a_i = 1 + g_i,  b_i = a_i s_i,

exactly, while u_i − s_i stays in the segment of u_i. The two chamber balances of eq. (2),

    V1/β_e ΔP1 + A1 Δx = ∫Q1 dt,   A2 Δx − V2/β_e ΔP2 = ∫Q2 dt,

with eq. (3) for Q1 and Q2, are then linear in the ten parameters (a_i, b_i). The controller
has everything on both sides: its measured angle and pressures, the nominal machine, the
catalogue map, and its own commands passed through the valves' play and lag as the datasheet
states them (the same kernels as the plant's, :func:`~progvalve.valves.valve_play` and
:func:`~progvalve.valves.valve_lag`), delayed as its sensors are. Both sides of each balance,
per sample, pass through the same two first-order filters, and recursive least squares
(:func:`rls_update`) fits the ten parameters.

A chamber's balance enters the fit only while each valve it involves is either closed (its
modeled opening below the cracking point by more than the shift bound and half the play) or
open in the map's linear range (above it by as much), and no chamber is at the cavitation
clamp; and only once that has held for as long as the filters remember. A valve that the run
never opens far is not excited: its parameters stay out of the fit until its opening has
spanned :data:`SPAN_PCT` of the linear range (its flow counting at its current estimate, the
catalogue's at first), and its learnt time stays 0.
Projection keeps each gain error within ±``uncertainty.valve_gain_error_bound`` and each shift
within ±``uncertainty.valve_shift_bound_pct``.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from progvalve.boom import kinematics_, valve_pressure_drops_
from progvalve.flowmap import MapBank, flow_and_slope
from progvalve.jit import kernel
from progvalve.records import index
from progvalve.valves import N_VALVES, valve_lag, valve_play

FloatArray = NDArray[np.float64]

N_PARAMS = 2 * N_VALVES
"""a_1 … a_5, then b_1 … b_5."""
N_SIGNALS = 2 + N_VALVES * 2
"""The filtered signals: the two chambers' measured flows, f_m and ∂f_m/∂u of each valve."""
S1 = (-1.0, 1.0, -1.0, 0.0, 0.0)
"""Sign of each valve flow in Q1 = Qv2 − Qv1 − Qv3 (eq. 3)."""
S2 = (0.0, 0.0, -1.0, -1.0, 1.0)
"""Sign of each valve flow in Q2 = −Qv3 − Qv4 + Qv5 (eq. 3)."""
FLOW_SCALE_M3_S = 1.0e-4
"""Flow by which both sides of the fit are divided (6 L/min), so that its parameters and
noise are of order one."""

VID_STATE = index(
    (
        "samples",
        "q_prev_rad",
        "p1_prev_pa",
        "p2_prev_pa",
        "settled1",
        "settled2",
        *(f"play_{i}" for i in range(N_VALVES)),
        *(f"eff_{i}" for i in range(N_VALVES)),
        *(f"h1_{i}" for i in range(N_SIGNALS)),
        *(f"h2_{i}" for i in range(N_SIGNALS)),
        *(f"theta_{i}" for i in range(N_PARAMS)),
        *(f"kp_{i}" for i in range(N_PARAMS)),
        *(f"learnt_{i}" for i in range(N_VALVES)),
        *(f"span_lo_{i}" for i in range(N_VALVES)),
        *(f"span_hi_{i}" for i in range(N_VALVES)),
    ),
    "ValveIdColumns",
)
"""Columns of the identification's memory: samples seen, the previous measurements, how long
each chamber's balance has been fit to use (samples), the modeled valves (played command and
opening), the two filter stages of every signal, the parameters (a_i, b_i), scratch for the
gain of the fit, the seconds of fit each valve has had while spanning, and the range of
openings each valve has had in the map's linear range while its balance was in the fit."""

SPAN_PCT = 10.0
"""A valve's parameters join the fit once its modeled opening has spanned this much of the
map's linear range while its balances were in the fit: over a narrower range its gain and
shift cannot be told apart (a flow near the cracking point is the product of the two), and
until then its flow counts at its current estimate (the catalogue's at first)."""


class ValveIdMemory(NamedTuple):
    """What the identification carries from one sample to the next."""

    v: FloatArray
    """:data:`VID_STATE`."""
    p: FloatArray
    """(10, 10): the covariance of the parameters (a_i, b_i), normalised."""
    openings: FloatArray
    """(delay + 2, 5): the modeled openings of the last samples' intervals (a ring)."""


def new_valve_id_memory(delay_samples: int, prior_std: tuple[float, float]) -> ValveIdMemory:
    """The identification at the start: the catalogue (a = 1, b = 0) with the prior spread
    (σ of a, σ of b in %) on the diagonal of the covariance."""
    v = np.zeros(len(VID_STATE))
    for i in range(N_VALVES):
        v[VID_STATE.theta_0 + i] = 1.0
        v[VID_STATE.span_lo_0 + i] = 100.0
        v[VID_STATE.span_hi_0 + i] = 0.0
    sa, sb = prior_std
    p = np.diag([sa * sa] * N_VALVES + [sb * sb] * N_VALVES).astype(np.float64)
    return ValveIdMemory(v=v, p=p, openings=np.zeros((delay_samples + 2, N_VALVES)))


@kernel
def valve_estimates(mem: ValveIdMemory, gain: FloatArray, shift: FloatArray) -> None:
    """The current estimates: ``gain[i]`` = 1 + ĝ_i = â_i and ``shift[i]`` = ŝ_i = b̂_i/â_i, %."""
    V = VID_STATE
    for i in range(N_VALVES):
        a = mem.v[V.theta_0 + i]
        gain[i] = a
        shift[i] = mem.v[V.theta_0 + N_VALVES + i] / a


@kernel
def model_valves(
    c: Any, mem: ValveIdMemory, k: int, u_pct: FloatArray
) -> None:  # fmt: skip
    """The controller's commands of sample ``k`` through the valves' play and lag as the
    datasheet states them (``c.vid_half_play_pct``, ``c.vid_lag_s``): the mean modeled opening
    over the sample's interval goes into the ring of openings."""
    V = VID_STATE
    v = mem.v
    row = k % mem.openings.shape[0]
    for i in range(N_VALVES):
        played = valve_play(u_pct[i], v[V.play_0 + i], c.vid_half_play_pct)
        v[V.play_0 + i] = played
        before = v[V.eff_0 + i]
        after = valve_lag(played, before, c.vid_lag_s, c.dt_s)
        v[V.eff_0 + i] = after
        mem.openings[row, i] = 0.5 * (before + after)


@kernel
def rls_update(
    theta: FloatArray, p: FloatArray, kp: FloatArray, phi: FloatArray, y: float, r: float
) -> None:
    """One measurement ``y`` = φᵀθ + noise of variance ``r`` into the least squares fit
    (θ, P): K = Pφ/(r + φᵀPφ), θ += K (y − φᵀθ), P −= K φᵀP. ``kp`` is scratch."""
    n = theta.shape[0]
    den = r
    err = y
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += p[i, j] * phi[j]
        kp[i] = acc
        den += phi[i] * acc
        err -= phi[i] * theta[i]
    for i in range(n):
        theta[i] += kp[i] / den * err
    for i in range(n):
        for j in range(n):
            p[i, j] -= kp[i] * kp[j] / den


@kernel
def project_valve_estimates(c: Any, theta: FloatArray) -> None:
    """Each â_i onto 1 ± the gain bound, each ŝ_i = b̂_i/â_i onto ± the shift bound."""
    for i in range(N_VALVES):
        a = min(max(theta[i], 1.0 - c.c_bound), 1.0 + c.c_bound)
        theta[i] = a
        lim = a * c.vid_shift_bound_pct
        theta[N_VALVES + i] = min(max(theta[N_VALVES + i], -lim), lim)


@kernel
def identify_valves(
    c: Any,
    b: Any,
    m: MapBank,
    mem: ValveIdMemory,
    k: int,
    q_rad: float,
    p1_pa: float,
    p2_pa: float,
    phi: FloatArray,
) -> None:
    """One sample of the identification (module docstring) from the measured angle and
    pressures of sample ``k``; ``phi`` is scratch of ten entries.

    The measurements of samples k − 1 and k span the plant's interval of sample k − 1 − d
    (d = the sensors' delay, ``c.vid_delay_samples``): its modeled openings come from the ring
    (:func:`model_valves`).
    """
    V = VID_STATE
    v = mem.v
    n = v[V.samples]
    v[V.samples] = n + 1.0
    q_prev, p1_prev, p2_prev = v[V.q_prev_rad], v[V.p1_prev_pa], v[V.p2_prev_pa]
    v[V.q_prev_rad] = q_rad
    v[V.p1_prev_pa] = p1_pa
    v[V.p2_prev_pa] = p2_pa
    lag_rows = c.vid_delay_samples + 1
    if n < lag_rows + 1.0:
        return
    # the measured side: the chambers' mean flows over the interval, eq. (2)
    x0, _, _, v1a, v2a = kinematics_(b, q_prev)
    x1, _, _, v1b, v2b = kinematics_(b, q_rad)
    dt = c.dt_s
    beta = b.beta_e_pa
    q1 = (0.5 * (v1a + v1b) / beta * (p1_pa - p1_prev) + b.a1_m2 * (x1 - x0)) / dt
    q2 = (b.a2_m2 * (x1 - x0) - 0.5 * (v2a + v2b) / beta * (p2_pa - p2_prev)) / dt
    p1m, p2m = 0.5 * (p1_pa + p1_prev), 0.5 * (p2_pa + p2_prev)
    dps = valve_pressure_drops_(b, p1m, p2m)
    row = (k - lag_rows) % mem.openings.shape[0]
    # the model's side: f_m and ∂f_m/∂u of each valve at its modeled opening; which chamber
    # balances are usable this sample
    a = c.vid_alpha
    usable1 = p1m > c.vid_p_min_pa and p2m > c.vid_p_min_pa
    usable2 = usable1
    sig0 = V.h1_0
    sig1 = V.h2_0
    for i in range(N_VALVES):
        u = mem.openings[row, i]
        crack = c.vid_crack_pct[i]
        ambiguous = crack - c.vid_margin_pct < u < crack + c.vid_margin_pct
        if ambiguous and S1[i] != 0.0:
            usable1 = False
        if ambiguous and S2[i] != 0.0:
            usable2 = False
        f, d = flow_and_slope(m, i, dps[i], u) if u > 0.0 else (0.0, 0.0)
        # two first-order filters on each signal (the same on both sides of the balances)
        for j, s in ((2 + i, f), (2 + N_VALVES + i, d)):
            v[sig0 + j] += a * (s - v[sig0 + j])
            v[sig1 + j] += a * (v[sig0 + j] - v[sig1 + j])
    for j, s in ((0, q1), (1, q2)):
        v[sig0 + j] += a * (s - v[sig0 + j])
        v[sig1 + j] += a * (v[sig0 + j] - v[sig1 + j])
    v[V.settled1] = v[V.settled1] + 1.0 if usable1 else 0.0
    v[V.settled2] = v[V.settled2] + 1.0 if usable2 else 0.0
    theta = v[V.theta_0 : V.theta_0 + N_PARAMS]
    kp = v[V.kp_0 : V.kp_0 + N_PARAMS]
    scale = 1.0 / FLOW_SCALE_M3_S
    for chamber in range(2):
        if v[V.settled1 + chamber] < c.vid_settle_samples:
            continue
        signs = S1 if chamber == 0 else S2
        excited = False
        y = v[sig1 + chamber] * scale
        for i in range(N_VALVES):
            f = v[sig1 + 2 + i] * scale
            d = v[sig1 + 2 + N_VALVES + i] * scale
            phi[i] = signs[i] * f
            phi[N_VALVES + i] = -signs[i] * d
            u = mem.openings[row, i]
            if signs[i] != 0.0 and u > c.vid_crack_pct[i] + c.vid_margin_pct:
                v[V.span_lo_0 + i] = min(v[V.span_lo_0 + i], u)
                v[V.span_hi_0 + i] = max(v[V.span_hi_0 + i], u)
            if v[V.span_hi_0 + i] - v[V.span_lo_0 + i] < SPAN_PCT:
                # not yet spanned: its flow at its current estimate, out of the fit
                y -= theta[i] * phi[i] + theta[N_VALVES + i] * phi[N_VALVES + i]
                phi[i] = 0.0
                phi[N_VALVES + i] = 0.0
            elif signs[i] != 0.0 and u > c.vid_crack_pct[i]:
                excited = True
        if not excited:
            continue
        rls_update(theta, mem.p, kp, phi, y, c.vid_noise)
        project_valve_estimates(c, theta)
        for i in range(N_VALVES):
            spanned = v[V.span_hi_0 + i] - v[V.span_lo_0 + i] >= SPAN_PCT
            if (
                spanned
                and signs[i] != 0.0
                and mem.openings[row, i] > c.vid_crack_pct[i] + c.vid_margin_pct
            ):
                v[V.learnt_0 + i] += 0.5 * dt
    if not math.isfinite(theta[0]):
        for i in range(N_PARAMS):
            theta[i] = 1.0 if i < N_VALVES else 0.0
