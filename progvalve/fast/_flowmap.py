"""Compiled flow map f_m(ΔP, u), its inverse and the full-open pressure drop (SPEC §3).

Ports of :meth:`FlowMap.flow_scalar`, :meth:`FlowMap.command_for_flow_scalar` and
:func:`progvalve.modes.full_open_dp_pa` on the ``maps`` array of :mod:`progvalve.fast.pack`:
``m`` points at it, ``r`` is where the valve's block starts (header ``M_*`` of
:mod:`.layout`). They perform the same floating-point operations in the same order as the
Python versions.

The plant evaluates each open valve 17 times per controller sample at a command that the
zero-order hold keeps constant, so the command part of the interpolation is split off:
:func:`hold_command` stores, once per sample, the conductance K of every ΔP curve at the
valve's command, and :func:`flow_from_curves` finishes f_m = K(|ΔP|)·g(ΔP) from them.
"""

from __future__ import annotations

import math

from progvalve.fast._jit import Ptr, inlined_kernel, kernel
from progvalve.fast.layout import (
    M_GAIN,
    M_HINT,
    M_MONOTONE,
    M_N_DP,
    M_N_U,
    M_OFF_C,
    M_OFF_DC,
    M_OFF_DDP,
    M_OFF_DK,
    M_OFF_DP,
    M_OFF_K,
    M_OFF_KC,
    M_OFF_KFULL,
    M_OPEN,
    M_REG_C1,
    M_REG_D,
)


@kernel
def bisect_right(a: Ptr, off: int, n: int, x: float) -> int:
    """Insertion index of ``x`` after equal entries of the ascending ``a[off:off + n]``."""
    lo = 0
    hi = n
    while lo < hi:
        mid = (lo + hi) // 2
        if x < a[off + mid]:
            hi = mid
        else:
            lo = mid + 1
    return lo


@kernel
def sqrt_reg(d: float, c1: float, a: float) -> float:
    """g(|ΔP|): √a above the laminar half-width d, the odd cubic below it (SPEC §3)."""
    if a >= d:
        return math.sqrt(a)
    r = a / d
    return a * c1 * (5.0 - r * r)


@kernel
def command_weight(m: Ptr, r: int, u_pct: float) -> tuple[int, float]:
    """Command segment j and weight w of f_m's linear interpolation in u (as flow_scalar)."""
    n_u = int(m[r + M_N_U])
    oc = int(m[r + M_OFF_C])
    if u_pct <= m[oc]:
        return 0, 0.0
    if u_pct < m[oc + n_u - 1]:
        j = bisect_right(m, oc, n_u, u_pct) - 1
        return j, (u_pct - m[oc + j]) / m[int(m[r + M_OFF_DC]) + j]
    # at or above the last command, or NaN
    return n_u - 2, 1.0 if u_pct >= m[oc + n_u - 1] else math.nan


@kernel
def curve_k(m: Ptr, r: int, i: int, j: int, w: float) -> float:
    """Conductance of curve i at command weight (j, w), capped at the next grid node."""
    at = i * int(m[r + M_N_U]) + j
    ok = int(m[r + M_OFF_K]) + at
    kk = m[ok] + w * m[int(m[r + M_OFF_DK]) + at]
    if kk > m[ok + 1]:
        kk = m[ok + 1]
    return kk


@kernel
def hold_command(m: Ptr, r: int, u_eff: float, shift_pct: float) -> None:
    """Store the valve's open flag and curve conductances at the held command u_eff − shift."""
    if u_eff <= 0.0:
        m[r + M_OPEN] = 0.0
        return
    m[r + M_OPEN] = 1.0
    j, w = command_weight(m, r, u_eff - shift_pct)
    okc = int(m[r + M_OFF_KC])
    for i in range(int(m[r + M_N_DP])):
        m[okc + i] = curve_k(m, r, i, j, w)


