"""Simulation loop: determinism, accuracy, failure reporting, hooks and the theorems."""

from __future__ import annotations

import itertools
import math
import subprocess
import sys

import numpy as np
import pytest

from progvalve import BoomParams, ConfigError, RunConfig, simulate
from progvalve.experiments import fig3_config
from progvalve.flowmap import load_default_flowmap
from progvalve.sim import SERIES_NAMES, sensor_noise
from progvalve.truetheta import true_theta

SHORT = {"duration_s": 2.5}


def test_series_and_metrics_names() -> None:
    r = simulate({**SHORT, "profile": "ideal"})  # the ideal supply: energy = P_s × volume
    assert r.status == "done"
    expected = [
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
    ]
    assert set(expected) <= set(r.series) == set(SERIES_NAMES)
    n = len(r.series["t_s"])
    assert n == 2501 and all(len(v) == n for v in r.series.values())
    for k in ("e_max_rad", "e_final_rad", "e_rms_rad", "energy_j", "pump_volume_m3", "theta_true"):
        assert k in r.metrics
    np.testing.assert_allclose(r.series["e_rad"], r.series["q_rad"] - r.series["qd_rad"])
    # supply energy = P_s × pumped volume for a constant-pressure pump
    assert math.isclose(r.metrics["energy_j"], 6.895e6 * r.metrics["pump_volume_m3"], rel_tol=1e-9)


def test_deterministic_for_a_config() -> None:
    cfg = fig3_config("arc", 25.0, duration_s=3.0, sensor_noise_q_rad=1e-5, seed=7)
    a, b = simulate(cfg), simulate(cfg)  # the default (rig) profile
    for k in SERIES_NAMES:
        np.testing.assert_array_equal(a.series[k], b.series[k])
    c = simulate(cfg.replace(seed=8))
    assert not np.array_equal(a.series["u2_pct"], c.series["u2_pct"])


def test_sensor_noise_is_the_seeds_draw_and_runs_leave_it_alone() -> None:
    def fresh(seed: int, n: int) -> np.ndarray:
        return np.random.default_rng(seed).standard_normal(3 * (n + 1)).reshape(n + 1, 3)

    a = sensor_noise(7, 500)
    np.testing.assert_array_equal(a, fresh(7, 500))
    assert sensor_noise(7, 500) is a  # kept for the next run with the same seed and length
    assert not np.array_equal(sensor_noise(8, 500), a)
    # the rig's pressure sensors are noisy: the run reads the kept noise and must not write it
    r = simulate(fig3_config("arc", 25.0, duration_s=0.5, seed=7))
    assert r.status == "done"
    np.testing.assert_array_equal(sensor_noise(7, 500), fresh(7, 500))


def test_initial_state_at_rest_balancing_gravity() -> None:
    r = simulate({"duration_s": 0.4, "payload_kg": 25.0, "profile": "ideal"})
    # the first 0.5 s is a hold: the boom must not move (the ideal model has no leakage)
    assert np.max(np.abs(r.series["e_rad"])) < 1e-6
    assert abs(r.series["p2_pa"][0] - 1.0e6) < 1.0


def test_halving_the_step_changes_erms_below_one_percent() -> None:
    base = fig3_config("arc", 25.0, profile="ideal")
    coarse = simulate(base)
    fine = simulate(base.replace(plant_substeps=2 * base.plant_steps()[1]))
    rel = abs(coarse.metrics["e_rms_rad"] - fine.metrics["e_rms_rad"]) / fine.metrics["e_rms_rad"]
    assert rel < 0.01, rel


def test_divergent_config_fails_with_reason() -> None:
    # oil 300× stiffer than the reference makes the default plant step unstable
    r = simulate({"duration_s": 3.0, "profile": "ideal"}, boom=BoomParams(beta_e_pa=2.0e11))
    assert r.status == "failed"
    assert r.error and "t =" in r.error
    assert len(r.series["t_s"]) < 3001


