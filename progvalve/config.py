"""Run configuration: the typed form of the run config of docs/service/api.md, §HTTP API.

Every field is optional; the defaults are the reference machine of
docs/model/boom.md, §The reference boom, the trajectory of
docs/model/trajectory.md, §Reference trajectory and the controller of
docs/model/controller.md, §The controller. :func:`RunConfig.from_dict` converts a JSON-like dict
(as the CLI and the service receive it) and raises :class:`~progvalve.errors.ConfigError`
naming the offending field, e.g. ``valves[2].gain_error``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, get_args, get_origin, get_type_hints

from progvalve.boom import BoomParams
from progvalve.errors import ConfigError
from progvalve.modes import ModeParams
from progvalve.trajectory import TrajectoryParams
from progvalve.valves import N_VALVES, ValveDeviation

ControllerKind = Literal["arc", "drc", "pid"]
SEED_MAX = 2**63 - 1
"""Largest seed: numpy's generators take any integer >= 0, a 64-bit signed store holds this."""
INT_FIELD_MAX = 2**63 - 1
"""No integer of a config may exceed what a 64-bit signed integer (SQLite, numpy) holds."""
SENSOR_NOISE_MAX = {"sensor_noise_q_rad": 1.0, "sensor_noise_p_pa": 1.0e8}
"""Largest measurement-noise standard deviations: 1 rad is beyond the joint's whole range and
1e8 Pa (1000 bar) beyond any chamber pressure, so larger values describe no sensor."""
TRAJECTORY_RANGES: dict[str, tuple[float, float]] = {
    "q_start_rad": (-math.pi, math.pi),
    "q_end_rad": (-math.pi, math.pi),
    "v_max_rad_s": (1.0e-3, 100.0),
    "a_max_rad_s2": (1.0e-3, 1.0e4),
    "jerk_max_rad_s3": (1.0e-3, 1.0e6),
    "dwell_s": (0.0, 3600.0),
    "hold_s": (0.0, 3600.0),
}
"""Ranges of the reference trajectory's parameters (docs/model/trajectory.md): beyond them the
jerk-limited move's timing overflows or a move outlasts any run."""
GAIN_MAX = {
    "k1": 1.0e9,
    "k2": 1.0e9,
    "k3": 1.0e9,
    "kp": 1.0e9,
    "eps2": 1.0e40,
    "eps3": 1.0e40,
    "eps_p": 1.0e40,
    "z3_scale_n": 1.0e12,
}
"""Largest gains (docs/model/controller.md): far beyond any stable tuning, and small enough that
the squares of eq. (13), (21) and (30) stay finite."""
Z3_SCALE_MIN_N = 1.0e-6
"""Smallest force unit of z3: its square divides k3s (eq. 30) and must not underflow to 0."""
UNCERTAINTY_MAX = {
    "disturbance_bound_nm": 1.0e7,
    "flow_error_bound_lpm": 1.0e4,
    "fast_accel_bound_rad_s2": 1.0e6,
    "fast_flow_bound_lpm": 1.0e4,
    "valve_gain_error_bound": 10.0,
    "valve_shift_bound_pct": 50.0,
    "inertia_error_bound": 0.9,
}
"""Largest uncertainty bounds (paper Assumptions 1-3): orders of magnitude beyond the machine,
and small enough that the squared bounds of eq. (13) stay finite."""


MAX_DURATION_S = 3600.0
"""Longest run the library accepts (a server may set a shorter limit)."""


def duration_message(value: object, max_s: float) -> str:
    """The one wording of the duration limit, for the library's and a server's limit."""
    return f"must be > 0 s and at most {max_s:g} s, got {value!r}"


def check_joint_range(traj: TrajectoryParams, boom: BoomParams) -> None:
    """Refuse trajectory angles outside the boom's end stops (q at s = 0 and s = L_s)."""
    lo, hi = boom.q_min_rad, boom.q_max_rad
    for name in ("q_start_rad", "q_end_rad"):
        q = getattr(traj, name)
        if not lo <= q <= hi:
            raise ConfigError(
                f"trajectory.{name}",
                f"must be within the boom's joint range {lo:.4f} … {hi:.4f} rad "
                f"({math.degrees(lo):.1f}° … {math.degrees(hi):.1f}°), got {q!r}",
            )


ModesSetting = Literal["auto", "standard"]
Estimator = Literal["gradient", "least_squares"]
LS_SETTINGS = ("ls_filter_hz", "ls_memory_s", "ls_friction_velocity_m_s", "valve_filter_hz")
"""The least-squares estimator's settings that must be finite numbers > 0."""
LS_RATES = ("ls_p0", "ls_p_max")
"""Its rates, finite numbers >= 0 (0 = no adaptation, as Γ = 0)."""


RIG_PRESSURE_FILTER_HZ = 100.0
"""The rig profile's controller-side pressure filter
(docs/model/controller.md, §Gains that respect the valves)."""
RIG_OBSERVER_HZ = 20.0
"""The rig profile's velocity observer bandwidth (docs/model/controller.md, §Velocity observer)."""


