"""Per-valve gain-correction adaptation in place of the lumped θ3, θ4 (online calibration)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from progvalve import simulate
from progvalve.boom import BoomParams
from progvalve.config import Adaptation
from progvalve.experiments import fig3_config
from progvalve.flowmap import load_default_flowmap
from progvalve.modes import Mode, allocate

FM = (load_default_flowmap(),) * 5


@settings(max_examples=100, deadline=None)
@given(
    mode=st.sampled_from(list(Mode)),
    q1=st.floats(-6e-4, 6e-4),
    q2=st.floats(-4e-4, 4e-4),
    p1=st.floats(1e5, 6.5e6),
    p2=st.floats(1e5, 6.5e6),
)
def test_unit_gains_allocate_exactly_like_the_catalogue(mode, q1, q2, p1, p2) -> None:
    b = BoomParams()
    assert allocate(mode, q1, q2, p1, p2, b, FM, (1.0,) * 5) == allocate(
        mode, q1, q2, p1, p2, b, FM
    )


def test_scaled_gain_opens_a_weaker_valve_further() -> None:
    b = BoomParams()
    u_nom = allocate(Mode.SE, 3e-4, 1e-4, 3e6, 1e6, b, FM)
    u_weak = allocate(Mode.SE, 3e-4, 1e-4, 3e6, 1e6, b, FM, (1.0, 0.8, 1.0, 1.0, 1.0))
    assert u_weak[1] > u_nom[1] and u_weak[4] == u_nom[4]
    # the weaker valve, opened further, passes the flow the nominal one passed
    assert np.isclose(
        0.8 * FM[1].flow_scalar(b.p_supply_pa - 3e6, u_weak[1]),
        FM[1].flow_scalar(b.p_supply_pa - 3e6, u_nom[1]),
    )


def test_per_valve_adaptation_in_fig3() -> None:
    for m in (0.0, 25.0):
        cfg = fig3_config("arc", m, profile="ideal")  # the ideal model's fig3 floors
        per = simulate(cfg.replace(adaptation=Adaptation(flow_errors="per_valve")))
        assert per.status == "done"
        # each valve's gain and shift are estimated (its series leave the catalogue's 0);
        # the lumped θ̂3, θ̂4, θ̂_Q keep only what the valves' model leaves, within their bounds
        s = per.series
        learnt = per.metrics["valve_learnt_s"]
        for i in (1, 2, 3):  # the valves the auto modes open wide
            assert np.any(s[f"v{i}_gain_hat"] != 0.0) and np.any(s[f"v{i}_shift_hat_pct"] != 0.0)
            assert learnt[i - 1] > 0.5
        for i in (4, 5):  # never open over their linear range: the catalogue's, and said so
            assert np.all(s[f"v{i}_gain_hat"] == 0.0) and np.all(s[f"v{i}_shift_hat_pct"] == 0.0)
            assert learnt[i - 1] == 0.0
        tb = per.metrics["theta_bounds"]
        for j, name in ((2, "theta3_hat"), (3, "theta4_hat")):
            assert np.all((tb["lo"][j] <= s[name]) & (s[name] <= tb["hi"][j])), name
        assert np.all((tb["q"][0] <= s["thetaq_hat"]) & (s["thetaq_hat"] <= tb["q"][1]))
        assert per.metrics["e_final_rad"] <= 0.003 and per.metrics["e_max_rad"] <= 0.03


def test_per_valve_estimates_reported_and_bounded() -> None:
    res = simulate(
        fig3_config("arc", 0.0, duration_s=4.0).replace(
            adaptation=Adaptation(flow_errors="per_valve")
        )
    )
    c = res.metrics["valve_gain_hat"]
    assert len(c) == 5 and all(abs(v) <= 0.3 for v in c) and any(v != 0.0 for v in c)


def test_per_valve_runs_on_both_engines_alike() -> None:
    cfg = fig3_config("arc", 0.0, duration_s=0.8).replace(
        adaptation=Adaptation(flow_errors="per_valve")
    )
    a, b = simulate(cfg), simulate(cfg, engine="python")
    assert a.metrics == b.metrics and "valve_gain_hat" in a.metrics
    for name, series in a.series.items():
        np.testing.assert_array_equal(series, b.series[name], err_msg=name)