def test_progress_and_cancel_hooks() -> None:
    seen: list[float] = []
    r = simulate(SHORT, progress=lambda f, row: seen.append(f), progress_every_s=0.5)
    assert r.status == "done"
    assert seen[0] == 0.0 and seen[-1] == pytest.approx(1.0) and len(seen) == 6
    calls = {"n": 0}

    def cancel() -> bool:
        calls["n"] += 1
        return calls["n"] >= 3

    r = simulate(SHORT, cancel=cancel, progress_every_s=0.5)
    assert r.status == "cancelled" and "cancelled" in (r.error or "")
    assert r.series["t_s"][-1] < 2.0


def test_bad_config_names_field() -> None:
    with pytest.raises(ConfigError, match=r"^payload_kg: "):
        simulate({"payload_kg": -1})
    with pytest.raises(ConfigError, match=r"valves\[2\]\.gain_error"):
        simulate({"valves": [{}, {}, {"gain_error": float("nan")}, {}, {}]})
    with pytest.raises(ConfigError, match=r"^duration_s: "):
        simulate({"duration_s": 0})
    with pytest.raises(ConfigError, match=r"^gains\.k2: "):
        simulate({"gains": {"k2": -1}})
    with pytest.raises(ConfigError, match=r"^payload_kg: .*45"):
        simulate({"payload_kg": 60})
    with pytest.raises(ConfigError, match=r"^controler: unknown field"):
        simulate({"controler": "arc"})


def test_config_round_trip() -> None:
    cfg = fig3_config("drc", 25.0, modes="standard")
    assert RunConfig.from_dict(cfg.to_dict()) == cfg


def _window_max(t: np.ndarray, e: np.ndarray, a: float, b: float) -> float:
    return float(np.max(np.abs(e[(t > a) & (t <= b)])))


def test_theorem_2b_parametric_uncertainty_only() -> None:
    """Constant flow offsets and an unknown payload, no fast disturbance: ARC's error at the end
    of a long dwell keeps shrinking toward 0, DRC keeps a steady error (Theorem 2B)."""
    cfg = {
        "profile": "ideal",
        "payload_kg": 25.0,
        "duration_s": 12.0,
        "flow_offset_lpm": [1.5, -1.0],
        "task": {"hold_tol_rad": 0.0},
        "trajectory": {"dwell_s": 30.0},
    }
    arc = simulate({**cfg, "controller": "arc"})
    drc = simulate({**cfg, "controller": "drc"})
    t = arc.series["t_s"]
    wa = [_window_max(t, arc.series["e_rad"], a, a + 1.0) for a in (2.5, 5.0, 8.0, 11.0)]
    wd = [_window_max(t, drc.series["e_rad"], a, a + 1.0) for a in (2.5, 5.0, 8.0, 11.0)]
    assert all(later <= earlier + 1e-9 for earlier, later in itertools.pairwise(wa)), wa
    assert wa[-1] < 1e-6
    assert wd[-1] > 1e-3 and abs(wd[-1] - wd[1]) < 0.05 * wd[1], wd
    # the off-side estimate finds the constant rod-side offset
    assert arc.series["thetaq_hat"][-1] == pytest.approx(-1.0 / 60000.0, rel=0.05)


def test_theorem_2a_transient_bound() -> None:
    """With a bounded fast disturbance, V3 stays under the bound of eq. (33).

    V3 = ½(z1² + z2² + (z3/s_F)²); the run starts 20 mrad off the reference. Tolerance for
    sampling: the bound is checked with λ reduced by 20 % (1 kHz sampling and the discrete
    adaptation make the continuous-time rate only approximately attainable).
    """
    cfg = RunConfig(
        profile="ideal",
        duration_s=3.0,
        q0_offset_rad=0.02,
        disturbance_amp_nm=30.0,
        disturbance_freq_hz=3.0,
    )
    r = simulate(cfg)
    assert r.status == "done"
    g = cfg.gains
    s = r.series
    v3 = 0.5 * (s["z1"] ** 2 + s["z2"] ** 2 + (s["z3"] / g.z3_scale_n) ** 2)
    lam = 0.8 * min(g.k1, g.k2, g.k3)
    eps = g.eps2 + g.eps3
    t = s["t_s"]
    bound = v3[0] * np.exp(-2 * lam * t) + eps / (2 * lam) * (1 - np.exp(-2 * lam * t))
    assert v3[0] > 1e-4  # the initial error is real
    assert np.all(v3 <= bound * 1.0 + 1e-12)