@kernel
def flow_from_curves(m: Ptr, r: int, okc: int, dp_pa: float) -> float:
    """f_m(ΔP, u) from curve conductances at ``m[okc:]`` (flow_scalar's ΔP part)."""
    n_dp = int(m[r + M_N_DP])
    odp = int(m[r + M_OFF_DP])
    a = -dp_pa if dp_pa < 0.0 else dp_pa
    if a <= m[odp]:
        kk = m[okc]
    elif a < m[odp + n_dp - 1]:
        i = bisect_right(m, odp, n_dp, a) - 1
        w = (a - m[odp + i]) / m[int(m[r + M_OFF_DDP]) + i]
        kk = (1.0 - w) * m[okc + i] + w * m[okc + i + 1]
    else:  # at or beyond the last curve, or NaN
        kk = m[okc + n_dp - 1]
    q = kk * sqrt_reg(m[r + M_REG_D], m[r + M_REG_C1], a)
    return -q if dp_pa < 0.0 else q


@inlined_kernel
def true_flow(m: Ptr, r: int, dp_pa: float) -> float:
    """True flow (1 + gain_error)·f_m(ΔP, u_eff − shift) at the held command.

    As :func:`flow_from_curves` on the held conductances, but the ΔP segment is first looked
    for where the previous call found it (``M_HINT``): within a sample the pressure drops
    barely move, and the segment containing ΔP is unique, so the result is the same.
    """
    if m[r + M_OPEN] == 0.0:
        return 0.0
    n_dp = int(m[r + M_N_DP])
    odp = int(m[r + M_OFF_DP])
    okc = int(m[r + M_OFF_KC])
    a = -dp_pa if dp_pa < 0.0 else dp_pa
    if a <= m[odp]:
        kk = m[okc]
    elif a < m[odp + n_dp - 1]:
        i = int(m[r + M_HINT])
        if not (m[odp + i] <= a < m[odp + i + 1]):
            i = bisect_right(m, odp, n_dp, a) - 1
            m[r + M_HINT] = i
        w = (a - m[odp + i]) / m[int(m[r + M_OFF_DDP]) + i]
        kk = (1.0 - w) * m[okc + i] + w * m[okc + i + 1]
    else:  # at or beyond the last curve, or NaN
        kk = m[okc + n_dp - 1]
    q = kk * sqrt_reg(m[r + M_REG_D], m[r + M_REG_C1], a)
    return m[r + M_GAIN] * (-q if dp_pa < 0.0 else q)


@kernel
def flow(m: Ptr, r: int, dp_pa: float, u_pct: float) -> float:
    """f_m(ΔP, u) of the valve at ``r``, m³/s: :meth:`FlowMap.flow_scalar`."""
    n_dp = int(m[r + M_N_DP])
    odp = int(m[r + M_OFF_DP])
    j, w = command_weight(m, r, u_pct)
    a = -dp_pa if dp_pa < 0.0 else dp_pa
    if a <= m[odp]:
        kk = curve_k(m, r, 0, j, w)
    elif a < m[odp + n_dp - 1]:
        i = bisect_right(m, odp, n_dp, a) - 1
        wv = (a - m[odp + i]) / m[int(m[r + M_OFF_DDP]) + i]
        ka = curve_k(m, r, i, j, w)
        kb = curve_k(m, r, i + 1, j, w)
        kk = (1.0 - wv) * ka + wv * kb
    else:
        kk = curve_k(m, r, n_dp - 1, j, w)
    q = kk * sqrt_reg(m[r + M_REG_D], m[r + M_REG_C1], a)
    return -q if dp_pa < 0.0 else q


@kernel
def flow_full_open(m: Ptr, r: int, dp_pa: float) -> float:
    """f_m(ΔP, 100 %) of the valve at ``r``: equal to ``flow(m, r, dp_pa, 100.0)``."""
    return flow_from_curves(m, r, int(m[r + M_OFF_KFULL]), dp_pa)


@kernel
def _k_node(m: Ptr, ok: int, n_u: int, i: int, w: float, j: int) -> float:
    """(1 − w)·K[i, j] + w·K[i + 1, j]: the blended curve of command_for_flow_scalar."""
    return (1.0 - w) * m[ok + i * n_u + j] + w * m[ok + (i + 1) * n_u + j]


