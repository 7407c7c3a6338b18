"""The reference boom: single-rod cylinder, boom kinematics and chamber pressures.

docs/model/boom.md gives the machine (the Purdue three-DOF arm, boom joint only) and the
dynamics of the paper, eq. (1)-(3):

    (J_c + m_L l_e²) q̈ = ∂x/∂q · P_L − G_c(q) − m_L g l_g(q) − D_f q̇ + T(t),  P_L = P1 A1 − P2 A2
    V1/β_e · Ṗ1 = −A1 ∂x/∂q q̇ + Q1,    Q1 = Qv2 − Qv1 − Qv3
    V2/β_e · Ṗ2 =  A2 ∂x/∂q q̇ − Q2,    Q2 = −Qv3 − Qv4 + Qv5

Each equation is one kernel (:mod:`progvalve.jit`) on the machine's record (``b``, a
:func:`~progvalve.records.to_record` of :class:`BoomParams`, see :attr:`BoomParams.record`); the
functions without a ``_`` suffix of the same names below are their entry points for Python
callers, which take the dataclass itself.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from progvalve.errors import ConfigError
from progvalve.jit import kernel, python_version
from progvalve.records import to_record

G_M_S2 = 9.81
"""Standard gravity used throughout (m/s²)."""


@dataclass(frozen=True)
class BoomParams:
    """Reference machine of docs/model/boom.md (SI; *est.* values are consistent estimates)."""

    a1_m2: float = 2.0268e-3
    """Head-side piston area A1 (2 in bore)."""
    a2_m2: float = 1.0688e-3
    """Rod-side annulus area A2 (1-3/8 in rod)."""
    stroke_m: float = 0.254
    """Stroke L_s (10 in)."""
    vh1_m3: float = 4.0e-4
    """Head-side dead volume Vh1 (hoses, manifold; est.)."""
    vh2_m3: float = 4.0e-4
    """Rod-side dead volume Vh2 (est.)."""
    beta_e_pa: float = 7.0e8
    """Effective bulk modulus β_e (est.)."""
    p_supply_pa: float = 6.895e6
    """Constant supply pressure P_s (1000 psi)."""
    p_tank_pa: float = 0.0
    """Tank pressure P_r (gauge)."""
    j_c_kg_m2: float = 45.0
    """Boom + stick inertia about the boom pivot, no payload (est.)."""
    l_e_m: float = 1.6
    """Pivot-to-payload distance l_e (est.)."""
    l_g_phase_rad: float = 0.5
    """Payload gravity arm l_g(q) = l_e cos(q − l_g_phase)."""
    g_c_mass_kg: float = 60.0
    """Arm gravity G_c(q) = m·g·r·cos(q − phase) (est.)."""
    g_c_arm_m: float = 0.80
    g_c_phase_rad: float = 0.2
    d_f_nms_rad: float = 100.0
    """Viscous friction D_f (est.)."""
    a_m: float = 0.52
    """Pivot to cylinder base."""
    b_m: float = 0.26
    """Pivot to rod pin."""
    alpha0_rad: float = 1.5359
    """Angle offset: θ = q + α0."""
    x_min_m: float = 0.460
    """Cylinder pin-to-pin length fully retracted."""
    p0_pa: float = 1.0e6
    """Off-side pressure set-point P0 (est.)."""
    payload_max_kg: float = 45.0
    """Largest payload the machine is rated for (the adaptation bound θ1min comes from it)."""

    RECORD_DERIVED: ClassVar[dict[str, Callable[[BoomParams], float]]] = {
        "alpha0_cos": lambda p: math.cos(p.alpha0_rad),
        "alpha0_sin": lambda p: math.sin(p.alpha0_rad),
        "g_c_phase_cos": lambda p: math.cos(p.g_c_phase_rad),
        "g_c_phase_sin": lambda p: math.sin(p.g_c_phase_rad),
        "l_g_phase_cos": lambda p: math.cos(p.l_g_phase_rad),
        "l_g_phase_sin": lambda p: math.sin(p.l_g_phase_rad),
    }
    """Numbers the record carries after the fields (:mod:`progvalve.records`): the cosines and
    sines of the fixed angles, so that a kernel evaluates every angle term of q from one sine
    and cosine of q itself (docs/model/boom.md, §Angle terms)."""

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if not math.isfinite(value):
                raise ConfigError(f"boom.{name}", f"must be finite, got {value!r}")
        for name in (
            "a1_m2",
            "a2_m2",
            "stroke_m",
            "vh1_m3",
            "vh2_m3",
            "beta_e_pa",
            "p_supply_pa",
            "j_c_kg_m2",
            "l_e_m",
            "a_m",
            "b_m",
            "x_min_m",
        ):
            if getattr(self, name) <= 0.0:
                raise ConfigError(f"boom.{name}", f"must be > 0, got {getattr(self, name)!r}")

    @property
    def record(self) -> Any:
        """The parameters as the kernels take them (:mod:`progvalve.records`)."""
        return _boom_record(self)

    # -- kinematics (docs/model/boom.md) ------------------------------------------------------

    def pin_length_m(self, q_rad: float) -> float:
        """Cylinder pin-to-pin length x(q) = √(a² + b² − 2ab cos θ), θ = q + α0."""
        return kinematics(self, q_rad).x_m

    def q_from_piston_m(self, s_m: float) -> float:
        """Joint angle at piston position s (inverse kinematics, θ in (0, π))."""
        x = self.x_min_m + s_m
        c = (self.a_m**2 + self.b_m**2 - x * x) / (2.0 * self.a_m * self.b_m)
        return math.acos(max(-1.0, min(1.0, c))) - self.alpha0_rad

    @property
    def q_min_rad(self) -> float:
        """Joint angle at s = 0 (fully retracted end stop)."""
        return self.q_from_piston_m(0.0)

    @property
    def q_max_rad(self) -> float:
        """Joint angle at s = L_s (fully extended end stop)."""
        return self.q_from_piston_m(self.stroke_m)


@functools.lru_cache(maxsize=256)
def _boom_record(p: BoomParams) -> Any:
    return to_record(p)


@dataclass(frozen=True)
class Kinematics:
    """Quantities of one joint angle that the plant and the controller both need."""

    x_m: float
    """Pin-to-pin length x(q)."""
    dxdq_m: float
    """∂x/∂q = ab sin θ / x (moment arm, m/rad)."""
    d2xdq2_m: float
    """∂²x/∂q² = ab cos θ / x − (∂x/∂q)² / x."""
    v1_m3: float
    """Head-chamber volume V1 = Vh1 + A1 s."""
    v2_m3: float
    """Rod-chamber volume V2 = Vh2 + A2 (L_s − s)."""


# -- kernels ----------------------------------------------------------------------------------


@kernel
def kinematics_(b: Any, q_rad: float) -> tuple[float, float, float, float, float]:
    """(x, ∂x/∂q, ∂²x/∂q², V1, V2) at ``q_rad``; the piston position is clipped to the stroke.

    x(q) = √(a² + b² − 2ab cos θ), θ = q + α0 (docs/model/boom.md, §Kinematics), with
    cos θ and sin θ from those of q and α0 (§Angle terms).
    """
    sin_q, cos_q = math.sin(q_rad), math.cos(q_rad)
    cos_th = cos_q * b.alpha0_cos - sin_q * b.alpha0_sin
    sin_th = sin_q * b.alpha0_cos + cos_q * b.alpha0_sin
    ab = b.a_m * b.b_m
    x = math.sqrt(b.a_m * b.a_m + b.b_m * b.b_m - 2.0 * ab * cos_th)
    dxdq = ab * sin_th / x
    d2xdq2 = ab * cos_th / x - dxdq * dxdq / x
    s = min(max(x - b.x_min_m, 0.0), b.stroke_m)
    return x, dxdq, d2xdq2, b.vh1_m3 + b.a1_m2 * s, b.vh2_m3 + b.a2_m2 * (b.stroke_m - s)


@kernel
def arm_gravity_nm_(b: Any, q_rad: float) -> float:
    """G_c(q) = m g r cos(q − phase): gravity torque of the arm without payload (the cosine
    by the angle sum, docs/model/boom.md, §Angle terms)."""
    cos_d = math.cos(q_rad) * b.g_c_phase_cos + math.sin(q_rad) * b.g_c_phase_sin
    g_c: float = b.g_c_mass_kg * G_M_S2 * b.g_c_arm_m * cos_d
    return g_c


@kernel
def arm_gravity_dq_(b: Any, q_rad: float) -> float:
    """∂G_c/∂q = −m g r sin(q − phase)."""
    sin_d = math.sin(q_rad) * b.g_c_phase_cos - math.cos(q_rad) * b.g_c_phase_sin
    d: float = -b.g_c_mass_kg * G_M_S2 * b.g_c_arm_m * sin_d
    return d


@kernel
def payload_arm_m_(b: Any, q_rad: float) -> float:
    """Payload gravity arm l_g(q) = l_e cos(q − phase) (§Angle terms)."""
    cos_d = math.cos(q_rad) * b.l_g_phase_cos + math.sin(q_rad) * b.l_g_phase_sin
    l_g: float = b.l_e_m * cos_d
    return l_g


@kernel
def payload_arm_dq_(b: Any, q_rad: float) -> float:
    """∂l_g/∂q = −l_e sin(q − phase)."""
    sin_d = math.sin(q_rad) * b.l_g_phase_cos - math.cos(q_rad) * b.l_g_phase_sin
    d: float = -b.l_e_m * sin_d
    return d


@kernel
def inertia_kg_m2(b: Any, payload_kg: float) -> float:
    """J_c + m_L l_e², the inertia of eq. (1) about the boom pivot."""
    j: float = b.j_c_kg_m2 + payload_kg * (b.l_e_m * b.l_e_m)
    return j


@kernel
def valve_pressure_drops_(b: Any, p1_pa: Any, p2_pa: Any) -> tuple[Any, Any, Any, Any, Any]:
    """Signed pressure drops across valves 1..5 at the constant supply pressure P_s."""
    return valve_pressure_drops_at_(b, b.p_supply_pa, p1_pa, p2_pa)


@kernel
def valve_pressure_drops_at_(
    b: Any, ps_pa: Any, p1_pa: Any, p2_pa: Any
) -> tuple[Any, Any, Any, Any, Any]:
    """Signed pressure drops across valves 1..5 in their nominal flow direction.

    1 head→tank (P1 − P_r), 2 supply→head (P_s − P1), 3 head→rod (P1 − P2),
    4 supply→rod (P_s − P2), 5 rod→tank (P2 − P_r), at supply pressure ``ps_pa`` (the
    constant P_s, or the rig's supply-line state, docs/model/rig.md). Scalars or arrays.
    """
    return (
        p1_pa - b.p_tank_pa,
        ps_pa - p1_pa,
        p1_pa - p2_pa,
        ps_pa - p2_pa,
        p2_pa - b.p_tank_pa,
    )


@kernel
def chamber_flows(qv: NDArray[np.float64]) -> tuple[float, float]:
    """Q1 = Qv2 − Qv1 − Qv3 (into the head) and Q2 = −Qv3 − Qv4 + Qv5 (out of the rod), eq. (3)."""
    return qv[1] - qv[0] - qv[2], -qv[2] - qv[3] + qv[4]


@kernel
def boom_acceleration_(
    b: Any,
    payload_kg: float,
    q_rad: float,
    qdot_rad_s: float,
    dxdq_m: float,
    p1_pa: float,
    p2_pa: float,
    torque_nm: float,
) -> float:
    """q̈ of eq. (1) with P_L = P1 A1 − P2 A2 and the external torque ``torque_nm``."""
    return boom_acceleration_from_(
        b,
        payload_kg,
        qdot_rad_s,
        dxdq_m,
        p1_pa,
        p2_pa,
        torque_nm,
        arm_gravity_nm_(b, q_rad),
        payload_arm_m_(b, q_rad),
    )


@kernel
def boom_acceleration_from_(
    b: Any,
    payload_kg: float,
    qdot_rad_s: float,
    dxdq_m: float,
    p1_pa: float,
    p2_pa: float,
    torque_nm: float,
    g_c_nm: float,
    l_g_m: float,
) -> float:
    """:func:`boom_acceleration_` from the angle's gravity terms G_c(q) and l_g(q), given (for
    a caller that already has them at the angle)."""
    p_l = p1_pa * b.a1_m2 - p2_pa * b.a2_m2
    torque = (
        dxdq_m * p_l - g_c_nm - payload_kg * G_M_S2 * l_g_m - b.d_f_nms_rad * qdot_rad_s + torque_nm
    )
    qddot: float = torque / inertia_kg_m2(b, payload_kg)
    return qddot


@kernel
def chamber_net_flows_(
    b: Any, dxdq_m: float, qdot_rad_s: float, q1_m3_s: float, q2_m3_s: float
) -> tuple[float, float]:
    """Net volume rate into each chamber, the bracket of eq. (2): V_i/β_e · Ṗ_i = this."""
    xdot = dxdq_m * qdot_rad_s
    return -b.a1_m2 * xdot + q1_m3_s, b.a2_m2 * xdot - q2_m3_s


@kernel
def boom_derivative(
    b: Any,
    payload_kg: float,
    q_rad: float,
    qdot_rad_s: float,
    p1_pa: float,
    p2_pa: float,
    q1_m3_s: float,
    q2_m3_s: float,
    torque_nm: float,
) -> tuple[float, float, float, float]:
    """Time derivative of ``(q, q̇, P1, P2)`` for given chamber flows, paper eq. (1)-(2).

    The cavitation clamp acts as a constraint: a pressure at 0 Pa cannot fall further
    (docs/model/boom.md, §End stops and cavitation).
    """
    _, dxdq, _, v1, v2 = kinematics_(b, q_rad)
    qddot = boom_acceleration_(b, payload_kg, q_rad, qdot_rad_s, dxdq, p1_pa, p2_pa, torque_nm)
    n1, n2 = chamber_net_flows_(b, dxdq, qdot_rad_s, q1_m3_s, q2_m3_s)
    dp1 = b.beta_e_pa / v1 * n1
    dp2 = b.beta_e_pa / v2 * n2
    # cavitation clamp: a pressure at 0 cannot fall further
    if not (p1_pa > 0.0 or dp1 > 0.0):
        dp1 = 0.0
    if not (p2_pa > 0.0 or dp2 > 0.0):
        dp2 = 0.0
    return qdot_rad_s, qddot, dp1, dp2


# -- entry points for Python callers (take the dataclass) ---------------------------------


def kinematics(p: BoomParams, q_rad: float) -> Kinematics:
    """:class:`Kinematics` at ``q_rad`` (the kernel :func:`kinematics_`)."""
    return Kinematics(*(float(v) for v in kinematics_(p.record, float(q_rad))))


def arm_gravity_nm(p: BoomParams, q_rad: float) -> float:
    """G_c(q), N·m (the kernel :func:`arm_gravity_nm_`)."""
    return float(arm_gravity_nm_(p.record, float(q_rad)))


def arm_gravity_dq(p: BoomParams, q_rad: float) -> float:
    """∂G_c/∂q (the kernel :func:`arm_gravity_dq_`)."""
    return float(arm_gravity_dq_(p.record, float(q_rad)))


def payload_arm_m(p: BoomParams, q_rad: float) -> float:
    """l_g(q), m (the kernel :func:`payload_arm_m_`)."""
    return float(payload_arm_m_(p.record, float(q_rad)))


def payload_arm_dq(p: BoomParams, q_rad: float) -> float:
    """∂l_g/∂q (the kernel :func:`payload_arm_dq_`)."""
    return float(payload_arm_dq_(p.record, float(q_rad)))


def valve_pressure_drops(p: BoomParams, p1_pa: Any, p2_pa: Any) -> tuple[Any, ...]:
    """The five valves' pressure drops (the kernel :func:`valve_pressure_drops_`).

    Scalars or numpy arrays: run uncompiled (numpy does the arrays; compiled kernels do not
    allocate).
    """
    return tuple(python_version(valve_pressure_drops_)(p.record, p1_pa, p2_pa))
