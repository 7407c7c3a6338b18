"""Simulation loop: sampled controller, fixed-step plant, logging and metrics (SPEC §6).

The controller runs at 1/``dt_control_s`` (1 kHz by default) and holds its five commands
between samples (zero-order hold). The plant is integrated with ``plant_substeps`` classic RK4
steps per sample. End stops are hard: a state that steps past a stop is put back on it with
the velocity into the stop removed; pressures are clamped at 0 Pa (cavitation). A run whose
state goes non-finite stops and is reported as failed with the reason.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from progvalve.arc import ARCController, Reference, ThetaBounds
from progvalve.boom import (
    BoomParams,
    boom_derivative,
    chamber_flows,
    kinematics,
    valve_pressure_drops,
)
from progvalve.config import RunConfig
from progvalve.errors import ConfigError
from progvalve.flowmap import FlowMap, load_default_flowmap
from progvalve.metrics import compute_metrics
from progvalve.pid import PIDController
from progvalve.trajectory import Trajectory
from progvalve.units import M3_S_PER_LPM
from progvalve.valves import N_VALVES, TrueValveBank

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
)
"""Logged series (SPEC §6 names, plus the backstepping errors z1, z2, z3)."""

Status = Literal["done", "failed", "cancelled"]
Engine = Literal["auto", "reference", "fast"]
ENGINES: tuple[Engine, ...] = ("auto", "reference", "fast")
"""``reference``: the readable loop below. ``fast``: the compiled core of
:mod:`progvalve.fast` (numba, optional): the same numbers, two orders of magnitude
quicker (``benchmarks/RESULTS.md``). ``auto``: fast when numba is installed and the run uses
only what the compiled core implements, else reference."""
ProgressFn = Callable[[float, Mapping[str, float]], None]
"""Called with (fraction done, latest logged values) about every ``progress_every_s``."""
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


def true_theta(boom: BoomParams, cfg: RunConfig) -> dict[str, float]:
    """The true θ1 and θ2 of a run (θ3, θ4 are not constants: the flow errors vary)."""
    inertia = boom.j_c_kg_m2 + cfg.payload_kg * boom.l_e_m**2
    return {"theta1": boom.j_c_kg_m2 / inertia, "theta2": cfg.disturbance_nm / inertia}


def initial_state(boom: BoomParams, cfg: RunConfig, q0_rad: float) -> tuple[float, ...]:
    """At rest at q_d(0), P2 = P0 and P1 balancing gravity (SPEC §6)."""
    k = kinematics(boom, q0_rad)
    from progvalve.boom import G_M_S2, arm_gravity_nm, payload_arm_m

    torque = (
        arm_gravity_nm(boom, q0_rad)
        + cfg.payload_kg * G_M_S2 * payload_arm_m(boom, q0_rad)
        - cfg.disturbance_nm
    )
    p_l = torque / k.dxdq_m
    p2 = boom.p0_pa
    p1 = max((p_l + p2 * boom.a2_m2) / boom.a1_m2, 0.0)
    return (q0_rad, 0.0, p1, p2)


def simulate(
    config: RunConfig | Mapping[str, Any] | None = None,
    *,
    flowmap: FlowMap | None = None,
    valve_maps: tuple[FlowMap, ...] | None = None,
    boom: BoomParams | None = None,
    progress: ProgressFn | None = None,
    cancel: CancelFn | None = None,
    progress_every_s: float = 0.5,
    engine: Engine = "auto",
    controller_maps: tuple[FlowMap, ...] | None = None,
) -> SimResult:
    """Run one simulation of the boom under ARC, DRC or PID (SPEC §6-7).

    Parameters
    ----------
    config:
        A :class:`RunConfig` or a JSON-like dict of one (SPEC §7); ``None`` = all defaults.
    flowmap:
        The catalogue map of all five valves (default: the shipped synthetic map).
    valve_maps:
        One catalogue map per valve, overriding ``flowmap`` (e.g. calibrated maps).
    boom:
        Machine parameters (default: the reference boom of SPEC §2).
    progress, cancel:
        Hooks for a service: ``progress`` gets (fraction, latest values) every
        ``progress_every_s`` of simulated time; ``cancel()`` returning True stops the run.
    engine:
        ``"reference"`` (this module's loop) or ``"fast"`` (the compiled core of
        :mod:`progvalve.fast`; needs numba, raises
        :class:`~progvalve.errors.EngineUnavailableError` without it). Both give the same
        result; the fast engine calls the hooks at the same samples. ``"auto"`` (the default)
        picks fast where it can: everything but the options listed by ``_fast_unsupported``.
    controller_maps:
        The maps the controller believes, one per valve (e.g. calibrated maps), when they
        differ from the catalogue maps the true valves are built on (default: the same).
    """
    if engine not in ENGINES:
        raise ConfigError("engine", f"must be one of {', '.join(ENGINES)}; got {engine!r}")
    cfg = config if isinstance(config, RunConfig) else RunConfig.from_dict(config or {})
    b = boom or BoomParams()
    cfg.validate(b.payload_max_kg)
    if valve_maps is None:
        fm = flowmap or load_default_flowmap()
        valve_maps = (fm,) * N_VALVES
    if controller_maps is not None and len(controller_maps) != N_VALVES:
        raise ConfigError("controller_maps", f"need {N_VALVES} maps, got {len(controller_maps)}")
    unsupported = _fast_unsupported(cfg, valve_maps, controller_maps)
    if engine == "auto":
        engine = "fast" if unsupported is None and _numba_available() else "reference"
    if engine == "fast":
        if unsupported is not None:
            raise ConfigError(unsupported[0], unsupported[1])
        from progvalve.fast.engine import simulate_fast

        return simulate_fast(cfg, b, valve_maps, progress, cancel, progress_every_s)
    run = _Run(cfg, b, valve_maps, controller_maps)
    return run.run(progress, cancel, progress_every_s)


def _fast_unsupported(
    cfg: RunConfig, maps: tuple[FlowMap, ...], controller_maps: tuple[FlowMap, ...] | None
) -> tuple[str, str] | None:
    """(field, reason) when the compiled core cannot run this config, else None."""
    if cfg.adaptation.flow_errors != "lumped":
        return ("adaptation.flow_errors", "per_valve adaptation runs on the reference engine only")
    if controller_maps is not None and any(c is not m for c, m in zip(controller_maps, maps)):
        return ("controller_maps", "separate controller maps run on the reference engine only")
    return None


def warm_up() -> float:
    """Load the compiled core (from its on-disk cache, or compile it); returns wall s."""
    from progvalve.fast import warm_up as fast_warm_up

    return fast_warm_up()


def _numba_available() -> bool:
    import importlib.util

    return importlib.util.find_spec("numba") is not None


class _Run:
    def __init__(
        self,
        cfg: RunConfig,
        boom: BoomParams,
        maps: tuple[FlowMap, ...],
        controller_maps: tuple[FlowMap, ...] | None = None,
    ) -> None:
        self.cfg = cfg
        self.b = boom
        self.maps = maps
        self.traj = Trajectory(cfg.trajectory)
        self.valves = TrueValveBank(maps, cfg.valves)
        self.ctrl: ARCController | PIDController
        believed = controller_maps or maps
        if cfg.controller == "pid":
            self.ctrl = PIDController(boom, believed, cfg)
        else:
            self.ctrl = ARCController(boom, believed, cfg, adaptive=cfg.controller == "arc")
        self.rng = np.random.default_rng(cfg.seed)
        self.offset1 = cfg.flow_offset_lpm[0] * M3_S_PER_LPM
        self.offset2 = cfg.flow_offset_lpm[1] * M3_S_PER_LPM

    def _torque(self, t_s: float) -> float:
        c = self.cfg
        return c.disturbance_nm + c.disturbance_amp_nm * math.sin(
            2.0 * math.pi * c.disturbance_freq_hz * t_s
        )

    def _deriv(
        self, t_s: float, x: tuple[float, float, float, float]
    ) -> tuple[tuple[float, float, float, float], list[float]]:
        b = self.b
        qv = self.valves.flows(valve_pressure_drops(b, x[2], x[3]))
        q1, q2 = chamber_flows(qv)
        q1 += self.offset1
        q2 += self.offset2
        d = boom_derivative(
            b, self.cfg.payload_kg, x[0], x[1], x[2], x[3], q1, q2, self._torque(t_s)
        )
        # cavitation clamp: a pressure at 0 cannot fall further
        dp1 = d[2] if x[2] > 0.0 or d[2] > 0.0 else 0.0
        dp2 = d[3] if x[3] > 0.0 or d[3] > 0.0 else 0.0
        return (d[0], d[1], dp1, dp2), qv

    def _constrain(self, x: list[float]) -> None:
        """Hard end stops at s = 0 and s = L_s, and the cavitation clamp (SPEC §2)."""
        if x[0] < self.q_min:
            x[0] = self.q_min
            x[1] = max(x[1], 0.0)
        elif x[0] > self.q_max:
            x[0] = self.q_max
            x[1] = min(x[1], 0.0)
        x[2] = max(x[2], 0.0)
        x[3] = max(x[3], 0.0)

    def run(
        self, progress: ProgressFn | None, cancel: CancelFn | None, progress_every_s: float
    ) -> SimResult:
        cfg, b = self.cfg, self.b
        wall0 = time.perf_counter()
        self.q_min, self.q_max = b.q_min_rad, b.q_max_rad
        dt = cfg.dt_control_s
        n = round(cfg.duration_s / dt)
        h = dt / cfg.plant_substeps
        qd0 = self.traj.eval_scalar(0.0)[0]
        q0 = min(max(qd0 + cfg.q0_offset_rad, self.q_min), self.q_max)
        x = list(initial_state(b, cfg, q0))
        n_log = n // cfg.log_every + 1
        log = {name: np.zeros(n_log) for name in SERIES_NAMES}
        pump_volume = 0.0
        energy = 0.0
        status: Status = "done"
        error: str | None = None
        every = max(1, round(progress_every_s / dt))
        nq, npr = cfg.sensor_noise_q_rad, cfg.sensor_noise_p_pa
        i_log = 0
        k = 0
        for k in range(n + 1):
            t = k * dt
            qd = self.traj.eval_scalar(t)
            ref = Reference(qd[0], qd[1], qd[2], qd[3])
            qm, qdm, p1m, p2m = x
            if nq > 0.0 or npr > 0.0:
                qm += nq * float(self.rng.standard_normal())
                p1m += npr * float(self.rng.standard_normal())
                p2m += npr * float(self.rng.standard_normal())
            out = self.ctrl.step(t, qm, qdm, p1m, p2m, ref)
            self.valves.apply_command(out.u_pct, dt)
            qv_now = self.valves.flows(valve_pressure_drops(b, x[2], x[3]))
            if k % cfg.log_every == 0:
                q1, q2 = chamber_flows(qv_now)
                row = {
                    "t_s": t,
                    "q_rad": x[0],
                    "qd_rad": qd[0],
                    "e_rad": x[0] - qd[0],
                    "qdot_rad_s": x[1],
                    "p1_pa": x[2],
                    "p2_pa": x[3],
                    "pl_n": x[2] * b.a1_m2 - x[3] * b.a2_m2,
                    "u1_pct": out.u_pct[0],
                    "u2_pct": out.u_pct[1],
                    "u3_pct": out.u_pct[2],
                    "u4_pct": out.u_pct[3],
                    "u5_pct": out.u_pct[4],
                    "q1_m3_s": q1,
                    "q2_m3_s": q2,
                    "mode": float(out.mode),
                    "theta1_hat": out.theta_hat[0],
                    "theta2_hat": out.theta_hat[1],
                    "theta3_hat": out.theta_hat[2],
                    "theta4_hat": out.theta_hat[3],
                    "thetaq_hat": out.thetaq_hat,
                    "pump_flow_m3_s": qv_now[1] + qv_now[3],
                    "z1": out.z1,
                    "z2": out.z2,
                    "z3": out.z3,
                }
                for name, value in row.items():
                    log[name][i_log] = value
                i_log += 1
                if progress is not None and (k // cfg.log_every) % every == 0:
                    progress(k / n, row)
            if k == n:
                break
            # RK4 over one sample with the commands held (zero-order hold)
            for j in range(cfg.plant_substeps):
                ts = t + j * h
                x0 = (x[0], x[1], x[2], x[3])
                k1, qa = self._deriv(ts, x0)
                k2, _ = self._deriv(ts + 0.5 * h, tuple(x0[i] + 0.5 * h * k1[i] for i in range(4)))  # type: ignore[arg-type]
                k3, _ = self._deriv(ts + 0.5 * h, tuple(x0[i] + 0.5 * h * k2[i] for i in range(4)))  # type: ignore[arg-type]
                k4, qb = self._deriv(ts + h, tuple(x0[i] + h * k3[i] for i in range(4)))  # type: ignore[arg-type]
                for i in range(4):
                    x[i] = x0[i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
                self._constrain(x)
                # supply flow by the trapezoidal rule over the substep
                qs = 0.5 * (qa[1] + qa[3] + qb[1] + qb[3])
                pump_volume += qs * h
                energy += b.p_supply_pa * qs * h
            if not all(math.isfinite(v) for v in x):
                status, error = "failed", f"state became non-finite at t = {t + dt:.4f} s"
                break
            if x[2] > 10.0 * b.p_supply_pa or x[3] > 10.0 * b.p_supply_pa:
                status = "failed"
                error = f"chamber pressure diverged beyond 10× supply at t = {t + dt:.4f} s"
                break
            if cancel is not None and k % every == 0 and cancel():
                status, error = "cancelled", f"cancelled at t = {t:.4f} s"
                break
        series = {name: arr[:i_log].copy() for name, arr in log.items()}
        metrics = compute_metrics(series, energy_j=energy, pump_volume_m3=pump_volume)
        metrics["theta_true"] = true_theta(b, cfg)
        metrics["theta_bounds"] = _bounds_dict(ThetaBounds.from_config(b, cfg))
        if isinstance(self.ctrl, ARCController) and self.ctrl.per_valve:
            metrics["valve_gain_hat"] = list(self.ctrl.c_hat)
        return SimResult(
            config=cfg,
            status=status,
            metrics=metrics,
            series=series,
            error=error,
            wall_s=time.perf_counter() - wall0,
        )


def _bounds_dict(bounds: ThetaBounds) -> dict[str, list[float]]:
    return {"lo": list(bounds.lo), "hi": list(bounds.hi), "q": [bounds.q_lo, bounds.q_hi]}
