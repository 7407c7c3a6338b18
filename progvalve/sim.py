"""Simulation loop: sampled controller, fixed-step plant, log and metrics.

docs/model/simulation.md describes the loop.

The controller runs at 1/``dt_control_s`` (1 kHz by default) and holds its five commands
between samples (zero-order hold). The plant (:mod:`progvalve.plant`) is integrated with
``plant_substeps`` steps of ``plant_integrator`` per sample (classic RK4 or the Rosenbrock-W
method ROS2, :func:`~progvalve.plant.plant_step`). End stops
are hard: a state that steps past a stop is put back on it with the velocity into the stop
removed; pressures are clamped at 0 Pa (cavitation). A run whose state or controller output
goes non-finite stops and is reported as failed, naming it.

``profile: "rig"`` (docs/model/rig.md) integrates a longer plant state (supply pressure, valve
openings, cavitation voids) with friction, leakage, air, pump and reliefs
(:func:`~progvalve.plant.rig_plant_derivative`), and a plant whose parameters differ from the
controller's; the sensors (:func:`measure`) quantise, filter and delay what the controller
receives.

There is one engine: the kernels of :mod:`progvalve.flowmap`, :mod:`progvalve.boom`,
:mod:`progvalve.valves`, :mod:`progvalve.plant`, :mod:`progvalve.trajectory`,
:mod:`progvalve.modes`, :mod:`progvalve.arc` and :mod:`progvalve.pid`, driven by
:func:`run_samples` below. ``engine="compiled"`` (the default) runs it compiled by numba,
``engine="python"`` runs the very same functions in the interpreter
(:func:`progvalve.jit.python_version`): the readable, debuggable reference, two to three
orders of magnitude slower.

The plant state, the controller's memory and the log are float vectors whose columns are named
by generated indices (:data:`~progvalve.plant.PLANT_STATE`, :data:`~progvalve.arc.ARC_STATE`,
:data:`~progvalve.metrics.LOG`); a new plant state is one more name there and one more line in
:func:`~progvalve.plant.plant_derivative`.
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
    ArcMemory,
    ARCSetup,
    ThetaBounds,
    arc_step,
    new_arc_memory,
)
from progvalve.boom import (
    G_M_S2,
    BoomParams,
    arm_gravity_nm_,
    chamber_flows,
    kinematics_,
    payload_arm_m_,
)
from progvalve.config import ControllerKind, RunConfig, TrueBoom
from progvalve.errors import ConfigError
from progvalve.flowmap import FlowMap, MapBank, load_default_flowmap, map_bank
from progvalve.jit import COMPILED, inlined_kernel, kernel, python_version
from progvalve.metrics import LOG, SERIES_NAMES, compute_metrics
from progvalve.pid import PID_STATE, pid_step
from progvalve.plant import (
    AUX,
    N_IDEAL_STATES,
    PLANT_STATE,
    PlantSetup,
    Stages,
    ValveHold,
    command_valves,
    new_stages,
    new_valve_hold,
    plant_derivative,
    plant_setup,
    plant_step,
)
from progvalve.records import (
    array_record_type,
    codes,
    index,
    record_type,
    to_array_record,
    to_record,
)
from progvalve.trajectory import (
    Trajectory,
    TrajectoryTable,
    reference_and_standard_at,
    reference_at,
)
from progvalve.truetheta import ARITHMETIC_ERRORS, run_true_theta
from progvalve.valveid import VID_STATE
from progvalve.valves import N_VALVES, ValveDeviation
from progvalve.warmup import run_steps, wait_for_build

__all__ = [
    "CONTROLLER",
    "ENGINES",
    "LOG",
    "SERIES_NAMES",
    "TOTALS",
    "Engine",
    "RunConstants",
    "RunState",
    "SimResult",
    "checked_config",
    "prepare_run",
    "resolve_engine",
    "run_checked",
    "run_samples",
    "simulate",
    "warm_up",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

SENSOR_STATE = index(("started", "q_prev_rad", "qdot_est_rad_s", "p1_pa", "p2_pa"), "SensorCols")
"""The sensors' memory: the last measured angle, the velocity estimate and the filtered
pressures (docs/model/rig.md, §Sensors)."""
SEEN = index(("q_rad", "qdot_rad_s", "p1_pa", "p2_pa"), "SeenColumns")
"""What the controller receives at a sample (after the delay)."""
TOTALS = index(
    ("pump_volume_m3", "energy_j", "energy_rest_j", "i_log", "k", "phase"), "RunTotalsColumns"
)
"""What a run accumulates besides the state: supplied volume and energy (and the energy spent
while the reference rests), log rows written, and where it is: the sample k and the phase
(:data:`PHASE_CONTROL` or :data:`PHASE_PLANT`)."""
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
Engine = Literal["compiled", "python"]
ENGINES: tuple[Engine, ...] = ("compiled", "python")
"""``compiled`` (default): the kernels compiled by numba. ``python``: the same kernels run
uncompiled, the readable reference (:func:`resolve_engine` maps older names)."""
ENGINE_ALIASES: dict[str, Engine] = {"auto": "compiled", "fast": "compiled", "reference": "python"}
"""Older names of the engines, still accepted because stored batch and tuning requests use
them."""
ProgressFn = Callable[[float, Mapping[str, float]], None]
"""Called with (fraction done, latest logged values) about every ``progress_every_s``, and
once at the end with the final values."""
CancelFn = Callable[[], bool]
"""Returns True to stop the run."""


def resolve_engine(name: str, field: str = "engine") -> Engine:
    """The engine ``name`` names: ``compiled`` or ``python``, or one of their older names
    (:data:`ENGINE_ALIASES`); anything else raises :class:`ConfigError` naming ``field``."""
    for known_name in ENGINES:
        if name == known_name:
            return known_name
    if isinstance(name, str) and name in ENGINE_ALIASES:
        return ENGINE_ALIASES[name]
    known = ", ".join((*ENGINES, *ENGINE_ALIASES))
    raise ConfigError(field, f"must be one of {known}; got {name!r}")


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


class SensorMemory(NamedTuple):
    """The sensors' memory and what the controller receives (docs/model/rig.md, §Sensors)."""

    sens: FloatArray
    """:data:`SENSOR_STATE`."""
    delay_buf: FloatArray
    """(delay_samples + 1, 4): the last measurements, :data:`SEEN` columns."""
    seen: FloatArray
    """:data:`SEEN` at the current sample."""


