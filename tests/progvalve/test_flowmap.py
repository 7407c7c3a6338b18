"""Flow map: parsing, interpolation, inverse and CSV round trip
(docs/model/flowmaps.md, §Flow maps)."""

from __future__ import annotations

import csv
import dataclasses
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

from progvalve.errors import FlowMapError
from progvalve.flowmap import (
    FlowMap,
    default_flowmap_paths,
    load_default_flowmap,
    load_flowmap_csv,
    parse_flowmap_csv,
)
from progvalve.units import M3_S_PER_GPM, M3_S_PER_LPM, PA_PER_BAR, PA_PER_MPA, PA_PER_PSI

REPO_CSV = Path(__file__).resolve().parents[2] / "data" / "flowmaps" / "generic-poppet-30lpm.csv"
DEFAULT_TEXT = REPO_CSV.read_text(encoding="utf-8")
HEADER_LINE = 5  # four comment lines, then the header; data rows start at line 6

FM = load_default_flowmap()
DP_MIN = float(FM.dp_pa[0])
DP_MAX = float(FM.dp_pa[-1])
D_REG = FM.dp_reg_pa
LPM = M3_S_PER_LPM
BAR = PA_PER_BAR

props = settings(database=None, deadline=None, max_examples=200)


def _golden() -> dict[tuple[float, float], float]:
    """(dp_bar, command_pct) -> q_lpm, read from the CSV independently of the parser."""
    rows = csv.reader(
        line for line in DEFAULT_TEXT.splitlines() if line and not line.startswith("#")
    )
    next(rows)
    return {(float(dp), float(u)): float(q) for u, dp, q in rows}


GOLDEN = _golden()


def _with_line(text: str, line_no: int, new: str | None) -> str:
    """``text`` with 1-based line ``line_no`` replaced by ``new`` (deleted if None)."""
    lines = text.splitlines()
    if new is None:
        del lines[line_no - 1]
    else:
        lines[line_no - 1] = new
    return "\n".join(lines) + "\n"


def _small_csv(rows: Sequence[tuple[float, float, float]]) -> str:
    return "command_pct,dp_bar,q_lpm\n" + "".join(f"{u},{dp},{q}\n" for u, dp, q in rows)


def _assert_same_grid(a: FlowMap, b: FlowMap) -> None:
    assert_allclose(a.command_pct, b.command_pct, rtol=1e-9, atol=0.0)
    assert_allclose(a.dp_pa, b.dp_pa, rtol=1e-9, atol=0.0)
    assert_allclose(a.q_m3_s, b.q_m3_s, rtol=1e-9, atol=0.0)


# ------------------------------------------------------------------------------ default map


def test_default_map_grid_and_ratings() -> None:
    assert FM.name == "generic-poppet-30lpm"
    assert FM.dp_pa.shape == (7,)
    assert FM.command_pct.shape == (21,)
    assert FM.q_m3_s.shape == (7, 21)
    assert_allclose(FM.dp_pa / BAR, [3.5, 7, 14, 28, 42, 56, 69])
    assert_allclose(FM.command_pct, np.arange(0.0, 101.0, 5.0))
    assert FM.flow_scalar(14 * BAR, 100.0) == pytest.approx(30.0 * LPM, rel=1e-12)
    assert_allclose(FM.cracking_pct, np.full(7, 30.0))
    assert FM.cracking_command_pct == 30.0
    assert FM.cracking_pct_max == 30.0
    assert any("SYNTHETIC" in c for c in FM.comments)
    assert all(not c.startswith("#") for c in FM.comments)


def test_default_map_records_its_flow_force_droop_as_a_warning() -> None:
    (warning,) = FM.warnings
    assert "command_pct = 35" in warning
    assert "line 118" in warning and "line 139" in warning


def test_package_copy_equals_repo_data() -> None:
    (path,) = [p for p in default_flowmap_paths() if p.name == "generic-poppet-30lpm.csv"]
    assert path.read_bytes() == REPO_CSV.read_bytes()
    assert load_default_flowmap() is FM  # loaded once