@dataclass(frozen=True)
class Gains:
    """Feedback gains of the ARC/DRC valve-level controller
    (docs/model/controller.md, §Off-side pressure regulator and §Working-side motion controller).

    ``k1`` (1/s), ``k2`` (1/s) and ``k3`` (1/s) are the backstepping gains of eq. (16), (18) and
    (27); ``kp`` (1/s) the off-side pressure-loop gain of eq. (11). ``eps2``, ``eps3`` and
    ``eps_p`` (Pa²/s) set the robust terms k2s, k3s, kps of eq. (21), (30), (13): a smaller ε
    is a tighter prescribed accuracy and a larger robust gain. ``z3_scale_n`` is the force unit
    in which z3 = P_L − P_Ld enters V3 (:mod:`progvalve.arc`); ``eps3`` is in those units.

    Default rule: the innermost (pressure) loop rate k3 stays near the cartridge valves'
    bandwidth (≈ 30 Hz ≈ 190 1/s, which the plant neglects,
    docs/model/boom.md, §The reference boom), and k1 = k2 = k3/10.
    Higher gains track better still in this noise-free model but would excite the valve
    dynamics a real machine has. ``eps3`` makes the head loop's prescribed accuracy
    s_F √(ε3/k3) equal to the rod set-point's force A1·P0
    (docs/model/controller.md, §Default gains): ε3 = k3 (A1 P0 / s_F)² = 8.2, rounded to 8.
    """

    k1: float = 20.0
    k2: float = 20.0
    k3: float = 200.0
    kp: float = 50.0
    eps2: float = 200.0
    eps3: float = 8.0
    eps_p: float = 2.0e15
    z3_scale_n: float = 1.0e4
    phase_margin_deg: float = 45.0
    """Phase margin the pressure loops keep with the valves' lag and the sensors' delay: it
    bounds each loop's total gain (docs/model/controller.md, §Gains that respect the valves)."""
    observer_hz: float | None = None
    """Bandwidth of the velocity observer that fuses the measured angle with the motion the
    pressures drive (docs/model/controller.md, §Velocity observer); 0 = the measured velocity.
    ``None`` = the profile's default: :data:`RIG_OBSERVER_HZ` on the rig, 0 on the ideal
    profile (its sensors are exact)."""

    pressure_filter_hz: float | None = None
    """Corner of the controller's own first-order filter on the measured pressures (on top of
    the sensors'), 0 = none; the pressure loops' bandwidth accounts for it
    (docs/model/controller.md, §Gains that respect the valves). ``None`` = the profile's
    default: :data:`RIG_PRESSURE_FILTER_HZ` on the rig, 0 on the ideal profile."""

    def resolved_pressure_filter_hz(self, profile: str) -> float:
        """The controller's pressure filter on ``profile`` (:attr:`pressure_filter_hz` or its
        default)."""
        if self.pressure_filter_hz is not None:
            return self.pressure_filter_hz
        return RIG_PRESSURE_FILTER_HZ if profile == "rig" else 0.0

    def resolved(self, profile: str) -> Gains:
        """A copy with every profile default (``None``) replaced by its value on ``profile``."""
        return dataclasses.replace(
            self,
            observer_hz=self.resolved_observer_hz(profile),
            pressure_filter_hz=self.resolved_pressure_filter_hz(profile),
        )

    def resolved_observer_hz(self, profile: str) -> float:
        """The observer's bandwidth on ``profile`` (:attr:`observer_hz` or its default)."""
        if self.observer_hz is not None:
            return self.observer_hz
        return RIG_OBSERVER_HZ if profile == "rig" else 0.0

    def validate(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name in ("observer_hz", "pressure_filter_hz"):
                if v is not None and not 0.0 <= v <= 1.0e4:
                    raise ConfigError(f"gains.{f.name}", f"must be in [0, 10000] Hz, got {v!r}")
                continue
            if not v > 0.0:
                raise ConfigError(f"gains.{f.name}", f"must be > 0, got {v!r}")
        if not self.phase_margin_deg < 90.0:
            raise ConfigError(
                "gains.phase_margin_deg",
                f"must be in (0, 90) degrees, got {self.phase_margin_deg!r}",
            )


@dataclass(frozen=True)
class Adaptation:
    """Adaptation of eq. (7)-(9): rates Γ = diag(gamma) and the initial estimates θ̂(0).

    θ = [θ1, θ2, θ3, θ4] (docs/model/controller.md, §Parameters and adaptation): θ1 = J_c/(J_c + m_L
    l_e²) (1), θ2 = T_n/(J_c + m_L l_e²)
    (rad/s²), θ3 = Q̃1n and θ4 = Q̃2n (m³/s). ``gamma_q`` is the rate of the off-side
    regulator's own estimate θ̂_Q of Q̃2n (eq. 14). ``theta0`` defaults to the nominal
    [1, 0, 0, 0]; the regulator starts at θ̂_Q = theta0[3].
    """

    gamma: tuple[float, float, float, float] = (1.0, 1.0, 1.0e-7, 1.0e-7)
    gamma_q: float = 1.0e-20
    theta0: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    flow_errors: Literal["lumped", "per_valve"] = "lumped"
    """``lumped``: θ3, θ4 and θ_Q as in the paper; ``per_valve``: one gain correction per
    valve in their place (:func:`progvalve.arc.adapt_valve_gains`)."""
    gamma_valve: float = 1.0
    """Rate of the per-valve identification: a factor on its prior covariance (0 = none)."""
    valve_filter_hz: float = 5.0
    """Cut-off of the two first-order filters on both sides of the per-valve identification's
    chamber balances (docs/model/controller.md, §Per-valve estimates)."""
    estimator: Estimator | None = None
    """How θ̂1 and θ̂2 are estimated (docs/model/controller.md,
    §Least-squares motion estimator): ``gradient`` is the paper's law of eq. (7) and (31);
    ``least_squares`` fits the boom's motion equation to the measured angle and pressures
    (indirect adaptation), and θ̂3, θ̂4, θ̂_Q keep the paper's law. ``None`` = the profile's
    default: the paper's law on the ideal profile, where its theorem holds; least squares on
    the rig."""
    ls_filter_hz: float = 3.0
    """Cut-off of the two first-order filters that make the motion equation causal."""
    ls_memory_s: float = 5.0
    """Time constant of the least-squares forgetting, λ = e^(−Δt/T)."""
    ls_p0: float = 1.0e-2
    """Initial covariance of the normalised parameters (a rate, like Γ)."""
    ls_p_max: float = 1.0
    """Bound on the trace of the normalised covariance (no forgetting beyond it)."""
    ls_friction_velocity_m_s: float = 5.0e-3
    """Rod speed that regularises the Coulomb-friction regressor tanh(ẋ/v)."""

    def resolved_estimator(self, profile: str) -> Estimator:
        """The estimator in use on ``profile`` (:attr:`estimator`, or the profile's default)."""
        if self.estimator is not None:
            return self.estimator
        return "least_squares" if profile == "rig" else "gradient"

    def scaled(self, factor: float) -> Adaptation:
        """A copy with every adaptation rate multiplied by ``factor`` (finite, >= 0): Γ
        (``gamma``), ``gamma_q``, ``gamma_valve``, and the least-squares estimator's initial
        covariance and covariance bound (``ls_p0``, ``ls_p_max``, its rates); the initial
        estimates are kept.

        The robustness map's rate factor (docs/model/simulation.md, §Robustness map); a rate
        added to this class belongs here too.
        """
        if isinstance(factor, bool) or not isinstance(factor, int | float):
            raise ConfigError("factor", f"must be a number, got {factor!r}")
        if not (math.isfinite(factor) and factor >= 0.0):
            raise ConfigError("factor", f"must be finite and >= 0, got {factor!r}")
        f = float(factor)
        g = self.gamma
        return dataclasses.replace(
            self,
            gamma=(g[0] * f, g[1] * f, g[2] * f, g[3] * f),
            gamma_q=self.gamma_q * f,
            gamma_valve=self.gamma_valve * f,
            ls_p0=self.ls_p0 * f,
            ls_p_max=self.ls_p_max * f,
        )

    def validate(self) -> None:
        if self.estimator is not None and self.estimator not in get_args(Estimator):
            raise ConfigError(
                "adaptation.estimator",
                f"must be 'gradient' or 'least_squares', got {self.estimator!r}",
            )
        for name in LS_SETTINGS + LS_RATES:
            v = getattr(self, name)
            low_ok = v >= 0.0 if name in LS_RATES else v > 0.0
            if not (isinstance(v, int | float) and math.isfinite(v) and low_ok):
                bound = ">= 0" if name in LS_RATES else "> 0"
                raise ConfigError(
                    f"adaptation.{name}", f"must be a finite number {bound}, got {v!r}"
                )
        for i, g in enumerate(self.gamma):
            if not g >= 0.0:
                raise ConfigError(f"adaptation.gamma[{i}]", f"must be >= 0, got {g!r}")
        if not self.gamma_q >= 0.0:
            raise ConfigError("adaptation.gamma_q", f"must be >= 0, got {self.gamma_q!r}")
        if not self.gamma_valve >= 0.0:
            raise ConfigError("adaptation.gamma_valve", f"must be >= 0, got {self.gamma_valve!r}")


@dataclass(frozen=True)
class PIDGains:
    """Gains of the PID baseline (:mod:`progvalve.pid`), on the error e = q_d − q (rad).

    The defaults are the result of :func:`progvalve.experiments.tune_pid` with its default
    arguments: on the rig profile, the fig3 scenario at 0 and 25 kg, the gains with the lowest
    worst-case ``e_rms_rad`` (2.90 mrad) of a coarse grid and its refinements
    (docs/tuning.md, §The PID baseline's gains). A test re-runs the search.
    """

    kp_1_s: float = 19.0
    """Proportional gain (rad/s per rad)."""
    ki_1_s2: float = 190.0
    """Integral gain (rad/s per rad·s)."""
    kd: float = 0.48
    """Derivative gain (rad/s per rad/s)."""
    kff: float = 1.0
    """Velocity feed-forward gain (1 = nominal)."""

    def validate(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not v >= 0.0:
                raise ConfigError(f"pid.{f.name}", f"must be >= 0, got {v!r}")


RIG_INERTIA_ERROR_BOUND = 0.2
"""The rig profile's stated bound of the arm inertia's relative error (docs/model/controller.md,
§Parameters and adaptation)."""


@dataclass(frozen=True)
class Uncertainty:
    """Known bounds of the uncertainties (paper Assumptions 1-3), which set θ_min, θ_max."""

    disturbance_bound_nm: float = 100.0
    """Bound of the slow disturbance torque |T_n|, sets θ2's bounds."""
    flow_error_bound_lpm: float = 8.0
    """Bound of the lumped slow flow-map error of each chamber |Q̃in| (L/min at the edge only)."""
    fast_accel_bound_rad_s2: float = 1.0
    """δ: bound of the fast part of the disturbance, as an acceleration (eq. 21)."""
    fast_flow_bound_lpm: float = 2.0
    """δ_Q: bound of the fast flow error of a chamber (eq. 13), L/min."""
    valve_gain_error_bound: float = 0.3
    """Bound of each valve's gain error |g_i| (per-valve adaptation)."""
    valve_shift_bound_pct: float = 5.0
    """Bound of each valve's dead-band shift |s_i|, % (per-valve adaptation)."""
    inertia_error_bound: float | None = None
    """Bound δ_J of the relative error of the controller's arm inertia, |J_c,true/J_c − 1|: it
    widens θ1's bounds beyond the payload range
    (docs/model/controller.md, §Parameters and adaptation). ``None`` = the profile's default:
    :data:`RIG_INERTIA_ERROR_BOUND` on the rig (whose arm is 1.1 J_c by default), 0 on the
    ideal profile (its J_c is exact)."""

    def resolved_inertia_error_bound(self, profile: str) -> float:
        """δ_J on ``profile`` (:attr:`inertia_error_bound` or its default)."""
        if self.inertia_error_bound is not None:
            return self.inertia_error_bound
        return RIG_INERTIA_ERROR_BOUND if profile == "rig" else 0.0

    def validate(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if v is None:
                continue
            if not v >= 0.0:
                raise ConfigError(f"uncertainty.{f.name}", f"must be >= 0, got {v!r}")


Profile = Literal["ideal", "rig"]
"""``ideal``: the model of docs/model/boom.md exactly; ``rig`` (the default): with the
imperfections of real hardware (docs/model/rig.md)."""
PlantIntegrator = Literal["rk4", "ros2"]
"""The plant's integrators (docs/model/simulation.md, §Sampling and integration): classic
RK4, or the two-stage Rosenbrock-W method ROS2, implicit in the chamber and supply
pressures."""
DEFAULT_INTEGRATOR: dict[str, PlantIntegrator] = {"ideal": "rk4", "rig": "ros2"}
"""Each profile's default ``plant_integrator``, chosen by its local error
(docs/model/simulation.md, §Accuracy of the plant step)."""
DEFAULT_SUBSTEPS: dict[str, int] = {"rk4": 4, "ros2": 1}
"""Each integrator's default ``plant_substeps``."""

SENSOR_RANGES: dict[str, tuple[float, float]] = {
    "q_resolution_rad": (0.0, 0.1),
    "p_noise_pa": (0.0, 1.0e7),
    "p_filter_hz": (0.0, 1.0e5),
    "velocity_filter_hz": (0.0, 1.0e5),
    "delay_samples": (0, 100),
}
"""Ranges of the sensor fields (docs/model/rig.md, §Sensors); 0 switches an effect off."""

PLANT_RANGES: dict[str, tuple[float, float]] = {
    "coulomb_friction_n": (0.0, 1.0e5),
    "friction_velocity_m_s": (1.0e-6, 1.0),
    "leakage_m3_s_pa": (0.0, 1.0e-9),
    "air_fraction": (0.0, 0.5),
    "relief_pa": (1.0e5, 1.0e8),
    "pump_max_flow_lpm": (0.1, 1.0e4),
    "compensator_band_pa": (1.0e3, 1.0e7),
    "supply_volume_m3": (1.0e-6, 1.0),
    "line_relief_pa": (1.0e5, 1.0e8),
}
"""Ranges of the rig plant's fields (docs/model/rig.md)."""

TRUE_BOOM_RANGE = (0.1, 10.0)
"""Range of each factor of ``plant.true_boom``."""


@dataclass(frozen=True)
class Sensors:
    """What the controller measures (docs/model/rig.md, §Sensors). ``None`` = the profile's
    default (:data:`RIG_SENSORS` on the rig, every effect off on the ideal profile)."""

    q_resolution_rad: float | None = None
    """Encoder quantisation step of the measured angle (0 = exact)."""
    p_noise_pa: float | None = None
    """Standard deviation of the white noise on each chamber-pressure sensor."""
    p_filter_hz: float | None = None
    """Corner of the first-order filter after the pressure sensors (0 = none)."""
    velocity_filter_hz: float | None = None
    """Corner of the filter on the differentiated measured angle (0 = the true q̇ is seen)."""
    delay_samples: int | None = None
    """Samples from measurement to command."""

    def resolved(self, profile: str) -> dict[str, float]:
        rig = profile == "rig"
        return {
            k: float(v if v is not None else (RIG_SENSORS[k] if rig else 0.0))
            for k, v in dataclasses.asdict(self).items()
        }

    def validate(self) -> None:
        for name, (lo, hi) in SENSOR_RANGES.items():
            v = getattr(self, name)
            if v is not None and not lo <= v <= hi:
                raise ConfigError(f"sensors.{name}", f"must be in [{lo:g}, {hi:g}], got {v!r}")


@dataclass(frozen=True)
class Datasheet:
    """What the valve maker's datasheet says besides the flow curves, which the controller may
    use (docs/model/controller.md, §Gains that respect the valves): the valves' step response
    as a first-order lag and their hysteresis. ``None`` = the profile's default: on the rig the
    rig valves' nominal :data:`~progvalve.valves.RIG_LAG_S` and
    :data:`~progvalve.valves.RIG_HYSTERESIS_PCT` (the real valves of a run may differ:
    ``valves[i]``), on the ideal profile none (the paper's instant valves)."""

    valve_lag_s: float | None = None
    valve_hysteresis_pct: float | None = None

    def resolved(self, profile: str) -> dict[str, float]:
        from progvalve.valves import RIG_HYSTERESIS_PCT, RIG_LAG_S

        rig = profile == "rig"
        lag = self.valve_lag_s if self.valve_lag_s is not None else (RIG_LAG_S if rig else 0.0)
        hyst = self.valve_hysteresis_pct
        if hyst is None:
            hyst = RIG_HYSTERESIS_PCT if rig else 0.0
        return {"valve_lag_s": float(lag), "valve_hysteresis_pct": float(hyst)}

    def validate(self) -> None:
        for name, hi in (("valve_lag_s", 1.0), ("valve_hysteresis_pct", 50.0)):
            v = getattr(self, name)
            if v is not None and not 0.0 <= v <= hi:
                raise ConfigError(f"datasheet.{name}", f"must be in [0, {hi:g}], got {v!r}")


RIG_SENSORS: dict[str, float] = {
    "q_resolution_rad": 5.0e-5,
    "p_noise_pa": 2.0e4,
    "p_filter_hz": 200.0,
    "velocity_filter_hz": 50.0,
    "delay_samples": 1,
}
"""The rig profile's sensors (docs/model/rig.md, §Sensors)."""


@dataclass(frozen=True)
class TrueBoom:
    """The rig plant's parameters as factors on the nominal machine the controller uses."""

    j_c: float = 1.10
    d_f: float = 1.3
    beta_e: float = 0.8
    v_h: float = 1.15
    """On both dead volumes Vh1, Vh2."""

    def validate(self) -> None:
        lo, hi = TRUE_BOOM_RANGE
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not lo <= v <= hi:
                raise ConfigError(
                    f"plant.true_boom.{f.name}", f"must be in [{lo:g}, {hi:g}], got {v!r}"
                )

    def apply(self, boom: BoomParams) -> BoomParams:
        """The true machine: ``boom`` with these factors."""
        return dataclasses.replace(
            boom,
            j_c_kg_m2=boom.j_c_kg_m2 * self.j_c,
            d_f_nms_rad=boom.d_f_nms_rad * self.d_f,
            beta_e_pa=boom.beta_e_pa * self.beta_e,
            vh1_m3=boom.vh1_m3 * self.v_h,
            vh2_m3=boom.vh2_m3 * self.v_h,
        )


@dataclass(frozen=True)
class Plant:
    """The rig plant's imperfections (docs/model/rig.md); only the rig profile has them, so
    setting one on the ideal profile is refused. ``None`` = the rig default."""

    coulomb_friction_n: float | None = None
    """Seal (Coulomb) friction force at the rod."""
    friction_velocity_m_s: float | None = None
    """Rod speed of the tanh regularisation of the Coulomb friction."""
    leakage_m3_s_pa: float | None = None
    """Internal leakage coefficient across the piston."""
    air_fraction: float | None = None
    """Entrained air, volume fraction at atmospheric pressure."""
    relief_pa: float | None = None
    """Cracking pressure of the supply relief (default P_s + 1.5 MPa)."""
    pump_max_flow_lpm: float | None = None
    """Largest pump delivery."""
    compensator_band_pa: float | None = None
    """Pressure band over which the pump's compensator goes from full flow to none."""
    supply_volume_m3: float | None = None
    """Volume of the supply line between pump and valves (hose and manifold)."""
    line_relief_pa: float | None = None
    """Cracking pressure of each chamber's line relief."""
    true_boom: TrueBoom | None = None
    """The plant's parameters as factors on the nominal ones."""

    def resolved(self, p_supply_pa: float) -> dict[str, float]:
        out = {}
        for f in dataclasses.fields(self):
            if f.name == "true_boom":
                continue
            v = getattr(self, f.name)
            out[f.name] = float(v if v is not None else RIG_PLANT[f.name])
        if self.relief_pa is None:
            out["relief_pa"] = p_supply_pa + RIG_RELIEF_MARGIN_PA
        return out

    def validate(self) -> None:
        for name, (lo, hi) in PLANT_RANGES.items():
            v = getattr(self, name)
            if v is not None and not lo <= v <= hi:
                raise ConfigError(f"plant.{name}", f"must be in [{lo:g}, {hi:g}], got {v!r}")
        if self.true_boom is not None:
            self.true_boom.validate()

    def explicit(self) -> str | None:
        """The first field set explicitly (for the ideal profile's refusal), or None."""
        for f in dataclasses.fields(self):
            if getattr(self, f.name) is not None:
                return f.name
        return None


RIG_RELIEF_MARGIN_PA = 1.5e6
"""The supply relief cracks this far above P_s by default."""
RIG_PLANT: dict[str, float] = {
    "coulomb_friction_n": 300.0,
    "friction_velocity_m_s": 1.0e-3,
    "leakage_m3_s_pa": 1.0e-13,
    "air_fraction": 0.005,
    "relief_pa": math.nan,  # P_s + RIG_RELIEF_MARGIN_PA
    "pump_max_flow_lpm": 40.0,
    "compensator_band_pa": 2.0e5,
    "supply_volume_m3": 1.0e-3,
    "line_relief_pa": 21.0e6,
}
"""The rig profile's plant defaults (docs/model/rig.md gives each one's source)."""


@dataclass(frozen=True)
class RunConfig:
    """Everything one simulation run needs, defaults = the reference case
    (docs/service/api.md, §HTTP API)."""

    controller: ControllerKind = "arc"
    profile: Profile = "rig"
    """``rig`` (the default: the plant with real hardware's imperfections) or ``ideal`` (the
    paper's model exactly), docs/model/rig.md."""
    payload_kg: float = 0.0
    duration_s: float = 12.0
    flowmap_id: str | None = None
    """Identifier of the catalogue map in a store; the library itself receives the map object."""
    valves: tuple[ValveDeviation, ...] = field(
        default_factory=lambda: (ValveDeviation(),) * N_VALVES
    )
    gains: Gains = field(default_factory=Gains)
    adaptation: Adaptation = field(default_factory=Adaptation)
    uncertainty: Uncertainty = field(default_factory=Uncertainty)
    pid: PIDGains = field(default_factory=PIDGains)
    """Gains of the PID baseline (used when ``controller`` is ``pid``)."""
    trajectory: TrajectoryParams = field(default_factory=TrajectoryParams)
    task: ModeParams = field(default_factory=ModeParams)
    """Task-level (working-mode) settings: hysteresis, minimum dwell, hold tolerance."""
    disturbance_nm: float = 0.0
    """Constant (slow) disturbance torque T_n."""
    flow_offset_lpm: tuple[float, float] = (0.0, 0.0)
    """Constant flow errors added to Q1 (into the head) and Q2 (out of the rod), L/min:
    parametric flow uncertainty only, as in Theorem 2B."""
    q0_offset_rad: float = 0.0
    """Start this far from q_d(0) (at rest, pressures balancing gravity)."""
    disturbance_amp_nm: float = 0.0
    """Amplitude of a sinusoidal (fast) disturbance torque."""
    disturbance_freq_hz: float = 2.0
    modes: ModesSetting = "auto"
    seed: int = 0
    """Seeds the sensor noise; runs with the same config are identical."""
    sensor_noise_q_rad: float = 0.0
    """Standard deviation of the angle measurement noise."""
    sensor_noise_p_pa: float = 0.0
    """Standard deviation of the pressure measurement noise."""
    datasheet: Datasheet = field(default_factory=Datasheet)
    """What the controller knows of its valves besides the flow curves (their lag and
    hysteresis as the datasheet states them)."""
    sensors: Sensors = field(default_factory=Sensors)
    """Sensor imperfections (docs/model/rig.md, §Sensors), on either profile."""
    plant: Plant = field(default_factory=Plant)
    """The rig plant's imperfections (docs/model/rig.md); rig profile only."""
    dt_control_s: float = 1.0e-3
    """Controller sample time (1 kHz, zero-order hold; docs/model/simulation.md, §Simulation)."""
    plant_integrator: PlantIntegrator | None = None
    """The plant's integrator, ``"rk4"`` or ``"ros2"``; ``None``: the profile's
    (:data:`DEFAULT_INTEGRATOR`)."""
    plant_substeps: int | None = None
    """Fixed steps of the plant's integrator per controller sample; ``None``: the
    integrator's (:data:`DEFAULT_SUBSTEPS`)."""
    log_every: int = 1
    """Log every n-th controller sample."""

    def validate(self, boom: BoomParams | None = None) -> None:
        """Check every range against the machine ``boom`` the run uses (default the reference
        boom): its payload range and its joint range among them. Raise :class:`ConfigError`
        naming the field.

        Constructing a config checks nothing beyond the field types (:meth:`from_dict`); each
        entry point (:func:`progvalve.simulate`, :func:`progvalve.batch.run_batch`, the
        service's routes) validates once, against the boom it runs on.
        """
        boom = boom or BoomParams()
        payload_max_kg = boom.payload_max_kg
        if self.controller not in get_args(ControllerKind):
            raise ConfigError(
                "controller", f"must be one of arc, drc, pid; got {self.controller!r}"
            )
        if self.profile not in get_args(Profile):
            raise ConfigError("profile", f"must be 'ideal' or 'rig', got {self.profile!r}")
        self.sensors.validate()
        self.datasheet.validate()
        self.plant.validate()
        if self.profile == "ideal" and (name := self.plant.explicit()) is not None:
            raise ConfigError(f"plant.{name}", "applies to the rig profile only (profile: 'rig')")
        if self.modes not in get_args(ModesSetting):
            raise ConfigError("modes", f"must be 'auto' or 'standard', got {self.modes!r}")
        if not 0.0 <= self.payload_kg <= payload_max_kg:
            raise ConfigError(
                "payload_kg", f"must be within 0 … {payload_max_kg:g} kg, got {self.payload_kg!r}"
            )
        if not 0.0 < self.duration_s <= MAX_DURATION_S:
            raise ConfigError("duration_s", duration_message(self.duration_s, MAX_DURATION_S))
        if len(self.valves) != N_VALVES:
            raise ConfigError("valves", f"must list {N_VALVES} valves, got {len(self.valves)}")
        for i, v in enumerate(self.valves):
            v.validate(f"valves[{i}]")
        self.gains.validate()
        self.adaptation.validate()
        self.uncertainty.validate()
        self.pid.validate()
        for name in ("disturbance_nm", "disturbance_amp_nm", "disturbance_freq_hz"):
            v = getattr(self, name)
            if not math.isfinite(v) or abs(v) > 1.0e4:
                raise ConfigError(name, f"must be finite with |value| <= 1e4, got {v!r}")
        self.task.validate()
        check_joint_range(self.trajectory, boom)
        for i, off in enumerate(self.flow_offset_lpm):
            if not math.isfinite(off) or abs(off) > 100.0:
                raise ConfigError(
                    f"flow_offset_lpm[{i}]", f"must be within ±100 L/min, got {off!r}"
                )
        if not math.isfinite(self.q0_offset_rad) or abs(self.q0_offset_rad) > 0.5:
            raise ConfigError(
                "q0_offset_rad", f"must be within ±0.5 rad, got {self.q0_offset_rad!r}"
            )
        for name, most in SENSOR_NOISE_MAX.items():
            if not 0.0 <= getattr(self, name) <= most:
                raise ConfigError(name, f"must be in [0, {most:g}], got {getattr(self, name)!r}")
        if not 1.0e-4 <= self.dt_control_s <= 1.0e-2:
            raise ConfigError(
                "dt_control_s", f"must be in [1e-4, 1e-2] s, got {self.dt_control_s!r}"
            )
        if self.duration_s < self.dt_control_s:
            raise ConfigError(
                "duration_s",
                f"must last at least one control sample (dt_control_s = {self.dt_control_s:g} s), "
                f"got {self.duration_s!r}",
            )
        if not isinstance(self.seed, int) or not 0 <= self.seed <= SEED_MAX:
            raise ConfigError("seed", f"must be an integer in 0 … 2**63 - 1, got {self.seed!r}")
        for name, most in GAIN_MAX.items():
            v = getattr(self.gains, name)
            if not v <= most:
                raise ConfigError(f"gains.{name}", f"must be at most {most:g}, got {v!r}")
        if not self.gains.z3_scale_n >= Z3_SCALE_MIN_N:
            raise ConfigError(
                "gains.z3_scale_n",
                f"must be at least {Z3_SCALE_MIN_N:g} N, got {self.gains.z3_scale_n!r}",
            )
        for name, most in UNCERTAINTY_MAX.items():
            v = getattr(self.uncertainty, name)
            if v is not None and not v <= most:
                raise ConfigError(f"uncertainty.{name}", f"must be at most {most:g}, got {v!r}")
        for name, (lo, hi) in TRAJECTORY_RANGES.items():
            v = getattr(self.trajectory, name)
            if not lo <= v <= hi:
                raise ConfigError(f"trajectory.{name}", f"must be in [{lo:g}, {hi:g}], got {v!r}")
        if self.plant_integrator is not None and self.plant_integrator not in get_args(
            PlantIntegrator
        ):
            raise ConfigError(
                "plant_integrator",
                f"must be 'rk4', 'ros2' or null, got {self.plant_integrator!r}",
            )
        substeps = self.plant_substeps
        if substeps is not None and (
            isinstance(substeps, bool) or not isinstance(substeps, int) or not 1 <= substeps <= 1000
        ):
            raise ConfigError("plant_substeps", f"must be in 1 … 1000 or null, got {substeps!r}")
        if not 1 <= self.log_every <= 10_000:
            raise ConfigError("log_every", f"must be in 1 … 10000, got {self.log_every!r}")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], boom: BoomParams | None = None) -> RunConfig:
        """Build a config from a JSON-like mapping and validate it against ``boom`` (default
        the reference boom, :meth:`validate`), naming the field of any bad value."""
        cfg: RunConfig = _build(cls, data, "")
        cfg.validate(boom)
        return cfg

    @property
    def n_samples(self) -> int:
        """Controller samples of the run, n = duration_s / dt_control_s (the run logs n + 1)."""
        return round(self.duration_s / self.dt_control_s)

    def cost(self, n_series: int) -> tuple[int, int]:
        """(logged values, plant steps) of a run that logs ``n_series`` series: n
        (:attr:`n_samples`) controller samples, n // log_every + 1 logged samples of each
        series, :meth:`plant_steps` steps of the plant per sample (docs/model/simulation.md,
        §Sampling and integration)."""
        n = self.n_samples
        return n_series * (n // self.log_every + 1), n * self.plant_steps()[1]

    def plant_steps(self) -> tuple[PlantIntegrator, int]:
        """(integrator, steps per controller sample) of the plant: ``plant_integrator`` and
        ``plant_substeps``, or their defaults for the profile and the integrator."""
        integrator = self.plant_integrator or DEFAULT_INTEGRATOR[self.profile]
        substeps = self.plant_substeps or DEFAULT_SUBSTEPS[integrator]
        return integrator, substeps

    def effective_valves(self) -> tuple[ValveDeviation, ...]:
        """The true valves with the profile's defaults filled in."""
        return tuple(v.resolved(self.profile == "rig") for v in self.valves)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict that :meth:`from_dict` turns back into an equal config."""
        return _to_jsonable(self)  # type: ignore[no-any-return]

    def replace(self, **changes: Any) -> RunConfig:
        """A copy with some fields changed (not validated: :meth:`validate`)."""
        return dataclasses.replace(self, **changes)


# -- dict <-> dataclass -----------------------------------------------------------------------


def _to_jsonable(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple | list):
        return [_to_jsonable(v) for v in obj]
    return obj


def _number(value: Any, path: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(path, f"must be a number, got {value!r}")
    try:
        v = float(value)
    except OverflowError:  # an integer beyond the largest float
        raise ConfigError(
            path, f"must be finite, got an integer of {len(str(value))} digits"
        ) from None
    if not math.isfinite(v):
        raise ConfigError(path, f"must be finite, got {value!r}")
    return v


def _convert(tp: Any, value: Any, path: str) -> Any:
    origin = get_origin(tp)
    if origin is Literal:
        if value not in get_args(tp):
            allowed = ", ".join(repr(a) for a in get_args(tp))
            raise ConfigError(path, f"must be one of {allowed}; got {value!r}")
        return value
    if origin in (types.UnionType, typing.Union):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _convert(inner[0], value, path)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(path, f"must be an object, got {value!r}")
        return _build(tp, value, path + ".")
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConfigError(path, f"must be a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{path}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(path, f"must have {len(args)} entries, got {len(value)}")
        return tuple(_convert(a, v, f"{path}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(path, f"must be true or false, got {value!r}")
        return value
    if tp is float:
        return _number(value, path)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                value = int(value)
            else:
                raise ConfigError(path, f"must be an integer, got {value!r}")
        if not -INT_FIELD_MAX - 1 <= value <= INT_FIELD_MAX:
            raise ConfigError(path, f"must fit in a 64-bit signed integer, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(path, f"must be a string, got {value!r}")
        return value
    raise ConfigError(path, f"unsupported field type {tp!r}")  # pragma: no cover


@functools.cache
def _fields_of(cls: Any) -> tuple[dict[str, Any], frozenset[str]]:
    """A dataclass's resolved field types and the names its constructor takes."""
    return get_type_hints(cls), frozenset(f.name for f in dataclasses.fields(cls) if f.init)


def _build(cls: Any, data: Mapping[str, Any], prefix: str) -> Any:
    if not isinstance(data, Mapping):
        raise ConfigError(prefix.rstrip(".") or "config", f"must be an object, got {data!r}")
    hints, names = _fields_of(cls)
    for key in data:
        if key not in names:
            raise ConfigError(f"{prefix}{key}", f"unknown field; known: {', '.join(sorted(names))}")
    kwargs = {k: _convert(hints[k], v, f"{prefix}{k}") for k, v in data.items()}
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        # nested dataclasses validate with their own prefix; make it absolute
        if prefix and not exc.field.startswith(prefix) and "." not in exc.field:
            raise ConfigError(prefix + exc.field, exc.message) from None
        raise