class RunConstants(NamedTuple):
    """What one run's kernels read and never write."""

    cfg: Any
    """The :class:`RunConfig` record."""
    arc: Any
    """The :class:`~progvalve.arc.ARCSetup` record."""
    boom: Any
    """The :class:`BoomParams` record the controller uses."""
    plant: PlantSetup
    """The true machine, its valves and loads (:mod:`progvalve.plant`)."""
    sensors: SensorSetup
    ctrl_maps: MapBank
    """The maps the controller believes."""
    traj: TrajectoryTable
    noise: FloatArray
    """Standard-normal sensor noise, (n + 1, 3): q, P1, P2 per sample (or (0, 3))."""
    n_samples: int


class RunState(NamedTuple):
    """Everything a run carries from sample to sample (and from one kernel call to the next),
    plus scratch vectors allocated once per run."""

    x: FloatArray
    """Plant state, :data:`~progvalve.plant.PLANT_STATE`."""
    x_log: FloatArray
    """The plant state at the current sample, before its interval (what the log shows)."""
    totals: FloatArray
    """:data:`TOTALS`."""
    ctrl: ArcMemory
    """The ARC/DRC's memory (:mod:`progvalve.arc`)."""
    pid: FloatArray
    """The PID's memory, :data:`~progvalve.pid.PID_STATE`."""
    out: FloatArray
    """Latest controller output, :data:`~progvalve.arc.CTRL_OUT`."""
    hold: ValveHold
    """The valves over the current sample's hold."""
    st: Stages
    """The integrator's scratch."""
    qv_log: FloatArray
    aux_log: FloatArray
    """The valve flows and :data:`~progvalve.plant.AUX` at the sample (for the log)."""
    dx: FloatArray
    """Scratch of the last sample's plant derivative."""
    sensing: SensorMemory
    log: FloatArray
    """(len(SERIES_NAMES), n // log_every + 1)."""