def test_load_flowmap_csv_from_path() -> None:
    fm = load_flowmap_csv(REPO_CSV)
    assert fm.name == "generic-poppet-30lpm"
    _assert_same_grid(fm, FM)


def test_arrays_are_read_only() -> None:
    for arr in (FM.command_pct, FM.dp_pa, FM.q_m3_s, FM.cracking_pct):
        with pytest.raises(ValueError, match="read-only"):
            arr[0] = 1.0


def test_construction_copies_its_inputs() -> None:
    q = FM.q_m3_s.copy()
    fm = FlowMap("copy", FM.command_pct, FM.dp_pa, q)
    q[:] = 0.0
    assert fm.q_m3_s[2, -1] == FM.q_m3_s[2, -1]


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"command_pct": np.arange(0.0, 101.0, 5.0)[::-1].copy()}, "command_pct.*ascending"),
        ({"dp_pa": -FM.dp_pa}, "dp_pa.*> 0"),
        ({"q_m3_s": FM.q_m3_s[:, :-1]}, "q_m3_s.*shape"),
        ({"q_m3_s": -FM.q_m3_s}, "q_m3_s.*>= 0"),
        ({"q_m3_s": FM.q_m3_s[:, ::-1]}, "q_m3_s.*non-decreasing"),
        ({"dp_reg_pa": 0.0}, "dp_reg_pa.*> 0"),
        ({"dp_reg_pa": math.nan}, "dp_reg_pa"),
    ],
)
def test_direct_construction_validates(change: dict[str, object], match: str) -> None:
    with pytest.raises(FlowMapError, match=match):
        dataclasses.replace(FM, **change)  # type: ignore[arg-type]


def test_replace_recomputes_the_laminar_branch() -> None:
    fm = dataclasses.replace(FM, dp_reg_pa=1.0e4)
    # 0.2 bar is inside the default branch but on the square root for d = 0.1 bar
    expected = FM.flow_scalar(DP_MIN, 60.0) * math.sqrt(0.2e5 / DP_MIN)
    assert fm.flow_scalar(0.2e5, 60.0) == pytest.approx(expected, rel=1e-12)
    assert FM.flow_scalar(0.2e5, 60.0) != pytest.approx(expected, rel=1e-3)


# ------------------------------------------------------------------------------ golden values


def test_on_grid_points_equal_the_csv() -> None:
    for (dp_bar, u), q_lpm in GOLDEN.items():
        assert FM.flow_scalar(dp_bar * BAR, u) == pytest.approx(q_lpm * LPM, rel=1e-12, abs=0.0)
    dp_pa = np.array([k[0] for k in GOLDEN]) * BAR
    u_pct = np.array([k[1] for k in GOLDEN])
    assert_allclose(
        FM.flow(dp_pa, u_pct), np.array(list(GOLDEN.values())) * LPM, rtol=1e-12, atol=0
    )


def test_midpoint_between_commands_is_the_average() -> None:
    for dp_bar in (3.5, 7.0, 28.0, 69.0):
        expected = 0.5 * (GOLDEN[(dp_bar, 50.0)] + GOLDEN[(dp_bar, 55.0)]) * LPM
        assert FM.flow_scalar(dp_bar * BAR, 52.5) == pytest.approx(expected, rel=1e-12)


