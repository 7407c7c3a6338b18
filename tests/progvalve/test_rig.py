"""The rig profile (docs/model/rig.md) and the ideal profile's promise to stay bit for bit.

``data/ideal_golden.json`` holds, for a few ideal-profile runs, a SHA-256 over every series
that the engine logged before the rig profile existed, and the metrics as exact hex floats.
It was written by the engine of that time and re-recorded once, when every angle term came
to be evaluated from one sine and cosine of q (docs/model/boom.md, §Angle terms): a change of
the last bits of the kinematics and gravity terms, which the chaotic closed loop carries into
every series. Those terms are checked against the direct forms to a few units in the last
place in ``test_model_equations.py``. A config names every setting whose default has changed
since (``fig3_pid_25`` the PID gains of that time, the others ε3).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from progvalve import BoomParams, RunConfig, ValveDeviation, simulate
from progvalve.boom import arm_gravity_nm, kinematics, payload_arm_m
from progvalve.config import Plant, Sensors, TrueBoom
from progvalve.errors import ConfigError
from progvalve.experiments import fig3_valves
from progvalve.flowmap import load_default_flowmap
from progvalve.jit import python_version
from progvalve.modes import Mode, ModeParams
from progvalve.plant import RELIEF_OVERRIDE_PA, RigSetup, air_bulk_modulus_pa, chamber_rates
from progvalve.records import to_record
from progvalve.sim import SENSOR_STATE, SERIES_NAMES, SensorMemory, SensorSetup, measure
from progvalve.trajectory import TrajectoryParams
from progvalve.truetheta import true_theta

GOLDEN = json.loads((Path(__file__).parent / "data" / "ideal_golden.json").read_text())
GOLDEN_SERIES = SERIES_NAMES[: SERIES_NAMES.index("z3") + 1]
"""The series that existed before the rig profile."""
GOLDEN_METRICS = ("e_max_rad", "e_final_rad", "e_rms_rad", "energy_j", "pump_volume_m3")


def _digest(series: dict[str, Any]) -> str:
    h = hashlib.sha256()
    for n in GOLDEN_SERIES:
        h.update(n.encode())
        h.update(np.ascontiguousarray(series[n], dtype=np.float64).tobytes())
    return h.hexdigest()


@pytest.mark.parametrize("case", sorted(GOLDEN))
def test_ideal_profile_is_bit_for_bit_the_recorded_engine(case: str) -> None:
    g = GOLDEN[case]
    res = simulate({**g["config"], "profile": "ideal"})  # the configs predate the profiles
    assert res.status == g["status"]
    assert _digest(res.series) == g["sha256"]
    assert {k: float(res.metrics[k]).hex() for k in GOLDEN_METRICS} == g["metrics"]


# -- the rig profile ------------------------------------------------------------------------

QUICK = TrajectoryParams(
    q_start_rad=-0.30,
    q_end_rad=-0.15,
    a_max_rad_s2=8.0,
    jerk_max_rad_s3=200.0,
    hold_s=0.05,
    dwell_s=0.1,
)


def rig(**changes: Any) -> RunConfig:
    base: dict[str, Any] = {
        "profile": "rig",
        "duration_s": 0.5,
        "trajectory": QUICK,
        "valves": fig3_valves(),
        "payload_kg": 25.0,
    }
    return RunConfig(**(base | changes))


@pytest.mark.parametrize("controller", ["arc", "pid"])
def test_rig_compiled_equals_uncompiled(controller: str) -> None:
    cfg = rig(controller=controller, sensors=Sensors(delay_samples=2), seed=4)
    a, b = simulate(cfg), simulate(cfg, engine="python")
    assert a.status == b.status == "done"
    assert a.info["engine"] == "compiled" and b.info["engine"] == "python"
    for name in SERIES_NAMES:
        np.testing.assert_array_equal(a.series[name], b.series[name], err_msg=name)
    assert a.metrics["energy_j"] == b.metrics["energy_j"]
    assert a.metrics["theta_true"] == b.metrics["theta_true"]


def test_new_series_equal_the_true_values_on_the_ideal_profile() -> None:
    res = simulate(RunConfig(profile="ideal", duration_s=0.3, trajectory=QUICK))
    s = res.series
    for meas, true in (
        ("q_meas_rad", "q_rad"),
        ("p1_meas_pa", "p1_pa"),
        ("p2_meas_pa", "p2_pa"),
        ("qdot_est_rad_s", "qdot_rad_s"),
    ):
        np.testing.assert_array_equal(s[meas], s[true], err_msg=meas)
    assert np.all(s["ps_pa"] == BoomParams().p_supply_pa)
    for i in range(1, 6):
        np.testing.assert_array_equal(s[f"u{i}_eff_pct"], s[f"u{i}_pct"])


@pytest.mark.parametrize(("integrator", "rel_tol"), [("rk4", 1e-6), ("ros2", 1e-4)])
def test_valve_state_lags_the_command_by_its_time_constant(integrator: str, rel_tol: float) -> None:
    tau = 0.02
    valves = (ValveDeviation(lag_s=tau, hysteresis_pct=0.0),) * 5
    res = simulate(rig(valves=valves, plant_integrator=integrator))
    s = res.series
    dt = 1.0e-3
    # one sample of the exact first-order response to the held command, at every sample; one
    # ROS2 step integrates the lag explicitly (Heun's error (dt/τ)³/6 = 2e-5 of the step)
    u, ue = s["u2_pct"][:-1], s["u2_eff_pct"]
    predicted = u + (ue[:-1] - u) * np.exp(-dt / tau)
    assert np.abs(ue).max() > 5.0
    np.testing.assert_allclose(ue[1:], predicted, atol=rel_tol * np.abs(ue).max())


def test_hysteresis_is_a_play_of_its_width() -> None:
    # 0.8 s: long enough for every mode, so every valve opens and closes
    res = simulate(rig(valves=(ValveDeviation(hysteresis_pct=4.0, lag_s=0.0),) * 5, duration_s=0.8))
    s = res.series
    for i in range(1, 6):
        gap = s[f"u{i}_pct"] - s[f"u{i}_eff_pct"]
        assert np.abs(gap).max() <= 2.0 + 1e-12
        assert np.abs(gap).max() > 1.9


def test_encoder_quantisation_steps_are_the_resolution() -> None:
    res_rad = 1.0e-3
    s = simulate(rig(sensors=Sensors(q_resolution_rad=res_rad, delay_samples=0))).series
    steps = np.diff(s["q_meas_rad"])
    steps = steps[steps != 0.0]
    assert steps.size > 10
    np.testing.assert_allclose(np.abs(steps) / res_rad, np.round(np.abs(steps) / res_rad))
    assert np.abs(s["q_meas_rad"] - s["q_rad"]).max() <= 0.5 * res_rad + 1e-12
    assert np.abs(s["q_meas_rad"] - s["q_rad"]).max() > 0.4 * res_rad


def test_delay_and_estimated_velocity() -> None:
    s = simulate(rig(sensors=Sensors(q_resolution_rad=1e-6, delay_samples=3))).series
    # three samples old
    np.testing.assert_allclose(s["q_meas_rad"][3:], s["q_rad"][:-3], atol=0.6e-6)
    # the filtered derivative follows the slow move: small error against the peak speed
    est, true = s["qdot_est_rad_s"][3:], s["qdot_rad_s"][:-3]
    assert np.abs(est - true).max() < 0.1 * np.abs(true).max()


@pytest.mark.parametrize("f_hz", [0.0, 50.0, 200.0])
def test_pressure_noise_and_its_filter(f_hz: float) -> None:
    cfg = RunConfig(profile="rig", sensors=Sensors(p_filter_hz=f_hz, delay_samples=0))
    sn = SensorSetup.from_config(cfg)
    n = 4000
    noise = np.random.default_rng(1).standard_normal((n, 3))
    x = np.array([0.1, 0.0, 3.0e6, 1.0e6])
    mem = SensorMemory(np.zeros(len(SENSOR_STATE)), np.zeros((1, 4)), np.zeros(4))
    p1 = np.empty(n)
    for k in range(n):
        python_version(measure)(to_record(cfg), sn, noise, mem, x, k)
        p1[k] = mem.seen[2]
    alpha = 1.0 - np.exp(-2.0 * np.pi * f_hz * 1e-3) if f_hz > 0.0 else 1.0
    expected = 2.0e4 * np.sqrt(alpha / (2.0 - alpha))  # first-order filter of white noise
    assert abs(np.std(p1[100:]) / expected - 1.0) < 0.1
    assert abs(np.mean(p1[100:]) - 3.0e6) < 0.1 * expected


def test_check_valve_and_supply_relief() -> None:
    # a pump too small for the move: the supply sags, and never flows back into the pump
    res = simulate(rig(plant=Plant(pump_max_flow_lpm=2.0)))
    s = res.series
    assert np.all(s["pump_flow_m3_s"] >= 0.0)
    assert s["ps_pa"].min() < 0.8 * BoomParams().p_supply_pa
    assert res.metrics["energy_j"] > 0.0
    # energy counts the pump's delivery only
    full = simulate(rig(controller="pid"))
    assert np.all(full.series["pump_flow_m3_s"] >= 0.0)


def test_line_relief_caps_the_chamber_pressure() -> None:
    # the off-side set-point P0 is 1 MPa: a line relief below it must cap P2 there
    relief = 0.6e6
    s = simulate(rig(plant=Plant(line_relief_pa=relief))).series
    over = RELIEF_OVERRIDE_PA * 0.5
    assert s["p2_pa"][0] == BoomParams().p0_pa  # starts above the relief, at P0
    assert s["p2_pa"][50:].max() <= relief + over
    assert s["p2_pa"].max() > 0.9 * relief


def test_cavitation_keeps_the_void_volume() -> None:
    r = RigSetup.from_config(RunConfig(profile="rig"), BoomParams())
    rates = python_version(chamber_rates)
    # at vapour pressure and losing volume: the pressure stays, the void takes the volume
    assert rates(r, 7e8, 0.0, 0.0, 1e-3, -2e-5) == (0.0, 2e-5)
    # a void refills before the pressure rises again
    assert rates(r, 7e8, 0.0, 1e-6, 1e-3, 3e-5) == (0.0, -3e-5)
    dp, dvoid = rates(r, 7e8, 1e6, 0.0, 1e-3, 3e-5)
    assert dp > 0.0 and dvoid == 0.0
    # a run starved of supply flow (chambers cavitate) completes, pressures at or above vapour
    res = simulate(rig(plant=Plant(pump_max_flow_lpm=0.1), duration_s=0.4))
    assert res.status == "done"
    assert res.series["p1_pa"].min() >= 0.0


def test_air_lowers_the_bulk_modulus_at_low_pressure() -> None:
    beta = python_version(air_bulk_modulus_pa)
    assert beta(7e8, 1e6, 0.0) == 7e8
    low, high = beta(7e8, 2e5, 0.005), beta(7e8, 20e6, 0.005)
    assert low < 0.25 * 7e8 and high > 0.9 * 7e8


def test_friction_and_mismatch_change_the_run() -> None:
    base = simulate(rig()).metrics["e_rms_rad"]
    no_fric = simulate(rig(plant=Plant(coulomb_friction_n=0.0))).metrics["e_rms_rad"]
    exact = simulate(
        rig(plant=Plant(true_boom=TrueBoom(j_c=1.0, d_f=1.0, beta_e=1.0, v_h=1.0)))
    ).metrics["e_rms_rad"]
    assert base != no_fric and base != exact


@pytest.mark.parametrize(
    ("data", "field"),
    [
        ({"profile": "real"}, "profile"),
        ({"sensors": {"q_resolution_rad": -1.0}}, "sensors.q_resolution_rad"),
        ({"sensors": {"p_noise_pa": 1e9}}, "sensors.p_noise_pa"),
        ({"sensors": {"p_filter_hz": -1.0}}, "sensors.p_filter_hz"),
        ({"sensors": {"velocity_filter_hz": float("nan")}}, "sensors.velocity_filter_hz"),
        ({"sensors": {"delay_samples": 1.5}}, "sensors.delay_samples"),
        ({"sensors": {"delay_samples": 101}}, "sensors.delay_samples"),
        ({"profile": "rig", "plant": {"coulomb_friction_n": -1.0}}, "plant.coulomb_friction_n"),
        (
            {"profile": "rig", "plant": {"friction_velocity_m_s": 0.0}},
            "plant.friction_velocity_m_s",
        ),
        ({"profile": "rig", "plant": {"leakage_m3_s_pa": -1e-13}}, "plant.leakage_m3_s_pa"),
        ({"profile": "rig", "plant": {"air_fraction": 0.9}}, "plant.air_fraction"),
        ({"profile": "rig", "plant": {"relief_pa": 0.0}}, "plant.relief_pa"),
        ({"profile": "rig", "plant": {"pump_max_flow_lpm": 0.0}}, "plant.pump_max_flow_lpm"),
        ({"profile": "rig", "plant": {"compensator_band_pa": 0.0}}, "plant.compensator_band_pa"),
        ({"profile": "rig", "plant": {"supply_volume_m3": 0.0}}, "plant.supply_volume_m3"),
        ({"profile": "rig", "plant": {"line_relief_pa": 1e3}}, "plant.line_relief_pa"),
        ({"profile": "rig", "plant": {"true_boom": {"j_c": 0.0}}}, "plant.true_boom.j_c"),
        ({"profile": "rig", "plant": {"true_boom": {"v_h": 20}}}, "plant.true_boom.v_h"),
        ({"profile": "rig", "plant": {"true_boom": {"mass": 1}}}, "plant.true_boom.mass"),
        ({"profile": "ideal", "plant": {"air_fraction": 0.01}}, "plant.air_fraction"),
        ({"valves": [{"lag_s": -1.0}] + [{}] * 4}, "valves[0].lag_s"),
    ],
)
def test_config_refuses_bad_rig_fields_naming_them(data: dict[str, Any], field: str) -> None:
    with pytest.raises(ConfigError) as err:
        RunConfig.from_dict(data)
    assert err.value.field == field


def test_profile_defaults_and_overrides() -> None:
    cfg = RunConfig.from_dict({"profile": "rig", "valves": [{"lag_s": 0.0}] + [{}] * 4})
    v = cfg.effective_valves()
    assert (v[0].lag_s, v[1].lag_s, v[1].hysteresis_pct) == (0.0, 0.006, 2.0)
    assert RunConfig(profile="ideal").effective_valves()[0].lag_s == 0.0
    assert RunConfig.from_dict(cfg.to_dict()) == cfg
    # the rig is the default profile, of the library and of a config read from JSON
    assert RunConfig().profile == RunConfig.from_dict({}).profile == "rig"
    assert RunConfig().effective_valves()[0].lag_s == 0.006


def test_hold_settle_zero_disables_hold() -> None:
    # dwells longer than the task level's preview, so that the boom settles into HOLD
    slow = dataclasses.replace(QUICK, dwell_s=0.5)
    base: dict[str, Any] = {"profile": "ideal", "duration_s": 1.4, "trajectory": slow}
    held = simulate(RunConfig(**base)).series["mode"]
    never = simulate(RunConfig(**base, task=ModeParams(hold_settle_s=0.0))).series["mode"]
    # every run starts in HOLD; what matters is HOLD after the first motion
    first = int(np.argmax(never != Mode.HOLD))
    assert first > 0 and np.any(held[first:] == Mode.HOLD)
    assert not np.any(never[first:] == Mode.HOLD)


# -- the true parameters (docs/model/rig.md, §True parameters) -------------------------------

P_ATM = 101325.0


def final_window(s: dict[str, np.ndarray], *, regulated: bool = False) -> Any:
    """The samples of the last 0.5 s in which the valve level (or the regulator) ran."""
    ran = s["mode"] != Mode.HOLD
    if regulated:
        ran &= s["mode"] != Mode.HSRE
    assert ran.any()
    t = s["t_s"]
    return ran & (t >= t[ran][-1] - 0.5)


def catalogue_chamber_flows(s: dict[str, np.ndarray], b: BoomParams) -> tuple[Any, Any]:
    """Q1M, Q2M of eq. (4)-(5): the catalogue map's flows at the commands, the true chamber
    pressures and the nominal supply pressure."""
    fm = load_default_flowmap()
    p1, p2 = s["p1_pa"], s["p2_pa"]
    dps = (p1 - b.p_tank_pa, b.p_supply_pa - p1, p1 - p2, b.p_supply_pa - p2, p2 - b.p_tank_pa)
    qm = [
        np.where(s[f"u{i + 1}_pct"] > 0.0, fm.flow(dp, s[f"u{i + 1}_pct"]), 0.0)
        for i, dp in enumerate(dps)
    ]
    return qm[1] - qm[0] - qm[2], -qm[2] - qm[3] + qm[4]


def test_theta1_true_is_the_plants_inertia_ratio() -> None:
    b = BoomParams()
    m_kg = 25.0
    res = simulate(rig(duration_s=0.05))
    assert res.metrics["theta_true"]["theta1"] == pytest.approx(
        b.j_c_kg_m2 / (1.1 * b.j_c_kg_m2 + m_kg * b.l_e_m**2), rel=1e-12
    )
    heavy = rig(duration_s=0.05, plant=Plant(true_boom=TrueBoom(j_c=1.6)))
    expected = b.j_c_kg_m2 / (1.6 * b.j_c_kg_m2 + m_kg * b.l_e_m**2)
    assert simulate(heavy).metrics["theta_true"]["theta1"] == pytest.approx(expected, rel=1e-12)
    assert true_theta(b, heavy)["theta1"] == pytest.approx(expected, rel=1e-12)
    # the rest depends on the motion: known only from the run
    assert true_theta(b, heavy)["theta2"] is None and true_theta(b, heavy)["theta3"] is None


def test_theta_true_closes_the_controllers_model_on_the_rig() -> None:
    """θ2 closes q̈ = θ1 ψ + θ2 − w (eq. 15) with the true acceleration, and θ3, θ4 the two
    pressure equations with the true pressure rates, each written out here from the rig's
    equations (friction, mismatch, air, leakage) and averaged over the final window."""
    t_n, off = 20.0, (0.4, -0.3)
    cfg = rig(disturbance_nm=t_n, disturbance_amp_nm=15.0, flow_offset_lpm=off, seed=3)
    res = simulate(cfg)
    assert res.status == "done"
    th, s = res.metrics["theta_true"], res.series
    b, bt = BoomParams(), TrueBoom().apply(BoomParams())
    m_kg, g = cfg.payload_kg, 9.81
    win = final_window(s)
    assert win.sum() > 100
    q, qdot, p1, p2 = s["q_rad"], s["qdot_rad_s"], s["p1_pa"], s["p2_pa"]
    kin_n = [kinematics(b, v) for v in q]
    kin_t = [kinematics(bt, v) for v in q]
    jp = np.array([k.dxdq_m for k in kin_n])
    xdot = jp * qdot
    p_l = p1 * b.a1_m2 - p2 * b.a2_m2
    g_c = np.array([arm_gravity_nm(b, v) for v in q])
    l_g = np.array([payload_arm_m(b, v) for v in q])
    # the true acceleration: eq. (1) of the true machine with the seal friction, T_n only
    friction = 300.0 * np.tanh(xdot / 1.0e-3)
    j_true = bt.j_c_kg_m2 + m_kg * b.l_e_m**2
    qddot = (jp * p_l - g_c - m_kg * g * l_g - bt.d_f_nms_rad * qdot + t_n - jp * friction) / j_true
    # the controller's model
    w = g * l_g / b.l_e_m**2
    psi = (jp * p_l - g_c - b.d_f_nms_rad * qdot) / b.j_c_kg_m2 + w
    theta1 = b.j_c_kg_m2 / j_true
    assert th["theta1"] == pytest.approx(theta1, rel=1e-12)
    assert th["theta2"] == pytest.approx(np.mean((qddot - theta1 * psi + w)[win]), rel=1e-9)
    assert abs(th["theta2"] - t_n / j_true) > 0.01  # the mismatch and the friction count
    # the true pressure rates: air-laden oil, true volumes, leakage (no relief reached); a
    # chamber at vapour pressure is left out
    assert max(p1.max(), p2.max()) < 21.0e6
    head, rod = win & (p1 > 0.0), win & (p2 > 0.0)
    assert head.sum() > 100 and rod.sum() > 100

    def beta(p: np.ndarray) -> Any:
        p_abs = np.maximum(p, 0.0) + P_ATM
        r = 0.005 * P_ATM / p_abs
        return bt.beta_e_pa * (1.0 + r) / (1.0 + r * bt.beta_e_pa / p_abs)

    leak = 1.0e-13 * (p1 - p2)
    q1, q2 = s["q1_m3_s"] + off[0] / 60000.0, s["q2_m3_s"] + off[1] / 60000.0
    dp1 = beta(p1) / np.array([k.v1_m3 for k in kin_t]) * (-b.a1_m2 * xdot + q1 - leak)
    dp2 = beta(p2) / np.array([k.v2_m3 for k in kin_t]) * (b.a2_m2 * xdot - (q2 - leak))
    v1 = np.array([k.v1_m3 for k in kin_n])
    v2 = np.array([k.v2_m3 for k in kin_n])
    q1m, q2m = catalogue_chamber_flows(s, b)
    theta3 = v1 / b.beta_e_pa * dp1 + b.a1_m2 * xdot - q1m
    theta4 = -v2 / b.beta_e_pa * dp2 + b.a2_m2 * xdot - q2m
    assert th["theta3"] == pytest.approx(np.mean(theta3[head]), rel=1e-9, abs=1e-13)
    assert th["theta4"] == pytest.approx(np.mean(theta4[rod]), rel=1e-9, abs=1e-13)
    reg = final_window(s, regulated=True) & (p2 > 0.0)
    assert th["thetaq"] == pytest.approx(np.mean(theta4[reg]), rel=1e-9, abs=1e-13)
    # and on both engines alike
    assert simulate(cfg, engine="python").metrics["theta_true"] == th