# -- kernels: the sampled loop --------------------------------------------------------------


@inlined_kernel
def hold_interval(
    p: PlantSetup,
    hold: ValveHold,
    dt_s: float,
    t_s: float,
    x: FloatArray,
    st: Stages,
    qv_log: FloatArray,
    aux_log: FloatArray,
    totals: FloatArray,
    at_rest: bool,
) -> None:
    """The plant over one controller sample with the commands held: ``p.substeps`` steps.

    :func:`~progvalve.plant.plant_step` each, with ``p.integrator``; the supplied volume and
    energy are integrated by the trapezoidal rule over each step (into ``totals``), from its
    start and its end (RK4: its last stage). The valve flows at the sample's start (the
    sample's own flows, for the log) go to ``qv_log``, and on the rig its pump flow to
    ``aux_log``. The energy is the supply's: P_s times the valves' supply flow on the ideal
    profile (an ideal source, which also takes flow back), the pump's delivery p_s·Q_pump >= 0
    on the rig (docs/model/rig.md, §Supply). With ``at_rest`` (the reference rests over the
    sample) it is also added to the energy spent at rest.

    Inlined into the sample loop, its one call site there: a call would copy the plant's
    records and map tables (some 300 words of arguments) at every sample.
    """
    e0 = totals[TOTALS.energy_j]
    substeps = p.substeps
    h = dt_s / substeps
    half_h = 0.5 * h
    for j in range(substeps):
        ts = t_s + j * h
        plant_step(p, hold, ts, ts + half_h, ts + h, h, j == 0, j == substeps - 1, False, x, st)
        if j == 0:
            for i in range(qv_log.shape[0]):
                qv_log[i] = st.qv0[i]
            for i in range(aux_log.shape[0]):
                aux_log[i] = st.aux0[i]
        # supply flow by the trapezoidal rule over the step
        if p.rig.on:
            totals[TOTALS.pump_volume_m3] += 0.5 * (
                st.aux0[AUX.pump_flow_m3_s] + st.aux[AUX.pump_flow_m3_s]
            ) * h  # fmt: skip
            totals[TOTALS.energy_j] += 0.5 * (
                st.aux0[AUX.pump_power_w] + st.aux[AUX.pump_power_w]
            ) * h  # fmt: skip
        else:
            qs = 0.5 * (st.qv0[1] + st.qv0[3] + st.qv[1] + st.qv[3])
            totals[TOTALS.pump_volume_m3] += qs * h
            totals[TOTALS.energy_j] += p.boom.p_supply_pa * qs * h
    if at_rest:
        totals[TOTALS.energy_rest_j] += totals[TOTALS.energy_j] - e0