def test_between_curves_conductance_is_linear_in_dp() -> None:
    # 10 bar lies 3/7 of the way from the 7 bar curve to the 14 bar curve
    k7 = GOLDEN[(7.0, 50.0)] * LPM / math.sqrt(7.0e5)
    k14 = GOLDEN[(14.0, 50.0)] * LPM / math.sqrt(14.0e5)
    expected = (4.0 / 7.0 * k7 + 3.0 / 7.0 * k14) * math.sqrt(10.0e5)
    assert FM.flow_scalar(10.0e5, 50.0) == pytest.approx(expected, rel=1e-12)
    # by hand: 4.49 L/min at 7 bar and 6.15 at 14 bar give 5.2942 L/min at 10 bar, not the
    # 5.2014 of interpolating the flow itself linearly
    assert expected / LPM == pytest.approx(5.2942, abs=1e-4)
    # off-grid in both directions: conductance blend of the command midpoints
    k7m = 0.5 * (GOLDEN[(7.0, 50.0)] + GOLDEN[(7.0, 55.0)]) * LPM / math.sqrt(7.0e5)
    k14m = 0.5 * (GOLDEN[(14.0, 50.0)] + GOLDEN[(14.0, 55.0)]) * LPM / math.sqrt(14.0e5)
    expected_m = (4.0 / 7.0 * k7m + 3.0 / 7.0 * k14m) * math.sqrt(10.0e5)
    assert FM.flow_scalar(10.0e5, 52.5) == pytest.approx(expected_m, rel=1e-12)


@pytest.mark.parametrize("u", [32.0, 35.0, 52.5, 77.0, 100.0])
def test_outside_the_dp_range_the_edge_curve_scales_with_sqrt(u: float) -> None:
    assert FM.flow_scalar(4.0 * DP_MAX, u) == pytest.approx(2.0 * FM.flow_scalar(DP_MAX, u))
    assert DP_MIN / 4.0 > D_REG
    assert FM.flow_scalar(DP_MIN / 4.0, u) == pytest.approx(0.5 * FM.flow_scalar(DP_MIN, u))


def test_commands_are_clipped_to_0_100() -> None:
    assert FM.flow_scalar(20 * BAR, 130.0) == FM.flow_scalar(20 * BAR, 100.0)
    assert FM.flow_scalar(20 * BAR, -20.0) == 0.0
    assert FM.max_flow_scalar(20 * BAR) == FM.flow_scalar(20 * BAR, 100.0)
    assert FM.max_flow(np.array([20 * BAR]))[0] == FM.max_flow_scalar(20 * BAR)


# ------------------------------------------------------------------------------ around ΔP = 0


@pytest.mark.parametrize("u", [35.0, 60.0, 100.0])
def test_reverse_flow_is_odd_in_dp(u: float) -> None:
    for dp in (1.0, 0.3 * D_REG, D_REG, 5 * BAR, 20 * BAR, 300 * BAR):
        assert FM.flow_scalar(-dp, u) == -FM.flow_scalar(dp, u)
    assert FM.flow_scalar(0.0, u) == 0.0
    assert FM.flow(0.0, u) == 0.0


@pytest.mark.parametrize("u", [35.0, 60.0, 100.0])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_laminar_branch_is_smooth_at_its_edge(u: float, sign: float) -> None:
    d = sign * D_REG
    inside = FM.flow_scalar(d * (1.0 - 1e-12), u)
    outside = FM.flow_scalar(d * (1.0 + 1e-12), u)
    assert inside == pytest.approx(outside, rel=1e-9)
    # one-sided slopes agree (C¹): a kink would differ by O(1), curvature only by O(h/d)
    h = 1e-4 * D_REG
    left = (FM.flow_scalar(d, u) - FM.flow_scalar(d - h, u)) / h
    right = (FM.flow_scalar(d + h, u) - FM.flow_scalar(d, u)) / h
    assert left == pytest.approx(right, rel=1e-3)
    # and the slope at the edge is that of the square root, K/(2√d)
    k = FM.flow_scalar(DP_MIN, u) / math.sqrt(DP_MIN)
    assert left == pytest.approx(k / (2.0 * math.sqrt(D_REG)), rel=1e-3)


