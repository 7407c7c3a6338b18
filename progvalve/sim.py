"""Simulation loop: sampled controller, fixed-step plant, log and metrics.

docs/model/simulation.md describes the loop.

The controller runs at 1/``dt_control_s`` (1 kHz by default) and holds its five commands
between samples (zero-order hold). The plant is integrated with ``plant_substeps`` classic RK4
steps per sample. End stops are hard: a state that steps past a stop is put back on it with
the velocity into the stop removed; pressures are clamped at 0 Pa (cavitation). A run whose
state or controller output goes non-finite stops and is reported as failed, naming it.

``profile: "rig"`` (docs/model/rig.md) integrates a longer plant state (supply pressure, valve
openings, cavitation voids) with friction, leakage, air, pump and reliefs
(:func:`rig_plant_derivative`), and a plant whose parameters differ from the controller's;
the sensors (:func:`measure`) quantise, filter and delay what the controller receives.

There is one engine: the kernels of :mod:`progvalve.flowmap`, :mod:`progvalve.boom`,
:mod:`progvalve.valves`, :mod:`progvalve.trajectory`, :mod:`progvalve.modes`,
:mod:`progvalve.arc` and :mod:`progvalve.pid`, driven by :func:`run_samples` below.
``engine="compiled"`` (the default) runs it compiled by numba, ``engine="python"`` runs the
very same functions in the interpreter (:func:`progvalve.jit.python_version`): the readable,
debuggable reference, two to three orders of magnitude slower.

The plant state, the controller's memory and the log are float vectors whose columns are named
by generated indices (:data:`PLANT_STATE`, :data:`~progvalve.arc.CTRL_STATE`, :data:`LOG`); a
new plant state is one more name there and one more line in :func:`plant_derivative`.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, NamedTuple

import numpy as np
from numpy.typing import NDArray

from progvalve.arc import (
    CTRL_OUT,
    CTRL_STATE,
    ARCSetup,
    ThetaBounds,
    arc_step,
    new_controller_state,
)
from progvalve.boom import (
    G_M_S2,
    BoomParams,
    arm_gravity_nm_,
    boom_acceleration_,
    boom_derivative,
    chamber_flows,
    chamber_net_flows_,
    inertia_kg_m2,
    kinematics_,
    payload_arm_m_,
    valve_pressure_drops_,
    valve_pressure_drops_at_,
)
from progvalve.config import ControllerKind, RunConfig, TrueBoom
from progvalve.errors import ConfigError
from progvalve.flowmap import FlowMap, MapBank, flow, load_default_flowmap, map_bank
from progvalve.jit import COMPILED, inlined_kernel, kernel, python_version
from progvalve.metrics import FINAL_WINDOW_S, compute_metrics
from progvalve.modes import HOLD, HSRE, new_mode_state
from progvalve.pid import pid_step
from progvalve.records import (
    array_record_type,
    codes,
    index,
    record_type,
    to_array_record,
    to_record,
)
from progvalve.trajectory import Trajectory, TrajectoryTable, reference_at
from progvalve.units import M3_S_PER_LPM
from progvalve.valves import (
    N_VALVES,
    ValveDeviation,
    apply_commands,
    apply_play,
    hold_segments,
    true_flow,
    true_flow_at,
)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

SERIES_NAMES = (
    "t_s",
    "q_rad",
    "qd_rad",
    "e_rad",
    "qdot_rad_s",
    "p1_pa",
    "p2_pa",
    "pl_n",
    "u1_pct",
    "u2_pct",
    "u3_pct",
    "u4_pct",
    "u5_pct",
    "q1_m3_s",
    "q2_m3_s",
    "mode",
    "theta1_hat",
    "theta2_hat",
    "theta3_hat",
    "theta4_hat",
    "thetaq_hat",
    "pump_flow_m3_s",
    "z1",
    "z2",
    "z3",
    "q_meas_rad",
    "p1_meas_pa",
    "p2_meas_pa",
    "qdot_est_rad_s",
    "ps_pa",
    "u1_eff_pct",
    "u2_eff_pct",
    "u3_eff_pct",
    "u4_eff_pct",
    "u5_eff_pct",
)
"""Logged series (the service's names, plus the backstepping errors z1, z2, z3, and what the
controller saw, the supply pressure and the valves' effective openings, docs/model/rig.md)."""

LOG = index(SERIES_NAMES, "SeriesColumns")
"""Row of each series in the log array."""
PLANT_STATE = index(
    (
        "q_rad",
        "qdot_rad_s",
        "p1_pa",
        "p2_pa",
        "ps_pa",
        "u1_eff_pct",
        "u2_eff_pct",
        "u3_eff_pct",
        "u4_eff_pct",
        "u5_eff_pct",
        "void1_m3",
        "void2_m3",
    ),
    "PlantStateColumns",
)
"""The integrated plant state: joint angle, velocity and the two chamber pressures (the ideal
profile's state is these four), and on the rig also the supply pressure, the five valves'
openings and the chambers' void volumes (docs/model/rig.md)."""
N_IDEAL_STATES = 4
SENSOR_STATE = index(("started", "q_prev_rad", "qdot_est_rad_s", "p1_pa", "p2_pa"), "SensorCols")
"""The sensors' memory: the last measured angle, the velocity estimate and the filtered
pressures (docs/model/rig.md, §Sensors)."""
SEEN = index(("q_rad", "qdot_rad_s", "p1_pa", "p2_pa"), "SeenColumns")
"""What the controller receives at a sample (after the delay)."""
AUX = index(("pump_flow_m3_s", "pump_power_w"), "PlantAuxColumns")
"""The rig's pump delivery and hydraulic power at one plant evaluation."""
P_ATM_PA = 101325.0
"""Atmospheric pressure: gauge pressures plus this are absolute (the air model)."""
P_VAPOUR_PA = 0.0
"""Gauge pressure of a cavitating chamber: the ideal model's floor (docs/model/rig.md,
§Cavitation)."""
RELIEF_OVERRIDE_PA = 0.5e6
"""Pressure override at which a relief passes the pump's full flow (estimate)."""
TOTALS = index(("pump_volume_m3", "energy_j", "i_log", "k", "phase"), "RunTotalsColumns")
"""What a run accumulates besides the state: supplied volume and energy, log rows written,
and where it is: the sample k and the phase (:data:`PHASE_CONTROL` or :data:`PHASE_PLANT`)."""
PHASE_CONTROL = 1.0
PHASE_PLANT = 2.0
CONTROLLER = codes(ControllerKind)
"""The controller kinds as integer codes (``CONTROLLER.pid``, ...)."""

# the record types of every kernel argument exist from import on, so that numba's on-disk
# cache, which names them, can be read in a fresh process before any record is built
for _cls in (RunConfig, BoomParams, ARCSetup):
    record_type(_cls)
array_record_type(ValveDeviation)

RUN_PAUSED = 0
"""The samples asked for are done; call again from the state."""
RUN_DONE = 1
RUN_NONFINITE_STATE = 2
RUN_NONFINITE_CONTROL = 3
RUN_DIVERGED = 4

Status = Literal["done", "failed", "cancelled"]
Engine = Literal["compiled", "python", "auto", "fast", "reference"]
ENGINES: tuple[Engine, ...] = ("compiled", "python", "auto", "fast", "reference")
"""``compiled`` (default): the kernels compiled by numba. ``python``: the same kernels run
uncompiled, the readable reference. ``auto`` and ``fast`` are older names of ``compiled``,
``reference`` of ``python``; they stay accepted because stored batch and tuning requests use
them."""
_ENGINE_ALIASES: dict[str, str] = {
    "compiled": "compiled",
    "auto": "compiled",
    "fast": "compiled",
    "python": "python",
    "reference": "python",
}
ARITHMETIC_ERRORS = (ZeroDivisionError, OverflowError, ValueError, FloatingPointError)
"""What the uncompiled engine raises where the compiled one produces inf or NaN."""
ProgressFn = Callable[[float, Mapping[str, float]], None]
"""Called with (fraction done, latest logged values) about every ``progress_every_s``, and
once at the end with the final values."""
CancelFn = Callable[[], bool]
"""Returns True to stop the run."""


@dataclass
class SimResult:
    """Outcome of one run: status, metrics, series and the config that produced them."""

    config: RunConfig
    status: Status
    metrics: dict[str, Any]
    series: dict[str, np.ndarray]
    error: str | None = None
    wall_s: float = 0.0
    info: dict[str, Any] = field(default_factory=dict)


class PlantLoads(NamedTuple):
    """What acts on the plant besides the valves, in SI units: the payload, the flow offsets
    added to Q1 and Q2 and the disturbance torque T(t) = T_n + A sin(ω t) of eq. (1)."""

    payload_kg: float
    q1_offset_m3_s: float
    q2_offset_m3_s: float
    torque_nm: float
    torque_amp_nm: float
    torque_omega_rad_s: float

    @classmethod
    def from_config(cls, cfg: RunConfig) -> PlantLoads:
        return cls(
            payload_kg=cfg.payload_kg,
            q1_offset_m3_s=cfg.flow_offset_lpm[0] * M3_S_PER_LPM,
            q2_offset_m3_s=cfg.flow_offset_lpm[1] * M3_S_PER_LPM,
            torque_nm=cfg.disturbance_nm,
            torque_amp_nm=cfg.disturbance_amp_nm,
            torque_omega_rad_s=2.0 * math.pi * cfg.disturbance_freq_hz,
        )


class RigSetup(NamedTuple):
    """The rig plant's numbers, SI (docs/model/rig.md); ``on == 0`` on the ideal profile."""

    on: int
    coulomb_friction_n: float
    friction_velocity_m_s: float
    leakage_m3_s_pa: float
    air_fraction: float
    relief_pa: float
    relief_conductance_m3_s_pa: float
    pump_max_flow_m3_s: float
    compensator_band_pa: float
    supply_volume_m3: float
    line_relief_pa: float

    @classmethod
    def from_config(cls, cfg: RunConfig, boom: BoomParams) -> RigSetup:
        v = cfg.plant.resolved(boom.p_supply_pa)
        q_max = v["pump_max_flow_lpm"] * M3_S_PER_LPM
        return cls(
            on=int(cfg.profile == "rig"),
            coulomb_friction_n=v["coulomb_friction_n"],
            friction_velocity_m_s=v["friction_velocity_m_s"],
            leakage_m3_s_pa=v["leakage_m3_s_pa"],
            air_fraction=v["air_fraction"],
            relief_pa=v["relief_pa"],
            relief_conductance_m3_s_pa=q_max / RELIEF_OVERRIDE_PA,
            pump_max_flow_m3_s=q_max,
            compensator_band_pa=v["compensator_band_pa"],
            supply_volume_m3=v["supply_volume_m3"],
            line_relief_pa=v["line_relief_pa"],
        )


class SensorSetup(NamedTuple):
    """The sensors of a run (docs/model/rig.md, §Sensors), as the kernels read them."""

    q_resolution_rad: float
    p_noise_pa: float
    p_filter_alpha: float
    """Step of the discrete first-order pressure filter, 1 − e^(−2π f dt) (1 = no filter)."""
    velocity_filter_alpha: float
    """The same for the velocity estimate; 0 = the controller sees the true q̇."""
    delay_samples: int

    @classmethod
    def from_config(cls, cfg: RunConfig) -> SensorSetup:
        v = cfg.sensors.resolved(cfg.profile)
        dt = cfg.dt_control_s

        def alpha(f_hz: float) -> float:
            return 1.0 - math.exp(-2.0 * math.pi * f_hz * dt) if f_hz > 0.0 else 0.0

        fp = alpha(v["p_filter_hz"])
        return cls(
            q_resolution_rad=v["q_resolution_rad"],
            p_noise_pa=v["p_noise_pa"],
            p_filter_alpha=fp if fp > 0.0 else 1.0,
            velocity_filter_alpha=alpha(v["velocity_filter_hz"]),
            delay_samples=int(v["delay_samples"]),
        )


class RunConstants(NamedTuple):
    """What one run's kernels read and never write."""

    cfg: Any
    """The :class:`RunConfig` record."""
    loads: PlantLoads
    arc: Any
    """The :class:`~progvalve.arc.ARCSetup` record."""
    boom: Any
    """The :class:`BoomParams` record the controller uses."""
    plant_boom: Any
    """The record of the true machine (``boom`` itself on the ideal profile)."""
    rig: RigSetup
    sensors: SensorSetup
    plant_maps: MapBank
    """The catalogue maps the true valves are built on."""
    ctrl_maps: MapBank
    """The maps the controller believes."""
    dev: Any
    """The true valves' deviations, a record of arrays."""
    traj: TrajectoryTable
    noise: FloatArray
    """Standard-normal sensor noise, (n + 1, 3): q, P1, P2 per sample (or (0, 3))."""
    n_samples: int
    q_min_rad: float
    q_max_rad: float


class RunState(NamedTuple):
    """Everything a run carries from sample to sample (and from one kernel call to the next),
    plus scratch vectors allocated once per run."""

    x: FloatArray
    """Plant state, :data:`PLANT_STATE`."""
    totals: FloatArray
    """:data:`TOTALS`."""
    cs: FloatArray
    """Controller memory, :data:`~progvalve.arc.CTRL_STATE`."""
    ms: FloatArray
    """Mode-selector memory, :data:`~progvalve.modes.MODE_STATE`."""
    out: FloatArray
    """Latest controller output, :data:`~progvalve.arc.CTRL_OUT`."""
    u_play: FloatArray
    u_eff: FloatArray
    seg_j: IntArray
    seg_w: FloatArray
    seg_i: IntArray
    kc: FloatArray
    """Per valve, each curve's conductance at the held command."""
    gain: FloatArray
    qv: FloatArray
    qv_log: FloatArray
    dx: FloatArray
    stages: FloatArray
    """RK4 scratch: rows k1..k4 and the stage state."""
    sens: FloatArray
    """:data:`SENSOR_STATE`."""
    delay_buf: FloatArray
    """(delay_samples + 1, 4): the last measurements, :data:`SEEN` columns."""
    seen: FloatArray
    """:data:`SEEN` at the current sample."""
    aux: FloatArray
    aux_log: FloatArray
    """:data:`AUX` of a plant evaluation, and of the first one of the sample (for the log)."""
    log: FloatArray
    """(len(SERIES_NAMES), n // log_every + 1)."""


# -- kernels: plant -------------------------------------------------------------------------


@kernel
def disturbance_torque_nm(loads: PlantLoads, t_s: float) -> float:
    """T(t) = T_n + A sin(ω t), the disturbance torque of eq. (1)."""
    torque: float = loads.torque_nm
    if loads.torque_amp_nm != 0.0:
        torque = loads.torque_nm + loads.torque_amp_nm * math.sin(loads.torque_omega_rad_s * t_s)
    return torque


@kernel
def relief_flow_m3_s(p_pa: float, crack_pa: float, conductance_m3_s_pa: float) -> float:
    """Flow through a relief valve: linear above its cracking pressure (docs/model/rig.md)."""
    if p_pa > crack_pa:
        q: float = conductance_m3_s_pa * (p_pa - crack_pa)
        return q
    return 0.0


@kernel
def air_bulk_modulus_pa(beta_liquid_pa: float, p_pa: float, air_fraction: float) -> float:
    """Effective bulk modulus of oil with entrained air at gauge pressure ``p_pa``.

    β = β_l (1 + r) / (1 + r β_l / (n p)),  r = α (p_a / p)^(1/n), p absolute, with the
    isothermal index n = 1 (docs/model/rig.md, §Entrained air; Yu, Chen & Lu 1994, after
    Merritt 1967).
    """
    if air_fraction <= 0.0:
        return beta_liquid_pa
    p_abs = max(p_pa, 0.0) + P_ATM_PA
    r = air_fraction * P_ATM_PA / p_abs
    beta: float = beta_liquid_pa * (1.0 + r) / (1.0 + r * beta_liquid_pa / p_abs)
    return beta


@kernel
def chamber_rates(
    rig: RigSetup, beta_liquid_pa: float, p_pa: float, void_m3: float, v_m3: float, net_m3_s: float
) -> tuple[float, float]:
    """(Ṗ, rate of the void volume) of one rig chamber with net inflow ``net_m3_s``.

    Mass-conserving cavitation (docs/model/rig.md, §Cavitation): a chamber at vapour pressure
    that loses volume, or that still holds a void, keeps its pressure and the void takes the
    difference, d(V − V_void)/dt = the liquid's net inflow; otherwise eq. (2) with the
    air-laden bulk modulus and the liquid volume V − V_void.
    """
    if void_m3 > 0.0 or (p_pa <= P_VAPOUR_PA and net_m3_s < 0.0):
        return 0.0, -net_m3_s
    beta = air_bulk_modulus_pa(beta_liquid_pa, p_pa, rig.air_fraction)
    return beta / (v_m3 - void_m3) * net_m3_s, 0.0


@inlined_kernel
def rig_plant_derivative(
    loads: PlantLoads,
    rig: RigSetup,
    b: Any,
    m: MapBank,
    dev: Any,
    u_play: FloatArray,
    seg_j: IntArray,
    seg_w: FloatArray,
    kc: FloatArray,
    seg_i: IntArray,
    t_s: float,
    x: FloatArray,
    dx: FloatArray,
    qv: FloatArray,
    aux: FloatArray,
) -> None:
    """ẋ of the rig plant (docs/model/rig.md): the ideal plant's equations with valve lag
    states, seal friction, leakage, line reliefs, entrained air, cavitation voids and a
    supply line fed by a pressure-compensated pump through a check valve."""
    P = PLANT_STATE
    n_valves = u_play.shape[0]
    U = P.u1_eff_pct
    q, qdot, p1, p2, ps = x[P.q_rad], x[P.qdot_rad_s], x[P.p1_pa], x[P.p2_pa], x[P.ps_pa]
    dps = valve_pressure_drops_at_(b, ps, p1, p2)
    qv[0] = true_flow_at(m, dev, seg_j, seg_i, 0, x[U], dps[0])
    qv[1] = true_flow_at(m, dev, seg_j, seg_i, 1, x[U + 1], dps[1])
    qv[2] = true_flow_at(m, dev, seg_j, seg_i, 2, x[U + 2], dps[2])
    qv[3] = true_flow_at(m, dev, seg_j, seg_i, 3, x[U + 3], dps[3])
    qv[4] = true_flow_at(m, dev, seg_j, seg_i, 4, x[U + 4], dps[4])
    q1, q2 = chamber_flows(qv)
    leak = rig.leakage_m3_s_pa * (p1 - p2)
    k_r = rig.relief_conductance_m3_s_pa
    r1 = relief_flow_m3_s(p1, rig.line_relief_pa, k_r)
    r2 = relief_flow_m3_s(p2, rig.line_relief_pa, k_r)
    _, dxdq, _, v1, v2 = kinematics_(b, q)
    friction_n = rig.coulomb_friction_n * math.tanh(dxdq * qdot / rig.friction_velocity_m_s)
    torque = disturbance_torque_nm(loads, t_s) - dxdq * friction_n
    n1, n2 = chamber_net_flows_(
        b,
        dxdq,
        qdot,
        q1 + loads.q1_offset_m3_s - leak - r1,
        q2 + loads.q2_offset_m3_s - leak + r2,
    )
    dx[P.q_rad] = qdot
    dx[P.qdot_rad_s] = boom_acceleration_(b, loads.payload_kg, q, qdot, dxdq, p1, p2, torque)
    dx[P.p1_pa], dx[P.void1_m3] = chamber_rates(rig, b.beta_e_pa, p1, x[P.void1_m3], v1, n1)
    dx[P.p2_pa], dx[P.void2_m3] = chamber_rates(rig, b.beta_e_pa, p2, x[P.void2_m3], v2, n2)
    # supply line: the compensator's proportional band below P_s; the check valve keeps the
    # pump's delivery >= 0; what the valves return raises ps until the relief opens
    q_pump = rig.pump_max_flow_m3_s * min(
        max((b.p_supply_pa - ps) / rig.compensator_band_pa, 0.0), 1.0
    )
    q_out = qv[1] + qv[3] + relief_flow_m3_s(ps, rig.relief_pa, k_r)
    beta_s = air_bulk_modulus_pa(b.beta_e_pa, ps, rig.air_fraction)
    dx[P.ps_pa] = beta_s / rig.supply_volume_m3 * (q_pump - q_out)
    aux[AUX.pump_flow_m3_s] = q_pump
    aux[AUX.pump_power_w] = ps * q_pump
    for i in range(n_valves):
        tau = dev.lag_s[i]
        dx[P.u1_eff_pct + i] = (u_play[i] - x[P.u1_eff_pct + i]) / tau if tau > 0.0 else 0.0


@inlined_kernel
def plant_derivative(
    loads: PlantLoads,
    rig: RigSetup,
    b: Any,
    m: MapBank,
    dev: Any,
    u_play: FloatArray,
    seg_j: IntArray,
    seg_w: FloatArray,
    kc: FloatArray,
    seg_i: IntArray,
    t_s: float,
    x: FloatArray,
    dx: FloatArray,
    qv: FloatArray,
    aux: FloatArray,
) -> None:
    """ẋ of the plant at (t, x) with the valves' held commands; the valve flows go to ``qv``.

    True valve flows at the pressure drops (docs/model/valves.md), chamber flows of eq. (3)
    plus the flow offsets, eq. (1)-(2) (:func:`~progvalve.boom.boom_derivative`). ``b`` is the
    true boom's record, ``m`` the catalogue maps of the true valves and ``dev`` their
    deviations. On the rig profile, :func:`rig_plant_derivative`.
    """
    if rig.on:
        rig_plant_derivative(
            loads, rig, b, m, dev, u_play, seg_j, seg_w, kc, seg_i, t_s, x, dx, qv, aux
        )
        return
    P = PLANT_STATE
    dps = valve_pressure_drops_(b, x[P.p1_pa], x[P.p2_pa])
    qv[0] = true_flow(m, dev, seg_j, kc, seg_i, 0, dps[0])
    qv[1] = true_flow(m, dev, seg_j, kc, seg_i, 1, dps[1])
    qv[2] = true_flow(m, dev, seg_j, kc, seg_i, 2, dps[2])
    qv[3] = true_flow(m, dev, seg_j, kc, seg_i, 3, dps[3])
    qv[4] = true_flow(m, dev, seg_j, kc, seg_i, 4, dps[4])
    q1, q2 = chamber_flows(qv)
    d = boom_derivative(
        b,
        loads.payload_kg,
        x[P.q_rad],
        x[P.qdot_rad_s],
        x[P.p1_pa],
        x[P.p2_pa],
        q1 + loads.q1_offset_m3_s,
        q2 + loads.q2_offset_m3_s,
        disturbance_torque_nm(loads, t_s),
    )
    dx[P.q_rad] = d[0]
    dx[P.qdot_rad_s] = d[1]
    dx[P.p1_pa] = d[2]
    dx[P.p2_pa] = d[3]


@kernel
def apply_constraints(q_min_rad: float, q_max_rad: float, x: FloatArray) -> None:
    """Hard end stops at s = 0 and s = L_s and the cavitation clamp (docs/model/boom.md); on
    the rig's longer state also the supply pressure >= 0 and void volumes >= 0."""
    P = PLANT_STATE
    if x[P.q_rad] < q_min_rad:
        x[P.q_rad] = q_min_rad
        x[P.qdot_rad_s] = max(x[P.qdot_rad_s], 0.0)
    elif x[P.q_rad] > q_max_rad:
        x[P.q_rad] = q_max_rad
        x[P.qdot_rad_s] = min(x[P.qdot_rad_s], 0.0)
    x[P.p1_pa] = max(x[P.p1_pa], 0.0)
    x[P.p2_pa] = max(x[P.p2_pa], 0.0)
    if x.shape[0] > N_IDEAL_STATES:
        x[P.ps_pa] = max(x[P.ps_pa], 0.0)
        x[P.void1_m3] = max(x[P.void1_m3], 0.0)
        x[P.void2_m3] = max(x[P.void2_m3], 0.0)


@kernel
def hold_interval(
    loads: PlantLoads,
    rig: RigSetup,
    b: Any,
    m: MapBank,
    dev: Any,
    u_play: FloatArray,
    seg_j: IntArray,
    seg_w: FloatArray,
    kc: FloatArray,
    seg_i: IntArray,
    q_min_rad: float,
    q_max_rad: float,
    dt_s: float,
    substeps: int,
    t_s: float,
    x: FloatArray,
    k: FloatArray,
    qv: FloatArray,
    qv_log: FloatArray,
    aux: FloatArray,
    aux_log: FloatArray,
    totals: FloatArray,
) -> None:
    """RK4 over one controller sample with the commands held, as ``plant_substeps`` steps.

    Each classic RK4 step is followed by the constraints; the supplied volume and energy are
    integrated by the trapezoidal rule over each step (into ``totals``). ``k`` is scratch:
    rows 0-3 the stage derivatives, row 4 the stage state. The valve flows of the first stage
    (the sample's own flows, for the log) go to ``qv_log``, and on the rig its pump flow to
    ``aux_log``. The energy is the supply's: P_s times the valves' supply flow on the ideal
    profile (an ideal source, which also takes flow back), the pump's delivery p_s·Q_pump >= 0
    on the rig (docs/model/rig.md, §Supply).
    """
    h = dt_s / substeps
    half_h = 0.5 * h
    h6 = h / 6.0
    n = x.shape[0]
    xs = k[4]
    for j in range(substeps):
        ts = t_s + j * h
        qa2 = qa4 = pw0 = qp0 = 0.0
        for st in range(4):  # the four stages of classic RK4
            src = x
            if st > 0:
                step = h if st == 3 else half_h
                for i in range(n):
                    xs[i] = x[i] + step * k[st - 1, i]
                src = xs
            tt = ts if st == 0 else (ts + h if st == 3 else ts + half_h)
            plant_derivative(
                loads, rig, b, m, dev, u_play, seg_j, seg_w, kc, seg_i, tt, src, k[st], qv, aux
            )
            if st == 0:
                qa2, qa4 = qv[1], qv[3]
                pw0, qp0 = aux[AUX.pump_power_w], aux[AUX.pump_flow_m3_s]
                if j == 0:
                    for i in range(5):
                        qv_log[i] = qv[i]
                    for i in range(aux.shape[0]):
                        aux_log[i] = aux[i]
        for i in range(n):
            x[i] = x[i] + h6 * (k[0, i] + 2.0 * k[1, i] + 2.0 * k[2, i] + k[3, i])
        apply_constraints(q_min_rad, q_max_rad, x)
        # supply flow by the trapezoidal rule over the step
        if rig.on:
            totals[TOTALS.pump_volume_m3] += 0.5 * (qp0 + aux[AUX.pump_flow_m3_s]) * h
            totals[TOTALS.energy_j] += 0.5 * (pw0 + aux[AUX.pump_power_w]) * h
        else:
            qs = 0.5 * (qa2 + qa4 + qv[1] + qv[3])
            totals[TOTALS.pump_volume_m3] += qs * h
            totals[TOTALS.energy_j] += b.p_supply_pa * qs * h


@kernel
def command_valves(
    rig: RigSetup,
    m: MapBank,
    dev: Any,
    u_pct: FloatArray,
    u_play: FloatArray,
    u_eff: FloatArray,
    seg_j: IntArray,
    seg_w: FloatArray,
    kc: FloatArray,
    x: FloatArray,
    dt_s: float,
) -> None:
    """The valves take the commands ``u_pct`` that hold over the next ``dt_s``.

    On the rig the play acts per sample and the lag is a plant state
    (:func:`rig_plant_derivative`), so a valve without lag opens at once; on the ideal profile
    play and held lag give the held openings ``u_eff`` and their map segments
    (:func:`~progvalve.valves.apply_commands`, :func:`~progvalve.valves.hold_segments`).
    """
    if rig.on:
        apply_play(dev, u_pct, u_play)
        for i in range(u_play.shape[0]):
            if dev.lag_s[i] <= 0.0:
                x[PLANT_STATE.u1_eff_pct + i] = u_play[i]
    else:
        apply_commands(dev, u_pct, u_play, u_eff, dt_s)
        hold_segments(m, dev, u_eff, seg_j, seg_w, kc)


# -- kernels: the sampled loop --------------------------------------------------------------


@kernel
def measure(
    cfg: Any,
    sn: SensorSetup,
    noise: FloatArray,
    sens: FloatArray,
    delay_buf: FloatArray,
    seen: FloatArray,
    x: FloatArray,
    k: int,
) -> None:
    """What the controller receives at sample ``k`` into ``seen`` (docs/model/rig.md, §Sensors).

    Angle: plus noise, quantised to the encoder's step; velocity: the true q̇, or the measured
    angle differentiated and filtered; pressures: plus white noise, then a first-order filter;
    all of it ``delay_samples`` samples old. Every effect is off when its setting is 0.
    """
    P, S, V = PLANT_STATE, SENSOR_STATE, SEEN
    qm, qdm, p1m, p2m = x[P.q_rad], x[P.qdot_rad_s], x[P.p1_pa], x[P.p2_pa]
    if noise.shape[0] > 0:
        qm += cfg.sensor_noise_q_rad * noise[k, 0]
        p1m += (cfg.sensor_noise_p_pa + sn.p_noise_pa) * noise[k, 1]
        p2m += (cfg.sensor_noise_p_pa + sn.p_noise_pa) * noise[k, 2]
    if sn.q_resolution_rad > 0.0:
        qm = sn.q_resolution_rad * math.floor(qm / sn.q_resolution_rad + 0.5)
    if sens[S.started] == 0.0:
        sens[S.started] = 1.0
        sens[S.q_prev_rad] = qm
        sens[S.qdot_est_rad_s] = 0.0
        sens[S.p1_pa] = p1m
        sens[S.p2_pa] = p2m
    if sn.p_filter_alpha < 1.0:
        sens[S.p1_pa] += sn.p_filter_alpha * (p1m - sens[S.p1_pa])
        sens[S.p2_pa] += sn.p_filter_alpha * (p2m - sens[S.p2_pa])
        p1m, p2m = sens[S.p1_pa], sens[S.p2_pa]
    if sn.velocity_filter_alpha > 0.0:
        raw = (qm - sens[S.q_prev_rad]) / cfg.dt_control_s
        sens[S.qdot_est_rad_s] += sn.velocity_filter_alpha * (raw - sens[S.qdot_est_rad_s])
        sens[S.q_prev_rad] = qm
        qdm = sens[S.qdot_est_rad_s]
    n_buf = delay_buf.shape[0]
    row = k % n_buf
    delay_buf[row, V.q_rad] = qm
    delay_buf[row, V.qdot_rad_s] = qdm
    delay_buf[row, V.p1_pa] = p1m
    delay_buf[row, V.p2_pa] = p2m
    src = (k - sn.delay_samples if k >= sn.delay_samples else 0) % n_buf
    for i in range(seen.shape[0]):
        seen[i] = delay_buf[src, i]


@inlined_kernel
def control_sample(
    cfg: Any,
    sn: SensorSetup,
    arc: Any,
    b: Any,
    cm: MapBank,
    noise: FloatArray,
    cs: FloatArray,
    ms: FloatArray,
    gain: FloatArray,
    sens: FloatArray,
    delay_buf: FloatArray,
    seen: FloatArray,
    out: FloatArray,
    x: FloatArray,
    k: int,
    t_s: float,
    qd: float,
    qd_dot: float,
    qd_ddot: float,
    qd_dddot: float,
) -> bool:
    """Measure, run the controller, check its output; True when every output is finite.

    ``cm`` are the maps the controller believes; ``cs``, ``ms`` its memory, ``out`` its output;
    ``b`` the machine the controller believes; ``qd`` … ``qd_dddot`` the reference at ``t_s``
    (:func:`~progvalve.trajectory.reference_at`; :func:`measure` for the rest).
    """
    measure(cfg, sn, noise, sens, delay_buf, seen, x, k)
    V = SEEN
    qm, qdm, p1m, p2m = seen[V.q_rad], seen[V.qdot_rad_s], seen[V.p1_pa], seen[V.p2_pa]
    if cfg.controller == CONTROLLER.pid:
        pid_step(
            cfg.pid, cfg.adaptation.theta0, b, cm, cs, cfg.dt_control_s, qm, qdm, qd, qd_dot, out
        )
    else:
        arc_step(
            arc, b, cm, cs, ms, gain, t_s, qm, qdm, p1m, p2m, qd, qd_dot, qd_ddot, qd_dddot, out
        )
    ok = True
    for i in range(out.shape[0]):
        if not math.isfinite(out[i]):
            ok = False
    return ok


@inlined_kernel
def log_sample(
    b: Any,
    log: FloatArray,
    col: int,
    t_s: float,
    qd: float,
    x: FloatArray,
    out: FloatArray,
    qv: FloatArray,
    seen: FloatArray,
    u_eff: FloatArray,
    aux: FloatArray,
) -> None:
    """Write column ``col`` of the log from the state, the controller output and the flows.

    On the ideal profile (state of four) the supply pressure is the constant P_s, the valve
    openings ``u_eff`` and the pump flow the valves' supply flow; on the rig they are states
    and the pump's delivery ``aux``."""
    P, O, L = PLANT_STATE, CTRL_OUT, LOG
    q1, q2 = chamber_flows(qv)
    log[L.t_s, col] = t_s
    log[L.q_rad, col] = x[P.q_rad]
    log[L.qd_rad, col] = qd
    log[L.e_rad, col] = x[P.q_rad] - qd
    log[L.qdot_rad_s, col] = x[P.qdot_rad_s]
    log[L.p1_pa, col] = x[P.p1_pa]
    log[L.p2_pa, col] = x[P.p2_pa]
    log[L.pl_n, col] = x[P.p1_pa] * b.a1_m2 - x[P.p2_pa] * b.a2_m2
    for i in range(5):
        log[L.u1_pct + i, col] = out[O.u1_pct + i]
    log[L.q1_m3_s, col] = q1
    log[L.q2_m3_s, col] = q2
    log[L.mode, col] = out[O.mode]
    for i in range(4):
        log[L.theta1_hat + i, col] = out[O.theta1_hat + i]
    log[L.thetaq_hat, col] = out[O.thetaq_hat]
    log[L.z1, col] = out[O.z1]
    log[L.z2, col] = out[O.z2]
    log[L.z3, col] = out[O.z3]
    log[L.q_meas_rad, col] = seen[SEEN.q_rad]
    log[L.qdot_est_rad_s, col] = seen[SEEN.qdot_rad_s]
    log[L.p1_meas_pa, col] = seen[SEEN.p1_pa]
    log[L.p2_meas_pa, col] = seen[SEEN.p2_pa]
    if x.shape[0] > N_IDEAL_STATES:
        log[L.pump_flow_m3_s, col] = aux[AUX.pump_flow_m3_s]
        log[L.ps_pa, col] = x[P.ps_pa]
        for i in range(5):
            log[L.u1_eff_pct + i, col] = x[P.u1_eff_pct + i]
    else:
        log[L.pump_flow_m3_s, col] = qv[1] + qv[3]
        log[L.ps_pa, col] = b.p_supply_pa
        for i in range(5):
            log[L.u1_eff_pct + i, col] = u_eff[i]


@kernel
def run_samples(r: RunConstants, s: RunState, k_begin: int, k_end: int) -> tuple[int, int, int]:
    """Advance the run over samples ``k_begin … k_end − 1``; returns (status, sample, column).

    ``status`` is RUN_PAUSED (sample = ``k_end``, continue from there), RUN_DONE (the last
    sample was logged), RUN_NONFINITE_CONTROL (output ``column`` of :data:`CTRL_OUT` was not
    finite at ``sample``), RUN_NONFINITE_STATE (state ``column`` after ``sample``'s interval)
    or RUN_DIVERGED (a pressure beyond 10× supply after ``sample``'s interval).
    """
    cfg, loads, arc, b, m, cm, dev = r.cfg, r.loads, r.arc, r.boom, r.plant_maps, r.ctrl_maps, r.dev
    bp, rig, sn = r.plant_boom, r.rig, r.sensors
    traj, noise, n, q_min, q_max = r.traj, r.noise, r.n_samples, r.q_min_rad, r.q_max_rad
    x, totals, cs, ms, out = s.x, s.totals, s.cs, s.ms, s.out
    u_play, u_eff, seg_j, seg_w, gain = s.u_play, s.u_eff, s.seg_j, s.seg_w, s.gain
    seg_i, kc = s.seg_i, s.kc
    qv, qv_log, dx, stages, log = s.qv, s.qv_log, s.dx, s.stages, s.log
    sens, delay_buf, seen, aux, aux_log = s.sens, s.delay_buf, s.seen, s.aux, s.aux_log
    P = PLANT_STATE
    dt = cfg.dt_control_s
    substeps = cfg.plant_substeps
    u = out[CTRL_OUT.u1_pct : CTRL_OUT.u5_pct + 1]
    x_log = stages[5]
    for k in range(k_begin, k_end):
        t = k * dt
        totals[TOTALS.k] = k
        totals[TOTALS.phase] = PHASE_CONTROL
        # the reference once per sample: for the controller and for the log
        qd, qd_dot, qd_ddot, qd_dddot = reference_at(traj, t)
        if not control_sample(
            cfg,
            sn,
            arc,
            b,
            cm,
            noise,
            cs,
            ms,
            gain,
            sens,
            delay_buf,
            seen,
            out,
            x,
            k,
            t,
            qd,
            qd_dot,
            qd_ddot,
            qd_dddot,
        ):
            for i in range(out.shape[0]):
                if not math.isfinite(out[i]):
                    return RUN_NONFINITE_CONTROL, k, i
        totals[TOTALS.phase] = PHASE_PLANT
        command_valves(rig, m, dev, u, u_play, u_eff, seg_j, seg_w, kc, x, dt)
        col = int(totals[TOTALS.i_log])
        if k == n:
            # the last sample is logged, not integrated
            plant_derivative(
                loads, rig, bp, m, dev, u_play, seg_j, seg_w, kc, seg_i, t, x, dx, qv_log, aux_log
            )
            if k % cfg.log_every == 0:
                log_sample(bp, log, col, t, qd, x, out, qv_log, seen, u_eff, aux_log)
                totals[TOTALS.i_log] = col + 1
            return RUN_DONE, k, 0
        for i in range(x.shape[0]):
            x_log[i] = x[i]
        hold_interval(
            loads,
            rig,
            bp,
            m,
            dev,
            u_play,
            seg_j,
            seg_w,
            kc,
            seg_i,
            q_min,
            q_max,
            dt,
            substeps,
            t,
            x,
            stages,
            qv,
            qv_log,
            aux,
            aux_log,
            totals,
        )
        if k % cfg.log_every == 0:
            # the log shows the state at the sample, before its interval
            log_sample(bp, log, col, t, qd, x_log, out, qv_log, seen, u_eff, aux_log)
            totals[TOTALS.i_log] = col + 1
        for i in range(x.shape[0]):
            if not math.isfinite(x[i]):
                return RUN_NONFINITE_STATE, k, i
        if x[P.p1_pa] > 10.0 * b.p_supply_pa or x[P.p2_pa] > 10.0 * b.p_supply_pa:
            return RUN_DIVERGED, k, 0
    return RUN_PAUSED, k_end, 0


# -- kernels: the true parameters ----------------------------------------------------------

RESIDUAL = index(("torque_nm", "head_m3_s", "rod_m3_s"), "ModelResidualColumns")
"""Rows of :func:`model_residuals`' output: what the true plant has beyond the controller's
model, as a torque and as the head and rod chamber flows."""


@kernel
def model_residuals(
    r: RunConstants,
    s: RunState,
    loads: PlantLoads,
    col0: int,
    res: FloatArray,
) -> None:
    """Per logged column ``col0 + j``: what the true plant has beyond the controller's model.

    The plant's derivative at the logged true state and commands, against the controller's
    model of eq. (15) with the nominal parameters (docs/model/rig.md, §True parameters):
    ``res[RESIDUAL.torque_nm, j]`` is τ_r = J q̈ − J_n q̈_n + (J_c,true − J_c) g l_g/l_e² (J, q̈
    the plant's inertia and acceleration, J_n, q̈_n the nominal machine's with the payload),
    ``res[RESIDUAL.head_m3_s, j]`` and
    ``res[RESIDUAL.rod_m3_s, j]`` the θ3 and θ4 that close the two pressure equations with the
    catalogue map's flows at the commands (eq. 4-5).

    The derivative is the first RK4 stage of :func:`hold_interval`: :func:`plant_derivative`
    with ``loads`` at that state. The log holds no void volumes: the state is rebuilt with
    none. ``s`` is a finished run's state, whose scratch vectors are used.
    """
    P, L, R = PLANT_STATE, LOG, RESIDUAL
    b, bp, log = r.boom, r.plant_boom, s.log
    x, k, u_eff, qm = s.stages[5], s.stages, s.u_eff, s.qv_log
    dxdt = k[0]
    m_kg = loads.payload_kg
    j_true = inertia_kg_m2(bp, m_kg)
    j_nom = inertia_kg_m2(b, m_kg)
    dj = bp.j_c_kg_m2 - b.j_c_kg_m2
    for j in range(res.shape[1]):
        c = col0 + j
        for i in range(x.shape[0]):
            x[i] = 0.0
        q, qdot = log[L.q_rad, c], log[L.qdot_rad_s, c]
        p1, p2 = log[L.p1_pa, c], log[L.p2_pa, c]
        x[P.q_rad], x[P.qdot_rad_s], x[P.p1_pa], x[P.p2_pa] = q, qdot, p1, p2
        if x.shape[0] > N_IDEAL_STATES:
            x[P.ps_pa] = log[L.ps_pa, c]
            for i in range(N_VALVES):
                x[P.u1_eff_pct + i] = log[L.u1_eff_pct + i, c]
        else:
            for i in range(N_VALVES):
                u_eff[i] = log[L.u1_eff_pct + i, c]
            hold_segments(r.plant_maps, r.dev, u_eff, s.seg_j, s.seg_w, s.kc)
        plant_derivative(
            loads,
            r.rig,
            bp,
            r.plant_maps,
            r.dev,
            s.u_play,
            s.seg_j,
            s.seg_w,
            s.kc,
            s.seg_i,
            log[L.t_s, c],
            x,
            dxdt,
            s.qv,
            s.aux,
        )
        # the motion model, eq. (15) first line, with θ1 = J_c/J
        _, jp, _, v1, v2 = kinematics_(b, q)
        qddot_nom = boom_acceleration_(b, m_kg, q, qdot, jp, p1, p2, loads.torque_nm)
        w = G_M_S2 * payload_arm_m_(b, q) / b.l_e_m**2
        res[R.torque_nm, j] = j_true * dxdt[P.qdot_rad_s] - j_nom * qddot_nom + dj * w
        # the pressure equations, eq. (15), with Q1M, Q2M of eq. (4)-(5)
        dps = valve_pressure_drops_(b, p1, p2)
        for i in range(N_VALVES):
            u = log[L.u1_pct + i, c]
            qm[i] = flow(r.ctrl_maps, i, dps[i], u) if u > 0.0 else 0.0
        q1m, q2m = chamber_flows(qm)
        xdot = jp * qdot
        res[R.head_m3_s, j] = v1 / b.beta_e_pa * dxdt[P.p1_pa] + b.a1_m2 * xdot - q1m
        res[R.rod_m3_s, j] = -v2 / b.beta_e_pa * dxdt[P.p2_pa] + b.a2_m2 * xdot - q2m


# -- setup and driver -----------------------------------------------------------------------


THETA_KEYS = ("theta1", "theta2", "theta3", "theta4", "thetaq")
"""The keys of ``metrics["theta_true"]``: θ1 … θ4 of eq. (15) and the regulator's θ_Q."""


def true_theta(boom: BoomParams, cfg: RunConfig) -> dict[str, float | None]:
    """The true θ that the config alone fixes, before the run; None where it depends on the
    motion (docs/model/rig.md, §True parameters).

    θ1 = J_c/J with the plant's inertia J = J_c,true + m_L l_e². On the ideal profile the
    plant is the controller's model, so θ2 = T_n/J, and with every true valve equal to the
    catalogue map (no gain error, shift, hysteresis or lag) θ3 = θ4 = θ_Q are the constant flow
    offsets ``flow_offset_lpm``. Everything else is known only from the run
    (:func:`run_true_theta`).
    """
    plant = (cfg.plant.true_boom or TrueBoom()).apply(boom) if cfg.profile == "rig" else boom
    inertia = float(inertia_kg_m2(plant.record, cfg.payload_kg))
    out: dict[str, float | None] = dict.fromkeys(THETA_KEYS)
    out["theta1"] = boom.j_c_kg_m2 / inertia
    if cfg.profile == "ideal":
        out["theta2"] = cfg.disturbance_nm / inertia
        exact = all(
            v.gain_error == 0.0
            and v.deadband_shift_pct == 0.0
            and v.hysteresis_pct == 0.0
            and v.lag_s == 0.0
            for v in cfg.effective_valves()
        )
        if exact:
            out["theta3"] = cfg.flow_offset_lpm[0] * M3_S_PER_LPM
            out["theta4"] = out["thetaq"] = cfg.flow_offset_lpm[1] * M3_S_PER_LPM
    return out


def _last_window(t_s: FloatArray, mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """``mask`` within the last :data:`~progvalve.metrics.FINAL_WINDOW_S` of its samples."""
    if not mask.any():
        return mask
    t_last = t_s[mask][-1]
    out: NDArray[np.bool_] = mask & (t_s >= t_last - FINAL_WINDOW_S)
    return out


def _mean_or_none(values: FloatArray) -> float | None:
    if values.size == 0:
        return None
    v = float(np.mean(values))
    return v if math.isfinite(v) else None


def run_true_theta(
    consts: RunConstants, state: RunState, compiled: bool = True
) -> dict[str, float | None]:
    """``metrics["theta_true"]`` of a run from its log (docs/model/rig.md, §True parameters).

    θ1 = J_c/J (the nominal J_c, the plant's J). θ2 = (T_n + τ_r)/J, θ3 and θ4 are means,
    over the last 0.5 s of the samples in which the valve level ran (mode ≠ HOLD; all samples
    if it never did), of the values that close the controller's model at each sample
    (:func:`model_residuals`, τ_r the mean torque); θ_Q the same as θ4 over the samples in
    which the off-side regulator ran (also ≠ HSRE). A chamber at vapour pressure
    has no pressure equation to close: its samples are left out of θ3 (head) or θ4 and θ_Q
    (rod); a θ with no sample left, or not finite, is None.
    """
    b, bp, loads = consts.boom, consts.plant_boom, consts.loads
    inertia = float(inertia_kg_m2(bp, loads.payload_kg))
    out: dict[str, float | None] = dict.fromkeys(THETA_KEYS)
    out["theta1"] = float(b.j_c_kg_m2) / inertia
    n = int(state.totals[TOTALS.i_log])
    if n == 0:
        return out
    t, mode = state.log[LOG.t_s, :n], state.log[LOG.mode, :n]
    ran = mode != HOLD
    if not ran.any():
        ran = np.ones(n, dtype=bool)
    motion = _last_window(t, ran)
    regulated = _last_window(t, ran & (mode != HSRE))
    cols = np.flatnonzero(motion | regulated)
    c0, c1 = int(cols[0]), int(cols[-1]) + 1
    res = np.zeros((len(RESIDUAL), c1 - c0))
    step = model_residuals if compiled else python_version(model_residuals)
    slow = loads._replace(torque_amp_nm=0.0)  # the fast part Δ of eq. (6) is not θ2's
    try:
        with np.errstate(all="ignore"):
            step(consts, state, slow, c0, res)
    except ARITHMETIC_ERRORS:
        return out
    head_liquid = state.log[LOG.p1_pa, c0:c1] > P_VAPOUR_PA
    rod_liquid = state.log[LOG.p2_pa, c0:c1] > P_VAPOUR_PA
    motion, regulated = motion[c0:c1], regulated[c0:c1]
    torque = _mean_or_none(res[RESIDUAL.torque_nm, motion])
    if torque is not None:
        theta2 = (loads.torque_nm + torque) / inertia
        out["theta2"] = theta2 if math.isfinite(theta2) else None
    out["theta3"] = _mean_or_none(res[RESIDUAL.head_m3_s, motion & head_liquid])
    out["theta4"] = _mean_or_none(res[RESIDUAL.rod_m3_s, motion & rod_liquid])
    out["thetaq"] = _mean_or_none(res[RESIDUAL.rod_m3_s, regulated & rod_liquid])
    return out


def initial_state(boom: BoomParams, cfg: RunConfig, q0_rad: float) -> tuple[float, ...]:
    """At rest at q0, P2 = P0 and P1 balancing gravity and the constant disturbance."""
    b = boom.record
    dxdq = float(kinematics_(b, q0_rad)[1])
    torque = (
        float(arm_gravity_nm_(b, q0_rad))
        + cfg.payload_kg * G_M_S2 * float(payload_arm_m_(b, q0_rad))
        - cfg.disturbance_nm
    )
    p_l = torque / dxdq
    p2 = boom.p0_pa
    p1 = max((p_l + p2 * boom.a2_m2) / boom.a1_m2, 0.0)
    return (q0_rad, 0.0, p1, p2)


def prepare_run(
    cfg: RunConfig,
    boom: BoomParams,
    valve_maps: tuple[FlowMap, ...],
    controller_maps: tuple[FlowMap, ...] | None = None,
    reference: TrajectoryTable | None = None,
) -> tuple[RunConstants, RunState]:
    """The records and vectors of one run at t = 0 (``cfg`` validated against ``boom``)."""
    table = Trajectory(cfg.trajectory).table if reference is None else reference
    n = round(cfg.duration_s / cfg.dt_control_s)
    q_min, q_max = boom.q_min_rad, boom.q_max_rad
    rig = RigSetup.from_config(cfg, boom)
    sensors = SensorSetup.from_config(cfg)
    plant_boom = cfg.plant.true_boom or TrueBoom()
    true_boom = plant_boom.apply(boom) if rig.on else boom
    if cfg.sensor_noise_q_rad > 0.0 or cfg.sensor_noise_p_pa > 0.0 or sensors.p_noise_pa > 0.0:
        noise = sensor_noise(cfg.seed, n)
    else:
        noise = np.zeros((0, 3))
    plant_maps = map_bank(valve_maps)
    ctrl = map_bank(controller_maps) if controller_maps is not None else plant_maps
    consts = RunConstants(
        cfg=_config_record(cfg),
        loads=PlantLoads.from_config(cfg),
        arc=_arc_record(cfg, boom),
        boom=boom.record,
        plant_boom=true_boom.record,
        rig=rig,
        sensors=sensors,
        plant_maps=plant_maps,
        ctrl_maps=ctrl,
        dev=to_array_record(ValveDeviation, cfg.effective_valves()),
        traj=table,
        noise=noise,
        n_samples=n,
        q_min_rad=q_min,
        q_max_rad=q_max,
    )
    qd0 = float(reference_at(table, 0.0)[0])
    q0 = min(max(qd0 + cfg.q0_offset_rad, q_min), q_max)
    n_x = len(PLANT_STATE) if rig.on else N_IDEAL_STATES
    x0 = np.zeros(n_x)
    x0[:N_IDEAL_STATES] = initial_state(true_boom, cfg, q0)
    if rig.on:
        x0[PLANT_STATE.ps_pa] = boom.p_supply_pa
    state = RunState(
        x=x0,
        totals=np.zeros(len(TOTALS)),
        cs=new_controller_state(boom, cfg),
        ms=new_mode_state(),
        out=np.zeros(len(CTRL_OUT)),
        u_play=np.zeros(N_VALVES),
        u_eff=np.zeros(N_VALVES),
        seg_j=np.full(N_VALVES, -1, dtype=np.int64),
        seg_w=np.zeros(N_VALVES),
        seg_i=np.zeros(N_VALVES, dtype=np.int64),
        kc=np.zeros((N_VALVES, int(plant_maps.n_dp.max()))),
        gain=np.ones(N_VALVES),
        qv=np.zeros(N_VALVES),
        qv_log=np.zeros(N_VALVES),
        dx=np.zeros(n_x),
        stages=np.zeros((6, n_x)),
        sens=np.zeros(len(SENSOR_STATE)),
        delay_buf=np.zeros((sensors.delay_samples + 1, len(SEEN))),
        seen=np.zeros(len(SEEN)),
        aux=np.zeros(len(AUX)),
        aux_log=np.zeros(len(AUX)),
        log=np.empty((len(SERIES_NAMES), n // cfg.log_every + 1)),
    )
    return consts, state


@functools.lru_cache(maxsize=4)
def sensor_noise(seed: int, n: int) -> FloatArray:
    """Standard-normal sensor noise of a run of ``n`` samples, (n + 1, 3): q, P1, P2 per sample.

    Drawn from ``seed`` once and kept for the last few (seed, n): runs that differ only in
    the controller or the plant (a sweep, a tuning, fig3) share the same noise. The kernels
    read it and never write it (:class:`RunConstants`).
    """
    rng = np.random.default_rng(seed)
    out: FloatArray = rng.standard_normal(3 * (n + 1)).reshape(n + 1, 3)
    return out


_RECORDS: dict[int, tuple[RunConfig, Any]] = {}


def _config_record(cfg: RunConfig) -> Any:
    """The config's record, kept for the last few configs (a run asks for it twice)."""
    hit = _RECORDS.get(id(cfg))
    if hit is not None and hit[0] is cfg:
        return hit[1]
    rec = to_record(cfg)
    if len(_RECORDS) > 16:
        _RECORDS.clear()
    _RECORDS[id(cfg)] = (cfg, rec)
    return rec


_ARC_RECORDS: dict[int, tuple[RunConfig, BoomParams, Any]] = {}


def _arc_record(cfg: RunConfig, boom: BoomParams) -> Any:
    """The :class:`~progvalve.arc.ARCSetup` record of ``cfg`` on ``boom``, kept for the last few
    configs (as :func:`_config_record`)."""
    hit = _ARC_RECORDS.get(id(cfg))
    if hit is not None and hit[0] is cfg and hit[1] == boom:
        return hit[2]
    rec = to_record(ARCSetup.from_config(boom, cfg))
    if len(_ARC_RECORDS) > 16:
        _ARC_RECORDS.clear()
    _ARC_RECORDS[id(cfg)] = (cfg, boom, rec)
    return rec


def simulate(
    config: RunConfig | Mapping[str, Any] | None = None,
    *,
    flowmap: FlowMap | None = None,
    valve_maps: tuple[FlowMap, ...] | None = None,
    boom: BoomParams | None = None,
    progress: ProgressFn | None = None,
    cancel: CancelFn | None = None,
    progress_every_s: float = 0.5,
    engine: Engine = "compiled",
    controller_maps: tuple[FlowMap, ...] | None = None,
    reference: TrajectoryTable | None = None,
) -> SimResult:
    """Run one simulation of the boom under ARC, DRC or PID.

    Parameters
    ----------
    config:
        A :class:`RunConfig` or a JSON-like dict of one; ``None`` = all defaults.
    flowmap:
        The catalogue map of all five valves (default: the shipped synthetic map).
    valve_maps:
        One catalogue map per valve, overriding ``flowmap`` (e.g. calibrated maps).
    boom:
        Machine parameters (default: the reference boom).
    progress, cancel:
        Hooks for a service: ``progress`` gets (fraction, latest values) every
        ``progress_every_s`` of simulated time and once at the end with the final values;
        ``cancel()`` returning True stops the run.
    engine:
        ``"compiled"`` (default) or ``"python"``: the same kernels compiled by numba or run
        by the interpreter, with the same results (:data:`ENGINES`).
    controller_maps:
        The maps the controller believes, one per valve (e.g. calibrated maps), when they
        differ from the catalogue maps the true valves are built on (default: the same).
    reference:
        A reference table that replaces ``config.trajectory`` (e.g. an excitation plan,
        :func:`progvalve.excitation.excitation_plan`; docs/model/trajectory.md).
    """
    if engine not in ENGINES:
        raise ConfigError("engine", f"must be one of {', '.join(ENGINES)}; got {engine!r}")
    cfg = config if isinstance(config, RunConfig) else RunConfig.from_dict(config or {})
    b = boom or BoomParams()
    cfg.validate(b.payload_max_kg)
    if valve_maps is None:
        fm = flowmap or load_default_flowmap()
        valve_maps = (fm,) * N_VALVES
    if len(valve_maps) != N_VALVES:
        raise ConfigError("valve_maps", f"need {N_VALVES} maps, got {len(valve_maps)}")
    if controller_maps is not None and len(controller_maps) != N_VALVES:
        raise ConfigError("controller_maps", f"need {N_VALVES} maps, got {len(controller_maps)}")
    kind = _ENGINE_ALIASES[engine]
    wall0 = time.perf_counter()
    consts, state = prepare_run(cfg, b, valve_maps, controller_maps, reference)
    step = run_samples if kind == "compiled" else python_version(run_samples)
    status, error = _drive(step, cfg, consts, state, progress, cancel, progress_every_s)
    i_log = int(state.totals[TOTALS.i_log])
    series = {name: state.log[c, :i_log] for c, name in enumerate(SERIES_NAMES)}
    metrics = compute_metrics(
        series,
        energy_j=float(state.totals[TOTALS.energy_j]),
        pump_volume_m3=float(state.totals[TOTALS.pump_volume_m3]),
    )
    metrics["theta_true"] = run_true_theta(consts, state, kind == "compiled")
    metrics["theta_bounds"] = ThetaBounds.from_config(b, cfg).to_dict()
    if cfg.controller != "pid" and cfg.adaptation.flow_errors == "per_valve":
        metrics["valve_gain_hat"] = [float(state.cs[CTRL_STATE.c1 + i]) for i in range(N_VALVES)]
    return SimResult(
        config=cfg,
        status=status,
        metrics=metrics,
        series=series,
        error=error,
        wall_s=time.perf_counter() - wall0,
        info={"engine": kind if COMPILED else "python"},
    )


def _drive(
    step: Callable[..., tuple[int, int, int]],
    cfg: RunConfig,
    consts: RunConstants,
    state: RunState,
    progress: ProgressFn | None,
    cancel: CancelFn | None,
    progress_every_s: float,
) -> tuple[Status, str | None]:
    """Run the kernel in chunks between the hooks' samples; returns (status, error).

    With hooks the run is cut after every sample k that is a multiple of
    ``round(progress_every_s / dt)``: there ``progress`` gets the latest logged values (when
    that sample was logged) and ``cancel()`` is asked. The state is carried from chunk to
    chunk, so the result does not depend on the chunking.
    """
    n, dt = consts.n_samples, cfg.dt_control_s
    every = max(1, round(progress_every_s / dt))
    hooks = progress is not None or cancel is not None
    last_reported = -1
    k = k_last = 0
    status: Status = "done"
    error: str | None = None
    while True:
        k_end = min(-(-k // every) * every + 1, n + 1) if hooks else n + 1
        try:
            with np.errstate(all="ignore"):  # uncompiled, numpy scalars: inf and NaN as compiled
                code, k_stop, column = step(consts, state, k, k_end)
        except ARITHMETIC_ERRORS as exc:
            # only uncompiled: Python raises where compiled code gives inf or NaN
            k_last = int(state.totals[TOTALS.k])
            where = "controller" if state.totals[TOTALS.phase] == PHASE_CONTROL else "plant"
            status = "failed"
            error = (
                f"{where} became non-finite at t = {k_last * dt:.4f} s "
                f"({type(exc).__name__}: {exc})"
            )
            break
        k_last = k_end - 1 if code == RUN_PAUSED else k_stop
        i_log = int(state.totals[TOTALS.i_log])
        if (
            progress is not None
            and k_last % cfg.log_every == 0
            and (k_last // cfg.log_every) % every == 0
            and code in (RUN_PAUSED, RUN_DONE)
        ):
            progress(k_last / n, _row(state, i_log - 1))
            last_reported = i_log - 1
        if code == RUN_DONE:
            break
        if code == RUN_NONFINITE_CONTROL:
            status = "failed"
            error = (
                f"controller output {CTRL_OUT._fields[column]} became non-finite at "
                f"t = {k_last * dt:.4f} s (a division by zero or an overflow in the controller)"
            )
            break
        if code == RUN_NONFINITE_STATE:
            status = "failed"
            error = (
                f"state {PLANT_STATE._fields[column]} became non-finite at "
                f"t = {k_last * dt + dt:.4f} s"
            )
            break
        if code == RUN_DIVERGED:
            status = "failed"
            error = f"chamber pressure diverged beyond 10× supply at t = {k_last * dt + dt:.4f} s"
            break
        if cancel is not None and cancel():
            status, error = "cancelled", f"cancelled at t = {k_last * dt:.4f} s"
            break
        k = k_end
    i_log = int(state.totals[TOTALS.i_log])
    if progress is not None and i_log > 0 and last_reported != i_log - 1:
        progress(min(k_last / n, 1.0), _row(state, i_log - 1))
    return status, error


def _row(state: RunState, col: int) -> dict[str, float]:
    return {name: float(state.log[c, col]) for c, name in enumerate(SERIES_NAMES)}


def warm_up() -> float:
    """Compile the engine, or load it from the on-disk cache, by running 10 ms; returns wall s.

    Every controller kind is run once, so that no kernel is compiled later in a run.
    """
    t0 = time.perf_counter()
    for kind in ("arc", "pid"):
        simulate(RunConfig(controller=kind, duration_s=0.01))
    return time.perf_counter() - t0