@kernel
def measure(
    cfg: Any, sn: SensorSetup, noise: FloatArray, mem: SensorMemory, x: FloatArray, k: int
) -> None:
    """What the controller receives at sample ``k`` into ``mem.seen`` (docs/model/rig.md,
    §Sensors).

    Angle: plus noise, quantised to the encoder's step; velocity: the true q̇, or the measured
    angle differentiated and filtered; pressures: plus white noise, then a first-order filter;
    all of it ``delay_samples`` samples old. Every effect is off when its setting is 0.
    """
    P, S, V = PLANT_STATE, SENSOR_STATE, SEEN
    sens, delay_buf, seen = mem.sens, mem.delay_buf, mem.seen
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
    r: RunConstants,
    s: RunState,
    k: int,
    t_s: float,
    ref: tuple[float, float, float, float],
    standard_now: bool,
) -> bool:
    """Measure, run the controller, check its output; True when every output is finite.

    ``ref`` is the reference (q_d, q̇_d, q̈_d, q⃛_d) at ``t_s`` and ``standard_now`` whether it
    asks for the standard modes there (:func:`~progvalve.trajectory.reference_and_standard_at`);
    the controller believes the machine
    ``r.boom`` and the maps ``r.ctrl_maps`` and writes its output to ``s.out``
    (:func:`measure` for what it receives).
    """
    cfg, b, cm, out = r.cfg, r.boom, r.ctrl_maps, s.out
    measure(cfg, r.sensors, r.noise, s.sensing, s.x, k)
    V, seen = SEEN, s.sensing.seen
    qm, qdm, p1m, p2m = seen[V.q_rad], seen[V.qdot_rad_s], seen[V.p1_pa], seen[V.p2_pa]
    meas = (qm, qdm, p1m, p2m)
    if cfg.controller == CONTROLLER.pid:
        pid_step(cfg.pid, cfg.adaptation.theta0, b, cm, s.pid, cfg.dt_control_s, meas, ref, out)
    else:
        t_ahead = t_s + cfg.task.preview_s
        ahead, standard_ahead = reference_and_standard_at(r.traj, t_ahead)
        # the reference's own choice of the standard modes, now or for the move ahead
        standard = standard_now or standard_ahead
        arc_step(r.arc, b, cm, s.ctrl, t_s, meas, ref, ahead, standard, out)
    ok = True
    for i in range(out.shape[0]):
        if not math.isfinite(out[i]):
            ok = False
    return ok


@inlined_kernel
def log_sample(b: Any, s: RunState, col: int, t_s: float, qd: float, x: FloatArray) -> None:
    """Write column ``col`` of the log from the plant state ``x`` and the sample's controller
    output, valve flows and measurements (``s``).

    On the ideal profile (state of four) the supply pressure is the constant P_s, the valve
    openings the held ``s.hold.u_eff`` and the pump flow the valves' supply flow; on the rig
    they are states and the pump's delivery ``s.aux_log``."""
    P, O, L = PLANT_STATE, CTRL_OUT, LOG
    log, out, qv, seen, aux = s.log, s.out, s.qv_log, s.sensing.seen, s.aux_log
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
    log[L.q1m_m3_s, col] = out[O.q1m_m3_s]
    log[L.q2m_m3_s, col] = out[O.q2m_m3_s]
    log[L.p_ld_n, col] = out[O.p_ld_n]
    for i in range(5):
        log[L.v1_gain_hat + i, col] = out[O.gain_hat_0 + i]
        log[L.v1_shift_hat_pct + i, col] = out[O.shift_hat_0 + i]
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
        u_eff = s.hold.u_eff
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
    cfg, p, n = r.cfg, r.plant, r.n_samples
    x, x_log, totals, out, hold = s.x, s.x_log, s.totals, s.out, s.hold
    P = PLANT_STATE
    dt = cfg.dt_control_s
    u = out[CTRL_OUT.u1_pct : CTRL_OUT.u5_pct + 1]
    p_max = 10.0 * r.boom.p_supply_pa
    for k in range(k_begin, k_end):
        t = k * dt
        totals[TOTALS.k] = k
        totals[TOTALS.phase] = PHASE_CONTROL
        # the reference once per sample: for the controller and for the log
        ref, standard_now = reference_and_standard_at(r.traj, t)
        if not control_sample(r, s, k, t, ref, standard_now):
            for i in range(out.shape[0]):
                if not math.isfinite(out[i]):
                    return RUN_NONFINITE_CONTROL, k, i
        totals[TOTALS.phase] = PHASE_PLANT
        command_valves(p, u, hold, x, dt)
        col = int(totals[TOTALS.i_log])
        if k == n:
            # the last sample is logged, not integrated
            plant_derivative(p, hold, t, x, s.dx, s.qv_log, s.aux_log, False)
            if k % cfg.log_every == 0:
                log_sample(p.boom, s, col, t, ref[0], x)
                totals[TOTALS.i_log] = col + 1
            return RUN_DONE, k, 0
        for i in range(x.shape[0]):
            x_log[i] = x[i]
        at_rest = abs(ref[1]) <= cfg.task.v_moving_rad_s
        hold_interval(p, hold, dt, t, x, s.st, s.qv_log, s.aux_log, totals, at_rest)
        if k % cfg.log_every == 0:
            # the log shows the state at the sample, before its interval
            log_sample(p.boom, s, col, t, ref[0], x_log)
            totals[TOTALS.i_log] = col + 1
        for i in range(x.shape[0]):
            if not math.isfinite(x[i]):
                return RUN_NONFINITE_STATE, k, i
        if x[P.p1_pa] > p_max or x[P.p2_pa] > p_max:
            return RUN_DIVERGED, k, 0
    return RUN_PAUSED, k_end, 0