@kernel
def command_for_flow(m: Ptr, r: int, q_m3_s: float, dp_pa: float) -> float:
    """Inverse map u = f_m⁻¹(Q, ΔP), %: :meth:`FlowMap.command_for_flow_scalar`."""
    n_u = int(m[r + M_N_U])
    n_dp = int(m[r + M_N_DP])
    odp = int(m[r + M_OFF_DP])
    ok = int(m[r + M_OFF_K])
    if q_m3_s > 0.0 and dp_pa > 0.0:
        qa = q_m3_s
        a = dp_pa
    elif q_m3_s < 0.0 and dp_pa < 0.0:
        qa = -q_m3_s
        a = -dp_pa
    elif q_m3_s == q_m3_s and dp_pa == dp_pa:
        return 0.0
    else:
        return math.nan
    g = sqrt_reg(m[r + M_REG_D], m[r + M_REG_C1], a)
    if not g > 0.0:
        return 0.0
    kt = qa / g
    if a <= m[odp] or a >= m[odp + n_dp - 1]:
        row = ok if a <= m[odp] else ok + (n_dp - 1) * n_u
        if m[row + n_u - 1] < kt:
            return 100.0
        lo = 0
        hi = n_u - 1
        while lo < hi:  # smallest j with K[j] >= kt
            mid = (lo + hi) >> 1
            if m[row + mid] < kt:
                lo = mid + 1
            else:
                hi = mid
        if lo == 0:
            return 0.0
        k0 = m[row + lo - 1]
        k1 = m[row + lo]
    else:
        i = bisect_right(m, odp, n_dp, a) - 1
        w = (a - m[odp + i]) / m[int(m[r + M_OFF_DDP]) + i]
        if _k_node(m, ok, n_u, i, w, n_u - 1) < kt:
            return 100.0
        lo = 0
        hi = n_u - 1
        while lo < hi:
            mid = (lo + hi) >> 1
            if _k_node(m, ok, n_u, i, w, mid) < kt:
                lo = mid + 1
            else:
                hi = mid
        if lo == 0:
            return 0.0
        k0 = _k_node(m, ok, n_u, i, w, lo - 1)
        k1 = _k_node(m, ok, n_u, i, w, lo)
    oc = int(m[r + M_OFF_C])
    return m[oc + lo - 1] + (kt - k0) / (k1 - k0) * m[int(m[r + M_OFF_DC]) + lo - 1]


@kernel
def _full_open_with_slope(m: Ptr, r: int, a: float) -> tuple[float, float]:
    """f_m(a, 100 %) and its slope ∂f/∂a for a = ΔP ≥ 0 (the root finder's model)."""
    n_dp = int(m[r + M_N_DP])
    odp = int(m[r + M_OFF_DP])
    okf = int(m[r + M_OFF_KFULL])
    if a <= m[odp]:
        kk, dk = m[okf], 0.0
    elif a < m[odp + n_dp - 1]:
        i = bisect_right(m, odp, n_dp, a) - 1
        ddp = m[int(m[r + M_OFF_DDP]) + i]
        w = (a - m[odp + i]) / ddp
        kk = (1.0 - w) * m[okf + i] + w * m[okf + i + 1]
        dk = (m[okf + i + 1] - m[okf + i]) / ddp
    else:
        kk, dk = m[okf + n_dp - 1], 0.0
    d, c1 = m[r + M_REG_D], m[r + M_REG_C1]
    if a >= d:
        g = math.sqrt(a)
        dg = 0.5 / g
    else:
        x = a / d
        g = a * c1 * (5.0 - x * x)
        dg = c1 * (5.0 - 3.0 * x * x)
    return kk * g, dk * g + kk * dg