def test_laminar_branch_has_a_finite_slope_at_zero_and_is_monotone() -> None:
    k = FM.flow_scalar(DP_MIN, 60.0) / math.sqrt(DP_MIN)
    slope0 = FM.flow_scalar(1e-3, 60.0) / 1e-3
    assert slope0 == pytest.approx(1.25 * k / math.sqrt(D_REG), rel=1e-9)
    dp = np.linspace(-2 * D_REG, 2 * D_REG, 4001)
    assert np.all(np.diff(FM.flow(dp, 60.0)) > 0.0)


# ------------------------------------------------------------------------------ properties

commands = st.floats(-10.0, 110.0)
grid_commands = st.sampled_from([float(c) for c in FM.command_pct])
dps = st.floats(-300 * BAR, 300 * BAR)
grid_dps = st.sampled_from([s * float(d) for d in FM.dp_pa for s in (1.0, -1.0)])
any_dp = st.one_of(dps, grid_dps, st.just(0.0), st.floats(-2 * D_REG, 2 * D_REG))
any_u = st.one_of(commands, grid_commands)
extreme = st.sampled_from([math.inf, -math.inf, 1e300, -1e300, 5e-324, -5e-324])


def _same(a: float, b: float) -> bool:
    return a == b or (math.isnan(a) and math.isnan(b))


@props
@given(dp=any_dp, u1=any_u, u2=any_u)
def test_flow_is_monotone_in_command(dp: float, u1: float, u2: float) -> None:
    lo, hi = min(u1, u2), max(u1, u2)
    q_lo, q_hi = FM.flow_scalar(dp, lo), FM.flow_scalar(dp, hi)
    if dp >= 0.0:
        assert q_lo <= q_hi
    else:
        assert q_lo >= q_hi


@props
@given(dp=any_dp, u=any_u)
def test_flow_sign_follows_dp(dp: float, u: float) -> None:
    q = FM.flow_scalar(dp, u)
    assert math.copysign(1.0, q) == math.copysign(1.0, dp) or q == 0.0
    if abs(dp) > 1e-300 and u > FM.cracking_pct_max:  # (below, the flow underflows to 0)
        assert q != 0.0 and (q > 0.0) == (dp > 0.0)


@props
@given(dp=any_dp, u=st.floats(-10.0, FM.cracking_command_pct))
def test_flow_is_zero_at_or_below_cracking(dp: float, u: float) -> None:
    assert FM.flow_scalar(dp, u) == 0.0
    assert FM.flow(dp, u) == 0.0


@props
@given(
    dp=st.lists(st.one_of(any_dp, extreme), min_size=1, max_size=20),
    u=st.lists(st.one_of(any_u, extreme), min_size=1, max_size=20),
)
def test_scalar_and_vectorised_flow_agree_exactly(dp: list[float], u: list[float]) -> None:
    grid = FM.flow(np.array(dp)[:, None], np.array(u)[None, :])
    assert grid.shape == (len(dp), len(u))
    for i, d in enumerate(dp):
        for j, c in enumerate(u):
            assert _same(float(grid[i, j]), FM.flow_scalar(d, c))


@props
@given(
    q=st.lists(st.one_of(st.floats(-1.2e-3, 1.2e-3), extreme), min_size=1, max_size=20),
    dp=st.lists(st.one_of(any_dp, extreme), min_size=1, max_size=20),
)
def test_scalar_and_vectorised_inverse_agree_exactly(q: list[float], dp: list[float]) -> None:
    grid = FM.command_for_flow(np.array(q)[:, None], np.array(dp)[None, :])
    assert grid.shape == (len(q), len(dp))
    for i, a in enumerate(q):
        for j, b in enumerate(dp):
            assert _same(float(grid[i, j]), FM.command_for_flow_scalar(a, b))


def test_nan_propagates_through_both_paths() -> None:
    assert math.isnan(FM.flow_scalar(math.nan, 50.0))
    assert math.isnan(FM.flow_scalar(10 * BAR, math.nan))
    assert np.isnan(FM.flow(np.array([math.nan, 10 * BAR]), np.array([50.0, math.nan]))).all()
    assert math.isnan(FM.command_for_flow_scalar(math.nan, 10 * BAR))
    assert math.isnan(FM.command_for_flow_scalar(1e-4, math.nan))
    assert np.isnan(FM.command_for_flow(np.array([math.nan, 1e-4]), [10 * BAR, math.nan])).all()