# -- setup and driver -----------------------------------------------------------------------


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
    n = cfg.n_samples
    rig_on = cfg.profile == "rig"
    sensors = SensorSetup.from_config(cfg)
    true_boom = (cfg.plant.true_boom or TrueBoom()).apply(boom) if rig_on else boom
    if cfg.sensor_noise_q_rad > 0.0 or cfg.sensor_noise_p_pa > 0.0 or sensors.p_noise_pa > 0.0:
        noise = sensor_noise(cfg.seed, n)
    else:
        noise = np.zeros((0, 3))
    plant_maps = map_bank(valve_maps)
    ctrl = map_bank(controller_maps) if controller_maps is not None else plant_maps
    dev = to_array_record(ValveDeviation, cfg.effective_valves())
    consts = RunConstants(
        cfg=_config_record(cfg),
        arc=_arc_record(cfg, boom, controller_maps or valve_maps),
        boom=boom.record,
        plant=plant_setup(cfg, boom, true_boom, plant_maps, dev),
        sensors=sensors,
        ctrl_maps=ctrl,
        traj=table,
        noise=noise,
        n_samples=n,
    )
    qd0 = float(reference_at(table, 0.0)[0])
    q0 = min(max(qd0 + cfg.q0_offset_rad, boom.q_min_rad), boom.q_max_rad)
    n_x = len(PLANT_STATE) if rig_on else N_IDEAL_STATES
    x0 = np.zeros(n_x)
    x0[:N_IDEAL_STATES] = initial_state(true_boom, cfg, q0)
    if rig_on:
        x0[PLANT_STATE.ps_pa] = boom.p_supply_pa
    state = RunState(
        x=x0,
        x_log=np.zeros(n_x),
        totals=np.zeros(len(TOTALS)),
        ctrl=new_arc_memory(boom, cfg),
        pid=np.zeros(len(PID_STATE)),
        out=np.zeros(len(CTRL_OUT)),
        hold=new_valve_hold(plant_maps),
        st=new_stages(n_x),
        qv_log=np.zeros(N_VALVES),
        aux_log=np.zeros(len(AUX)),
        dx=np.zeros(n_x),
        sensing=SensorMemory(
            sens=np.zeros(len(SENSOR_STATE)),
            delay_buf=np.zeros((sensors.delay_samples + 1, len(SEEN))),
            seen=np.zeros(len(SEEN)),
        ),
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


_ARC_RECORDS: dict[int, tuple[RunConfig, BoomParams, tuple[FlowMap, ...], Any]] = {}


def _arc_record(cfg: RunConfig, boom: BoomParams, maps: tuple[FlowMap, ...]) -> Any:
    """The :class:`~progvalve.arc.ARCSetup` record of ``cfg`` on ``boom`` with the controller's
    ``maps``, kept for the last few configs (as :func:`_config_record`)."""
    hit = _ARC_RECORDS.get(id(cfg))
    if hit is not None and hit[0] is cfg and hit[1] == boom and hit[2] == maps:
        return hit[3]
    rec = to_record(ARCSetup.from_config(boom, cfg, maps))
    if len(_ARC_RECORDS) > 16:
        _ARC_RECORDS.clear()
    _ARC_RECORDS[id(cfg)] = (cfg, boom, maps, rec)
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
    engine: str = "compiled",
    controller_maps: tuple[FlowMap, ...] | None = None,
    reference: TrajectoryTable | None = None,
    hook_wall_s: float | None = None,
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
    hook_wall_s:
        With hooks, call them about every ``hook_wall_s`` of wall time instead, still at
        multiples of ``progress_every_s`` of simulated time (at least one apart): a fast run
        then stops for its hooks a few times, not hundreds (each stop costs the compiled
        engine tens of microseconds).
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
    b = boom or BoomParams()
    cfg = checked_config(config, b)
    return run_checked(
        cfg,
        b,
        flowmap=flowmap,
        valve_maps=valve_maps,
        progress=progress,
        cancel=cancel,
        progress_every_s=progress_every_s,
        engine=engine,
        controller_maps=controller_maps,
        reference=reference,
        hook_wall_s=hook_wall_s,
    )


def checked_config(config: RunConfig | Mapping[str, Any] | None, boom: BoomParams) -> RunConfig:
    """``config`` (a :class:`RunConfig`, a JSON-like dict of one, or ``None`` for the defaults)
    validated against ``boom``: the check of an entry point (:meth:`RunConfig.validate`)."""
    if isinstance(config, RunConfig):
        config.validate(boom)
        return config
    return RunConfig.from_dict(config or {}, boom)


def run_checked(
    cfg: RunConfig,
    boom: BoomParams,
    *,
    flowmap: FlowMap | None = None,
    valve_maps: tuple[FlowMap, ...] | None = None,
    progress: ProgressFn | None = None,
    cancel: CancelFn | None = None,
    progress_every_s: float = 0.5,
    engine: str = "compiled",
    controller_maps: tuple[FlowMap, ...] | None = None,
    reference: TrajectoryTable | None = None,
    hook_wall_s: float | None = None,
) -> SimResult:
    """:func:`simulate` of a config already validated against ``boom`` (:func:`checked_config`),
    as batches run the configs they checked when they were submitted."""
    kind = resolve_engine(engine)
    b = boom
    if valve_maps is None:
        fm = flowmap or load_default_flowmap()
        valve_maps = (fm,) * N_VALVES
    if len(valve_maps) != N_VALVES:
        raise ConfigError("valve_maps", f"need {N_VALVES} maps, got {len(valve_maps)}")
    if controller_maps is not None and len(controller_maps) != N_VALVES:
        raise ConfigError("controller_maps", f"need {N_VALVES} maps, got {len(controller_maps)}")
    wall0 = time.perf_counter()
    consts, state = prepare_run(cfg, b, valve_maps, controller_maps, reference)
    # compiled: uncompiled while the engine builds, the same results (progvalve.warmup)
    step = run_steps(run_samples, RUN_PAUSED) if kind == "compiled" else python_version(run_samples)
    status, error = _drive(
        step, cfg, consts, state, progress, cancel, progress_every_s, hook_wall_s
    )
    compiled = kind == "compiled" and getattr(step, "compiled", True)
    i_log = int(state.totals[TOTALS.i_log])
    series = {name: state.log[c, :i_log] for c, name in enumerate(SERIES_NAMES)}
    metrics = compute_metrics(
        series,
        energy_j=float(state.totals[TOTALS.energy_j]),
        pump_volume_m3=float(state.totals[TOTALS.pump_volume_m3]),
        energy_rest_j=float(state.totals[TOTALS.energy_rest_j]),
    )
    metrics["theta_true"] = run_true_theta(consts, state, i_log, compiled)
    metrics["theta_bounds"] = ThetaBounds.from_config(b, cfg).to_dict()
    if cfg.controller != "pid" and cfg.adaptation.flow_errors == "per_valve":
        metrics["valve_gain_hat"] = [float(g) - 1.0 for g in state.ctrl.belief.gain]
        metrics["valve_shift_hat_pct"] = [float(s) for s in state.ctrl.belief.shift]
        v = state.ctrl.vid.v
        metrics["valve_learnt_s"] = [float(v[VID_STATE.learnt_0 + i]) for i in range(N_VALVES)]
    return SimResult(
        config=cfg,
        status=status,
        metrics=metrics,
        series=series,
        error=error,
        wall_s=time.perf_counter() - wall0,
        info={"engine": getattr(step, "engine", kind) if COMPILED else "python"},
    )


def _drive(
    step: Callable[..., tuple[int, int, int]],
    cfg: RunConfig,
    consts: RunConstants,
    state: RunState,
    progress: ProgressFn | None,
    cancel: CancelFn | None,
    progress_every_s: float,
    hook_wall_s: float | None = None,
) -> tuple[Status, str | None]:
    """Run the kernel in chunks between the hooks' samples; returns (status, error).

    With hooks the run is cut after sample 0 and then after samples that are multiples of
    ``every = round(progress_every_s / dt)``: after each of them, or, with ``hook_wall_s``,
    after as many blocks of ``every`` samples as take about ``hook_wall_s`` of wall time at the
    pace of the last chunk. There ``progress`` gets the latest logged values (when a sample
    was logged since the last call) and ``cancel()`` is asked. The state is carried from
    chunk to chunk, so the result does not depend on the chunking.
    """
    n, dt = consts.n_samples, cfg.dt_control_s
    every = max(1, round(progress_every_s / dt))
    hooks = progress is not None or cancel is not None
    blocks = 1  # blocks of `every` samples in the next chunk
    last_reported = -1
    k = k_last = 0
    status: Status = "done"
    error: str | None = None
    while True:
        if not hooks:
            k_end = n + 1
        elif k == 0:
            k_end = 1
        else:
            k_end = min((-(-k // every) + blocks - 1) * every + 1, n + 1)
        wall0 = time.perf_counter()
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
        if progress is not None and i_log - 1 > last_reported and code in (RUN_PAUSED, RUN_DONE):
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
        if hook_wall_s is not None and k > 0:
            per_block = (time.perf_counter() - wall0) * every / (k_end - k)
            blocks = max(1, min(4 * blocks, int(hook_wall_s / max(per_block, 1e-9))))
        k = k_end
    i_log = int(state.totals[TOTALS.i_log])
    if progress is not None and i_log > 0 and last_reported != i_log - 1:
        progress(min(k_last / n, 1.0), _row(state, i_log - 1))
    return status, error


def _row(state: RunState, col: int) -> dict[str, float]:
    return {name: float(state.log[c, col]) for c, name in enumerate(SERIES_NAMES)}


def warm_up() -> float:
    """Compile the engine, or load it from the on-disk cache, by running 10 ms of every
    controller kind; returns the wall time, s.

    The engine is compiled once per cache, by its builder
    (:func:`progvalve.warmup.wait_for_build` starts it, or waits for the one that runs, until
    runs are compiled), so that no kernel is compiled later in a run.
    """
    t0 = time.perf_counter()
    wait_for_build(runs_only=True)
    for kind in ("arc", "pid"):
        simulate(RunConfig(controller=kind, duration_s=0.01))
    return time.perf_counter() - t0