def test_importing_progvalve_pulls_no_web_code() -> None:
    code = (
        "import sys, progvalve, progvalve.sim, progvalve.cli; "
        "bad = [m for m in ('fastapi', 'viser', 'starlette', 'uvicorn', 'progvalve_server') "
        "if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_theta_true_on_the_ideal_profile() -> None:
    """The plant is the controller's model: θ1 = J_c/(J_c + m_L l_e²) and θ2 = T_n/J to the
    last bit (the fast disturbance is not θ2's), and θ3, θ4 are the valves' flow errors at the
    commands plus the offsets (docs/model/rig.md, §True parameters)."""
    b = BoomParams()
    off = (0.5, -0.4)
    cfg = fig3_config(
        "arc",
        25.0,
        profile="ideal",
        duration_s=4.0,
        disturbance_nm=20.0,
        disturbance_amp_nm=10.0,
        flow_offset_lpm=off,
    )
    res = simulate(cfg)
    th, s = res.metrics["theta_true"], res.series
    inertia = b.j_c_kg_m2 + 25.0 * b.l_e_m**2
    assert th["theta1"] == b.j_c_kg_m2 / inertia
    assert th["theta2"] == 20.0 / inertia
    # θ3, θ4: Q_true − Q_M at the sample plus the offset, over the final window
    ran = s["mode"] != 0
    win = ran & (s["t_s"] >= s["t_s"][ran][-1] - 0.5)
    fm = load_default_flowmap()
    p1, p2 = s["p1_pa"], s["p2_pa"]
    dps = (p1 - b.p_tank_pa, b.p_supply_pa - p1, p1 - p2, b.p_supply_pa - p2, p2 - b.p_tank_pa)
    qm = [
        np.where(s[f"u{i + 1}_pct"] > 0.0, fm.flow(dp, s[f"u{i + 1}_pct"]), 0.0)
        for i, dp in enumerate(dps)
    ]
    head = s["q1_m3_s"] + off[0] / 60000.0 - (qm[1] - qm[0] - qm[2])
    rod = s["q2_m3_s"] + off[1] / 60000.0 - (-qm[2] - qm[3] + qm[4])
    assert np.all(p1[win] > 0.0) and np.all(p2[win] > 0.0)
    assert th["theta3"] == pytest.approx(np.mean(head[win]), rel=1e-9, abs=1e-13)
    assert th["theta4"] == pytest.approx(np.mean(rod[win]), rel=1e-9, abs=1e-13)
    assert abs(th["theta3"] - off[0] / 60000.0) > 1e-6  # the Fig. 3 valves' errors count
    # exact valves: the offsets themselves, as known before the run
    exact = simulate(cfg.replace(valves=RunConfig().valves)).metrics["theta_true"]
    known = true_theta(b, cfg.replace(valves=RunConfig().valves))
    for key in ("theta3", "theta4", "thetaq"):
        assert exact[key] == pytest.approx(known[key], rel=1e-9)
    assert (exact["theta1"], exact["theta2"]) == (known["theta1"], known["theta2"])


def test_a_config_is_validated_against_the_boom_it_runs_on() -> None:
    heavy = {"payload_kg": 60.0, "duration_s": 0.2}
    with pytest.raises(ConfigError, match=r"^payload_kg: must be within 0 … 45 kg, got 60"):
        simulate(heavy)
    big = BoomParams(payload_max_kg=80.0)
    res = simulate(heavy, boom=big)
    assert res.status == "done" and res.config.payload_kg == 60.0
    # a typed config too, and the joint range is the boom's own
    assert simulate(RunConfig(payload_kg=60.0, duration_s=0.2), boom=big).status == "done"
    with pytest.raises(ConfigError, match="payload_kg"):
        RunConfig.from_dict(heavy)
    assert RunConfig.from_dict(heavy, big).payload_kg == 60.0