dp_magnitudes = st.floats(1 * BAR, 100 * BAR)
signs = st.sampled_from([1.0, -1.0])


@props
@given(u=st.floats(FM.cracking_pct_max + 0.5, 100.0, exclude_max=True), a=dp_magnitudes, s=signs)
def test_inverse_of_forward_is_identity_above_cracking(u: float, a: float, s: float) -> None:
    dp = s * a
    q = FM.flow_scalar(dp, u)
    assert FM.command_for_flow_scalar(q, dp) == pytest.approx(u, abs=1e-6)
    assert FM.command_for_flow(q, dp) == pytest.approx(u, abs=1e-6)


@props
@given(
    frac=st.floats(1e-12, 1.0, exclude_max=True),
    a=st.one_of(dp_magnitudes, st.floats(1e3, 300 * BAR)),
    s=signs,
)
def test_forward_of_inverse_is_identity_below_max_flow(frac: float, a: float, s: float) -> None:
    dp = s * a
    q = frac * FM.max_flow_scalar(dp)
    u = FM.command_for_flow_scalar(q, dp)
    assert FM.cracking_command_pct <= u <= 100.0
    # to rounding, plus the flow of one ulp of the command (it matters just above cracking)
    assert FM.flow_scalar(dp, u) == pytest.approx(q, rel=1e-12, abs=1e-14 * abs(q) / frac)
    # the smallest such command: a little less does not deliver q
    assert abs(FM.flow_scalar(dp, u - 1e-6)) < abs(q)


@props
@given(a=st.floats(1e3, 300 * BAR), s=signs, excess=st.floats(1.0, 10.0, exclude_min=True))
def test_inverse_saturates_and_closes(a: float, s: float, excess: float) -> None:
    dp = s * a
    q_max = FM.max_flow_scalar(dp)
    assert FM.command_for_flow_scalar(excess * q_max, dp) == 100.0
    assert FM.command_for_flow_scalar(-q_max / excess, dp) == 0.0  # opposite sign
    assert FM.command_for_flow_scalar(0.0, dp) == 0.0
    assert FM.command_for_flow_scalar(q_max / excess, 0.0) == 0.0


# ------------------------------------------------------------------------------ unit variants


def _rewritten(header: str, convert: tuple[float, float, float]) -> str:
    """The default map with its numbers multiplied by ``convert`` under a new header."""
    lines = [f"# {c}" for c in FM.comments] + [header]
    for (dp_bar, u), q_lpm in GOLDEN.items():
        a, b, c = convert
        lines.append(f"{u * a!r},{dp_bar * b!r},{q_lpm * c!r}")
    return "\n".join(lines) + "\n"


def test_psi_and_gpm_give_the_same_grid() -> None:
    text = _rewritten("command_pct,dp_psi,q_gpm", (1.0, BAR / PA_PER_PSI, LPM / M3_S_PER_GPM))
    _assert_same_grid(parse_flowmap_csv(text, name="us"), FM)


def test_mpa_gives_the_same_grid() -> None:
    text = _rewritten("command_pct,dp_mpa,q_lpm", (1.0, BAR / PA_PER_MPA, 1.0))
    _assert_same_grid(parse_flowmap_csv(text, name="mpa"), FM)


def test_current_ma_gives_the_same_grid() -> None:
    text = _rewritten("current_ma,dp_bar,q_lpm", (800.0 / 100.0, 1.0, 1.0))
    fm = parse_flowmap_csv(text.encode(), name="ma", max_current_ma=800.0)
    _assert_same_grid(fm, FM)
    with pytest.raises(FlowMapError, match=r"line 5, column 'current_ma': .*max_current_ma"):
        parse_flowmap_csv(text, name="ma")
    with pytest.raises(
        FlowMapError, match=r"line 22, column 'current_ma': command 640 is outside \[0, 600\]"
    ):
        parse_flowmap_csv(text, name="ma", max_current_ma=600.0)