@kernel
def _newton_bracket(m: Ptr, r: int, q_m3_s: float) -> tuple[float, float]:
    """A proven bracket f(lo) < Q ≤ f(hi) of f_m(·, 100 %) = Q, or (0, 4e7) without proof.

    A safeguarded Newton solve gives the root a*; two evaluations show f(a* − tol) < Q and
    f(a* + tol) ≥ Q with a margin (1e-12 relative) far above the rounding of f. Only for
    maps whose f_m(·, 100 %) is non-decreasing in ΔP (``M_MONOTONE``, checked when packed).
    """
    if m[r + M_MONOTONE] == 0.0:
        return 0.0, 4.0e7
    b_lo, b_hi = 0.0, 4.0e7
    # start from Q = K·√a with the conductance of the first curve
    k0 = m[int(m[r + M_OFF_KFULL])]
    a = (q_m3_s / k0) ** 2 if k0 > 0.0 else 0.5 * b_hi
    if not b_lo < a < b_hi:
        a = 0.5 * b_hi
    f, df = _full_open_with_slope(m, r, a)
    for _ in range(60):
        if f < q_m3_s:
            b_lo = a
        else:
            b_hi = a
        a_new = a - (f - q_m3_s) / df if df > 0.0 else -1.0
        if abs(a_new - a) <= 1.0e-12 * a:
            break
        if not b_lo < a_new < b_hi:
            a_new = 0.5 * (b_lo + b_hi)
        a = a_new
        f, df = _full_open_with_slope(m, r, a)
    tol = 1.0e-10 * a + 1.0e-9
    if flow_full_open(m, r, a + tol) >= q_m3_s * (1.0 + 1.0e-12) and (
        a - tol <= 0.0 or flow_full_open(m, r, a - tol) <= q_m3_s * (1.0 - 1.0e-12)
    ):
        return a - tol, a + tol
    return 0.0, 4.0e7


@kernel
def full_open_dp(m: Ptr, r: int, q_m3_s: float) -> float:
    """Smallest ΔP at which the valve at ``r`` fully open passes ``q_m3_s``: full_open_dp_pa.

    The reference bisects [0, 40 MPa] 40 times. The same 40 steps are taken here, with the
    same result, but most of them without evaluating the map: inside the proven bracket of
    :func:`_newton_bracket` a midpoint is evaluated, outside it its comparison is known
    (f_m(·, 100 %) is non-decreasing). Without a proof it bisects plainly.
    """
    if q_m3_s <= 0.0:
        return 0.0
    if flow_full_open(m, r, 4.0e7) < q_m3_s:
        return math.inf
    lo_g, hi_g = _newton_bracket(m, r, q_m3_s)
    lo = 0.0
    hi = 4.0e7
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        # outside the proven bracket the comparison is known; inside it, evaluate
        up = flow_full_open(m, r, mid) >= q_m3_s if lo_g < mid < hi_g else mid >= hi_g
        lo = lo if up else mid
        hi = mid if up else hi
    return hi


@kernel
def full_open_dp_bounds(m: Ptr, r: int, q_m3_s: float) -> tuple[float, float]:
    """Bounds lo ≤ full_open_dp(m, r, q) ≤ hi, without the 40 bisection steps if possible.

    The bisection ends within its last interval (width 40 MPa/2⁴⁰ ≈ 4e-5 Pa) of the root,
    which lies in the proven bracket, so [a* − tol, a* + tol + 1e-4 Pa] holds its result.
    The mode selection only compares quantities that are monotone in this value, so a
    comparison decided at both bounds is decided at the value itself; otherwise it asks for
    the exact value. Without a proof, or at the edge cases, lo = hi = the exact value.
    """
    if q_m3_s <= 0.0:
        return 0.0, 0.0
    if flow_full_open(m, r, 4.0e7) < q_m3_s:
        return math.inf, math.inf
    lo_g, hi_g = _newton_bracket(m, r, q_m3_s)
    if lo_g > 0.0 and hi_g < 4.0e7:
        return lo_g, hi_g + 1.0e-4
    exact = full_open_dp(m, r, q_m3_s)
    return exact, exact
