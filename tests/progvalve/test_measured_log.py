"""Measured logs: every dialect and unit read to the same SI series, bad logs refused with
their line and column, and a simulated rig run written as a log and read back."""

from __future__ import annotations

import contextlib
import io
import math
from collections.abc import Callable, Sequence

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose, assert_array_equal

from progvalve.boom import BoomParams
from progvalve.errors import ConfigError, MeasuredLogError
from progvalve.measured_log import (
    LOG_SERIES,
    P_MAX_PA,
    MeasuredLog,
    read_measured_log,
    resolution,
    write_measured_log,
)
from progvalve.modes import Mode
from progvalve.sim import SimResult
from progvalve.units import PA_PER_BAR, PA_PER_MPA, PA_PER_PSI

BOOM = BoomParams()
N = 20
T_S = np.arange(N) * 0.002 + 0.5
Q_RAD = np.linspace(-0.3, 0.5, N)
P1_PA = np.linspace(20e5, 60e5, N)
P2_PA = np.linspace(10e5, 12e5, N)
U_PCT = np.array([np.linspace(0.0, 100.0, N) * (k + 1) / 5 for k in range(5)])
MODES = ["HOLD", "SE", "HSRE", "SR", "LSRR"] * (N // 5)


def _log(
    *,
    sep: str = ",",
    t: tuple[str, float] = ("t_s", 1.0),
    angle: tuple[str, Callable[[float], float]] = ("q_rad", lambda q: q),
    pressure: tuple[str, float] = ("bar", PA_PER_BAR),
    command: tuple[str, float] = ("pct", 1.0),
    extra: Sequence[str] = (),
    mode: bool = False,
    t_s: np.ndarray = T_S,
) -> list[list[str]]:
    """Rows (header first) of the reference samples in the given units, as text cells."""
    unit, scale = pressure
    header = [t[0], angle[0], f"p1_{unit}", f"p2_{unit}"]
    header += [f"u{k}_{command[0]}" for k in range(1, 6)] + list(extra)
    if mode:
        header.append("mode")
    rows = [header]
    for i in range(N):
        cells = [
            repr(float(t_s[i] / t[1])),
            repr(float(angle[1](float(Q_RAD[i])))),
            repr(float(P1_PA[i] / scale)),
            repr(float(P2_PA[i] / scale)),
            *(repr(float(U_PCT[k, i] * command[1])) for k in range(5)),
            *("7" for _ in extra),
        ]
        if mode:
            cells.append(MODES[i])
        if sep == ";":
            cells = [c.replace(".", ",") for c in cells]
        rows.append(cells)
    return rows


def _text(rows: list[list[str]], sep: str = ",", lead: str = "") -> str:
    return lead + "\n".join(sep.join(r) for r in rows) + "\n"


def _check_reference(log: MeasuredLog, q_atol: float = 1e-12) -> None:
    assert_allclose(log.series["t_s"], T_S, rtol=1e-12)
    assert_allclose(log.series["q_rad"], Q_RAD, rtol=0, atol=q_atol)
    assert_allclose(log.series["p1_pa"], P1_PA, rtol=1e-12)
    assert_allclose(log.series["p2_pa"], P2_PA, rtol=1e-12)
    for k in range(5):
        assert_allclose(log.series[f"u{k + 1}_pct"], U_PCT[k], rtol=1e-12, atol=1e-12)


def test_plain_si_log_and_its_metadata() -> None:
    text = _text(_log(pressure=("pa", 1.0)))
    log = read_measured_log(text.encode(), BOOM)
    _check_reference(log)
    assert tuple(log.series) == LOG_SERIES
    assert log.n_rows == N
    assert log.duration_s == pytest.approx(T_S[-1] - T_S[0])
    assert log.sample_rate_hz == pytest.approx(500.0)
    assert log.uniform
    # supply and tank pressure default to the boom's, and the log says so
    assert_array_equal(log.series["ps_pa"], BOOM.p_supply_pa)
    assert_array_equal(log.series["pr_pa"], BOOM.p_tank_pa)
    assert log.sources["ps_pa"] == "default" and log.sources["p1_pa"] == "p1_pa"
    assert any("ps_*" in w for w in log.warnings)
    assert any("pr_*" in w for w in log.warnings)
    assert log.mode is None and any("mode" in w for w in log.warnings)
    meta = log.metadata()
    assert meta["ranges"]["p1_pa"] == [P1_PA.min(), P1_PA.max()]
    assert meta["columns"][:2] == ["t_s", "q_rad"]


def test_semicolon_decimal_comma_bom_crlf_and_comments() -> None:
    rows = _log(sep=";")
    text = "# rig A, boom up/down\r\n" + "\r\n".join(";".join(r) for r in rows) + "\r\n"
    log = read_measured_log(b"\xef\xbb\xbf" + text.encode())
    _check_reference(log)
    assert log.comments == ("rig A, boom up/down",)


def test_excel_sep_line_and_trailing_empty_fields() -> None:
    rows = _log(sep=";")
    text = "sep=;\n" + "\n".join(";".join(r) + ";;" for r in rows) + "\n"
    _check_reference(read_measured_log(text.encode()))


def test_tab_separated_psi_and_degrees() -> None:
    rows = _log(pressure=("psi", PA_PER_PSI), angle=("q_deg", math.degrees))
    _check_reference(read_measured_log(_text(rows, "\t").encode()), q_atol=1e-12)


def test_mpa_and_milliseconds() -> None:
    rows = _log(pressure=("mpa", PA_PER_MPA), t=("t_ms", 1e-3))
    log = read_measured_log(_text(rows).encode())
    _check_reference(log)
    assert log.sources["t_s"] == "t_ms"


def test_units_in_brackets() -> None:
    rows = _log()
    rows[0] = ["t [s]", "q [rad]", "P1 [bar]", "p2 [bar]", *(f"u{k} [%]" for k in range(1, 6))]
    _check_reference(read_measured_log(_text(rows).encode()))


def test_cylinder_length_in_mm_is_converted_by_the_kinematics() -> None:
    rows = _log(angle=("x_mm", lambda q: BOOM.pin_length_m(q) * 1e3))
    log = read_measured_log(_text(rows).encode(), BOOM)
    _check_reference(log, q_atol=1e-9)
    assert log.sources["q_rad"] == "x_mm"


def test_commands_in_milliamps_with_the_max_current() -> None:
    rows = _log(command=("ma", 800.0 / 100.0))
    log = read_measured_log(_text(rows).encode(), max_current_ma=800.0)
    _check_reference(log)
    assert log.max_current_ma == 800.0
    with pytest.raises(MeasuredLogError, match="max_current_ma") as info:
        read_measured_log(_text(rows).encode())
    assert info.value.line == 1 and info.value.column == "u1_ma"


def test_non_uniform_time_is_read_with_a_warning() -> None:
    t = np.cumsum(np.where(np.arange(N) % 2 == 0, 0.001, 0.003)) + 1.0
    log = read_measured_log(_text(_log(t_s=t)).encode())
    assert_allclose(log.series["t_s"], t, rtol=1e-12)
    assert not log.uniform
    assert log.dt_min_s == pytest.approx(0.001) and log.dt_max_s == pytest.approx(0.003)
    assert log.sample_rate_hz == pytest.approx(1.0 / np.median(np.diff(t)))
    assert any("non-uniform" in w for w in log.warnings)


def test_mode_column_supply_and_tank_pressure_and_extra_columns() -> None:
    rows = _log(mode=True, extra=["ps_bar", "pr_bar", "temp_c"])
    log = read_measured_log(_text(rows).encode())
    assert_array_equal(log.series["ps_pa"], 7 * PA_PER_BAR)
    assert_array_equal(log.series["pr_pa"], 7 * PA_PER_BAR)
    assert log.mode is not None
    assert [Mode(int(m)).name for m in log.mode] == MODES
    assert log.ignored_columns == ("temp_c",)
    assert any("temp_c" in w for w in log.warnings)


def test_latin1_file_is_read_with_a_warning() -> None:
    text = "# Öltemperatur 42 °C\n" + _text(_log())
    log = read_measured_log(text.encode("latin-1"))
    _check_reference(log)
    assert any("Latin-1" in w for w in log.warnings)


def _edit(rows: list[list[str]], row: int, column: str, value: str) -> list[list[str]]:
    out = [list(r) for r in rows]
    out[row][out[0].index(column)] = value
    return out


def _bad_logs() -> list[tuple[str, str, int, str, str]]:
    """(case, text, line, column, message pattern): data row k is line k + 1."""
    base = _log(mode=True)
    ma = _log(command=("ma", 8.0))
    dup_p1 = [list(r) for r in base]
    dup_p1[0][3] = "p1_bar"
    both = [[*r, r[1]] for r in base]
    both[0][-1] = "q_deg"
    return [
        ("time repeats", _text(_edit(base, 6, "t_s", base[5][0])), 7, "t_s", r"does not increase"),
        ("time goes back", _text(_edit(base, 9, "t_s", "0.1")), 10, "t_s", "does not increase"),
        (
            "missing column",
            _text([r[:6] + r[7:] for r in base]),
            1,
            "u3_pct",
            r"missing required column\(s\): u3_pct or u3_ma",
        ),
        ("unknown unit", _text(_edit(base, 0, "p2_bar", "p2_kpa")), 1, "p2_kpa", "unknown unit"),
        ("NaN", _text(_edit(base, 4, "p2_bar", "NaN")), 5, "p2_bar", "non-finite"),
        ("blank cell", _text(_edit(base, 12, "q_rad", " ")), 13, "q_rad", "empty cell"),
        ("not a number", _text(_edit(base, 3, "u5_pct", "1_0")), 4, "u5_pct", "not a number"),
        ("pressure", _text(_edit(base, 8, "p1_bar", "300")), 9, "p1_bar", "outside the machine"),
        ("vacuum", _text(_edit(base, 2, "p2_bar", "-1.5")), 3, "p2_bar", "outside the machine"),
        ("angle", _text(_edit(base, 11, "q_rad", "0.9")), 12, "q_rad", "outside the machine"),
        ("command", _text(_edit(base, 15, "u2_pct", "100.5")), 16, "u2_pct", r"outside \[0, 100\]"),
        ("current", _text(_edit(ma, 14, "u4_ma", "812")), 15, "u4_ma", r"outside \[0, 800\]"),
        ("mode", _text(_edit(base, 10, "mode", "FAST")), 11, "mode", "unknown mode 'FAST'"),
        ("few rows", _text(base[:6]), 6, "", "only 5 data rows"),
        ("duplicate", _text(dup_p1), 1, "p1_bar", "duplicate column"),
        ("conflict", _text(both), 1, "q_deg", "conflicting columns"),
        (
            "field count",
            _text([r if i != 7 else r[:-1] for i, r in enumerate(base)]),
            8,
            "",
            "expected 10 fields",
        ),
    ]


@pytest.mark.parametrize(
    ("case", "text", "line", "column", "pattern"),
    [c[:5] for c in _bad_logs()],
    ids=[c[0] for c in _bad_logs()],
)
def test_bad_logs_are_refused_with_line_and_column(
    case: str, text: str, line: int, column: str, pattern: str
) -> None:
    with pytest.raises(MeasuredLogError, match=pattern) as info:
        read_measured_log(text.encode(), BOOM, max_current_ma=800.0)
    assert info.value.line == line
    assert info.value.column == (column or None)
    assert str(info.value).startswith(f"line {line}")


def test_cylinder_length_outside_the_stroke_is_refused() -> None:
    rows = _log(angle=("x_mm", lambda q: BOOM.pin_length_m(q) * 1e3))
    rows[4][1] = repr((BOOM.x_min_m + BOOM.stroke_m) * 1e3 + 6.0)
    with pytest.raises(MeasuredLogError, match="cylinder length") as info:
        read_measured_log(_text(rows).encode(), BOOM)
    assert (info.value.line, info.value.column) == (5, "x_mm")


def test_pressure_bound_is_the_line_relief_with_its_override() -> None:
    # 1.2 × the rig's 21 MPa line relief: just below is read, just above refused
    assert pytest.approx(25.2e6) == P_MAX_PA
    ok = _text(_edit(_log(), 3, "p1_bar", repr(P_MAX_PA / PA_PER_BAR * 0.999)))
    read_measured_log(ok.encode())
    bad = _text(_edit(_log(), 3, "p1_bar", repr(P_MAX_PA / PA_PER_BAR * 1.001)))
    with pytest.raises(MeasuredLogError, match="outside"):
        read_measured_log(bad.encode())


def test_empty_and_comment_only_files() -> None:
    for data in (b"", b"# nothing\n\n"):
        with pytest.raises(MeasuredLogError, match="no header row"):
            read_measured_log(data)


fuzz = settings(
    database=None, deadline=None, max_examples=150, suppress_health_check=[HealthCheck.too_slow]
)


@fuzz
@given(st.binary(max_size=400))
def test_random_bytes_give_a_log_or_a_log_error(data: bytes) -> None:
    with contextlib.suppress(MeasuredLogError):
        read_measured_log(data)


@fuzz
@given(st.integers(1, N), st.integers(0, 8), st.sampled_from(["", "x", "nan", "1e999", "-", ";"]))
def test_damaged_cells_give_a_log_error_naming_them(row: int, col: int, cell: str) -> None:
    rows = _log()
    rows[row][col] = cell
    with pytest.raises(MeasuredLogError) as info:
        read_measured_log(_text(rows).encode())
    assert info.value.line == row + 1


# ------------------------------------------------------------------ a rig run as a log


@pytest.fixture(scope="module")
def rig_run() -> SimResult:
    from progvalve import simulate
    from progvalve.experiments import fig3_config

    result = simulate(fig3_config("arc", 25.0, profile="rig", duration_s=2.0))
    assert result.status == "done", result.error
    return result


def test_rig_run_written_in_psi_degrees_ma_at_500_hz_reads_back(rig_run: SimResult) -> None:
    s = rig_run.series
    buf = io.StringIO()
    units = {"time": "s", "angle": "deg", "pressure": "psi", "command": "ma"}
    write_measured_log(
        rig_run,
        buf,
        units=units,
        rate_hz=500.0,
        max_current_ma=750.0,
        mode=True,
        comments=["fig3 ARC, 25 kg, rig profile"],
    )
    log = read_measured_log(buf.getvalue().encode(), BOOM, max_current_ma=750.0)
    keep = slice(None, None, 2)  # the run logs at 1 kHz
    assert log.n_rows == s["t_s"][keep].size
    assert log.sample_rate_hz == pytest.approx(500.0)
    assert log.uniform
    assert log.comments == ("fig3 ARC, 25 kg, rig profile",)

    def close(name: str, expected: np.ndarray, unit: str) -> None:
        half_step = 0.5 * resolution(unit, 750.0)
        err = np.abs(log.series[name] - expected)
        assert err.max() <= half_step * (1 + 1e-6) + 1e-12 * np.abs(expected).max(), name

    close("t_s", s["t_s"][keep], "s")
    close("q_rad", s["q_meas_rad"][keep], "deg")
    close("p1_pa", s["p1_meas_pa"][keep], "psi")
    close("p2_pa", s["p2_meas_pa"][keep], "psi")
    close("ps_pa", s["ps_pa"][keep], "psi")
    for k in range(1, 6):
        close(f"u{k}_pct", s[f"u{k}_pct"][keep], "ma")
    assert log.mode is not None
    assert_array_equal(log.mode, s["mode"][keep].astype(np.int64))
    # the measured angle is not the true one: the log carries what the sensors saw
    assert np.abs(s["q_meas_rad"] - s["q_rad"]).max() > 0


def test_rig_run_as_cylinder_lengths_with_semicolons(rig_run: SimResult) -> None:
    s = rig_run.series
    buf = io.StringIO()
    write_measured_log(rig_run, buf, units={"angle": "mm", "time": "ms"}, every=4, delimiter=";")
    text = buf.getvalue()
    assert text.splitlines()[0].startswith("t_ms;x_mm;p1_bar")
    log = read_measured_log(text.encode(), BOOM)
    x_back = np.array([BOOM.pin_length_m(q) for q in log.series["q_rad"]])
    x_meas = np.array([BOOM.pin_length_m(q) for q in s["q_meas_rad"][::4]])
    assert np.abs(x_back - x_meas).max() <= 0.5 * resolution("mm") * (1 + 1e-6)
    assert log.sample_rate_hz == pytest.approx(250.0)


def test_writer_refuses_bad_settings(rig_run: SimResult) -> None:
    buf = io.StringIO()
    with pytest.raises(ConfigError, match=r"units\.pressure"):
        write_measured_log(rig_run, buf, units={"pressure": "kpa"})
    with pytest.raises(ConfigError, match="max_current_ma"):
        write_measured_log(rig_run, buf, units={"command": "ma"})
    with pytest.raises(ConfigError, match="rate_hz"):
        write_measured_log(rig_run, buf, rate_hz=300.0)
    assert buf.getvalue() == ""