def test_header_case_spaces_extra_columns_order_bom_and_crlf() -> None:
    lines = ["# comment", " Q_LPM , note ,DP_Bar,  Command_Pct "]
    for (dp_bar, u), q_lpm in reversed(list(GOLDEN.items())):
        lines.append(f"{q_lpm},x,{dp_bar},{u}")
    data = ("\r\n".join(lines) + "\r\n\r\n").encode("utf-8-sig")
    fm = parse_flowmap_csv(data, name="shuffled")
    _assert_same_grid(fm, FM)
    assert fm.comments == ("comment",)


# ------------------------------------------------------------------------------ bad files


@pytest.mark.parametrize(
    ("line_no", "new", "match", "line"),
    [
        (5, "command_pct,dp_bar,flow", r"line 5: missing .*flow \(q_lpm or q_gpm\)", 5),
        (5, "u;dp;q", r"line 5: missing .*separated by commas", 5),
        (5, "command_pct,dp_bar,dp_psi,q_lpm", r"line 5: several pressure drop columns", 5),
        (13, "35,3.5,abc", r"line 13, column 'q_lpm': not a number: 'abc'", 13),
        (13, "35,3.5,1_0", r"line 13, column 'q_lpm': not a number", 13),
        (13, "35,3.5,nan", r"line 13, column 'q_lpm': non-finite", 13),
        (13, "35,inf,0.56", r"line 13, column 'dp_bar': non-finite", 13),
        (13, "35,3.5,1e999", r"line 13, column 'q_lpm': non-finite", 13),
        (
            13,
            "120,3.5,0.56",
            r"line 13, column 'command_pct': command 120 is outside \[0, 100\]",
            13,
        ),
        (6, "0,0,0.0", r"line 6, column 'dp_bar': pressure drop must be > 0", 6),
        (13, "35,3.5,-0.56", r"line 13, column 'q_lpm': flow must be >= 0", 13),
        (13, "35,3.5", r"line 13: expected 3 fields", 13),
        (13, "35,3.5,0.56,9", r"line 13: expected 3 fields", 13),
        (13, '35,"3.5,0.56', r"line 13: malformed CSV", 13),
        (
            13,
            "30,3.5,0.0",
            r"line 13, column 'command_pct': duplicate .*first given on line 12",
            13,
        ),
        (13, None, r"line 6, column 'command_pct': not a full grid.*dp_bar = 3.5 .*= 35", 6),
        (14, "40,3.5,0.5", r"line 14, column 'q_lpm': flow decreases with command", 14),
    ],
)
def test_bad_rows_name_line_and_column(
    line_no: int, new: str | None, match: str, line: int
) -> None:
    with pytest.raises(FlowMapError, match=match) as info:
        parse_flowmap_csv(_with_line(DEFAULT_TEXT, line_no, new), name="bad")
    assert info.value.line == line


def test_one_curve_only() -> None:
    text = "\n".join(DEFAULT_TEXT.splitlines()[: HEADER_LINE + 21]) + "\n"
    with pytest.raises(FlowMapError, match=r"column 'dp_bar': only 1 pressure-drop curve"):
        parse_flowmap_csv(text, name="bad")


def test_two_commands_only() -> None:
    text = _small_csv([(0, 1, 0), (100, 1, 5), (0, 2, 0), (100, 2, 7)])
    with pytest.raises(FlowMapError, match=r"column 'command_pct': only 2 commands"):
        parse_flowmap_csv(text, name="bad")


def test_size_and_row_limits() -> None:
    with pytest.raises(FlowMapError, match=r"more than the limit of 1000 bytes"):
        parse_flowmap_csv(DEFAULT_TEXT, name="big", max_bytes=1000)
    with pytest.raises(FlowMapError, match=r"line 106: more than 100 data rows") as info:
        parse_flowmap_csv(DEFAULT_TEXT.encode(), name="long", max_rows=100)
    assert info.value.line == HEADER_LINE + 101
    assert parse_flowmap_csv(DEFAULT_TEXT, name="ok", max_rows=147).q_m3_s.shape == (7, 21)


@pytest.mark.parametrize("data", [b"", "", "\n\n", "# only a comment\n  \n"])
def test_empty_file(data: bytes | str) -> None:
    with pytest.raises(FlowMapError, match=r"empty flow map: no header row"):
        parse_flowmap_csv(data, name="empty")


def test_header_without_rows() -> None:
    with pytest.raises(FlowMapError, match=r"line 2: no data rows"):
        parse_flowmap_csv("# c\ncommand_pct,dp_bar,q_lpm\n\n", name="empty")


def test_bad_encoding_names_the_line() -> None:
    data = b"command_pct,dp_bar,q_lpm\n0,1,0\n50,1,\xff\n"
    with pytest.raises(FlowMapError, match=r"line 3: not valid UTF-8 \(byte 0xff") as info:
        parse_flowmap_csv(data, name="latin")
    assert info.value.line == 3
    assert info.value.column is None
    with pytest.raises(FlowMapError, match=r"not valid UTF-8"):
        parse_flowmap_csv("caf\u00e9".encode("latin-1"), name="latin")


# ------------------------------------------------------------------------------ warnings


def test_monotone_map_has_no_warnings() -> None:
    rows = [
        (u, dp, q) for dp, s in ((1, 1.0), (4, 2.0)) for u, q in ((0, 0), (50, s), (100, 3 * s))
    ]
    assert parse_flowmap_csv(_small_csv(rows), name="ok").warnings == ()


def test_flow_falling_with_dp_is_a_warning_not_an_error() -> None:
    rows = [(0, 1, 0), (50, 1, 2.0), (100, 1, 3), (0, 4, 0), (50, 4, 1.5), (100, 4, 6)]
    fm = parse_flowmap_csv(_small_csv(rows), name="droop")
    (warning,) = fm.warnings
    assert "not monotone in pressure drop at command_pct = 50" in warning
    assert "line 3" in warning and "line 6" in warning
    assert fm.flow_scalar(4 * BAR, 50.0) == pytest.approx(1.5 * LPM)


def test_curve_that_never_closes_is_a_warning() -> None:
    rows = [(0, 1, 0.2), (50, 1, 2.0), (100, 1, 3), (0, 4, 0), (50, 4, 3), (100, 4, 6)]
    fm = parse_flowmap_csv(_small_csv(rows), name="leak")
    assert any("never closes" in w for w in fm.warnings)
    assert_allclose(fm.cracking_pct, [0.0, 0.0])
    assert fm.command_for_flow_scalar(0.1 * LPM, 1 * BAR) == 0.0


# ------------------------------------------------------------------------------ round trip


def test_to_csv_round_trips() -> None:
    text = FM.to_csv()
    assert text.splitlines()[HEADER_LINE - 1] == "command_pct,dp_bar,q_lpm"
    assert "SYNTHETIC" in text.splitlines()[1]
    back = parse_flowmap_csv(text, name=FM.name)
    assert_allclose(back.command_pct, FM.command_pct, rtol=1e-14, atol=0)
    assert_allclose(back.dp_pa, FM.dp_pa, rtol=1e-14, atol=0)
    assert_allclose(back.q_m3_s, FM.q_m3_s, rtol=1e-14, atol=0)
    assert back.comments == FM.comments
    assert back.warnings == FM.warnings
    assert back.to_csv() == text
    # values print as in the catalogue, not as their binary neighbours
    assert "35,3.5,0.56\n" in text
