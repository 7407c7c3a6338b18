"""Flow-map CSVs as they arrive from spreadsheets and catalogues, and fuzzing of the parser.

Each real-world file is either read to the same grid as the reference map or refused with a
:class:`FlowMapError` that names the line and, where there is one, the column. Hypothesis then
feeds the parser random bytes, random CSV-like text, random valid grids written in random
dialects, and damaged grids: the outcome is always a valid :class:`FlowMap` or a
``FlowMapError``, never another exception.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

from progvalve.errors import FlowMapError
from progvalve.flowmap import FlowMap, load_default_flowmap, parse_flowmap_csv
from progvalve.units import M3_S_PER_GPM, M3_S_PER_LPM, PA_PER_BAR, PA_PER_MPA, PA_PER_PSI

FM = load_default_flowmap()
COMMENT = "# Ventil X, Öl ISO VG 32 bei 42 °C"
fuzz = settings(
    database=None,
    deadline=None,
    max_examples=int(os.environ.get("FLOWMAP_FUZZ_EXAMPLES", "300")),
    suppress_health_check=[HealthCheck.too_slow],
)

Row = tuple[float, float, float]


def _rows(
    dp_scale: float = PA_PER_BAR, q_scale: float = M3_S_PER_LPM, u_scale: float = 1.0
) -> list[Row]:
    """The reference grid as (command, ΔP, Q) rows in the given units."""
    return [
        (u * u_scale, dp / dp_scale, q / q_scale)
        for dp, row in zip(FM.dp_pa.tolist(), FM.q_m3_s.tolist(), strict=True)
        for u, q in zip(FM.command_pct.tolist(), row, strict=True)
    ]


def _csv(
    header: Sequence[str],
    rows: Sequence[Sequence[object]],
    *,
    sep: str = ",",
    decimal: str = ".",
    eol: str = "\n",
    comments: Sequence[str] = (COMMENT,),
) -> str:
    def cell(v: object) -> str:
        return f"{v:.15g}".replace(".", decimal) if isinstance(v, float) else str(v)

    lines = [*comments, sep.join(header)]
    lines += [sep.join(cell(v) for v in row) for row in rows]
    return eol.join(lines) + eol


def _same_grid(fm: FlowMap, rtol: float = 1e-12) -> None:
    assert_allclose(fm.command_pct, FM.command_pct, rtol=rtol, atol=1e-12)
    assert_allclose(fm.dp_pa, FM.dp_pa, rtol=rtol)
    assert_allclose(fm.q_m3_s, FM.q_m3_s, rtol=rtol, atol=1e-18)


# -------------------------------------------------------------------- files that are accepted

BAR_LPM = ("command_pct", "dp_bar", "q_lpm")


@pytest.mark.parametrize(
    ("data", "kwargs"),
    [
        pytest.param(_csv(BAR_LPM, _rows()).encode("utf-8-sig"), {}, id="utf8-bom"),
        pytest.param(_csv(BAR_LPM, _rows(), eol="\r\n").encode(), {}, id="crlf"),
        pytest.param(_csv(BAR_LPM, _rows(), eol="\r").encode(), {}, id="cr-only"),
        pytest.param(
            _csv(
                ("command [%]", "dp [bar]", "Q [l/min]"), _rows(), sep=";", decimal=",", eol="\r\n"
            ).encode("utf-8-sig"),
            {},
            id="excel-semicolon-decimal-comma",
        ),
        pytest.param(
            (
                "sep=;\r\n"
                + _csv(
                    ("u [%]", "Δp [bar]", "Q [L/min]"), _rows(), sep=";", decimal=",", eol="\r\n"
                )
            ).encode(),
            {},
            id="excel-sep-directive",
        ),
        pytest.param(
            _csv(("command [%]", "dp [bar]", "Q [l/min]"), _rows(), sep="\t").encode("utf-16"),
            {},
            id="utf16-tab-separated",
        ),
        pytest.param(
            _csv(
                ("command_pct", "dp_bar", "q_lpm", ""), [(*r, "") for r in _rows()], sep=";"
            ).encode(),
            {},
            id="trailing-empty-fields",
        ),
        pytest.param(
            _csv(("Command [%]", "p [psi]", "Q [gpm]"), _rows(PA_PER_PSI, M3_S_PER_GPM)).encode(),
            {},
            id="units-psi-gpm",
        ),
        pytest.param(
            _csv(("command_pct", "dp_psi", "q_gpm"), _rows(PA_PER_PSI, M3_S_PER_GPM)).encode(),
            {},
            id="columns-psi-gpm",
        ),
        pytest.param(
            _csv(("I [mA]", "dp (MPa)", "Q [lpm]"), _rows(PA_PER_MPA, u_scale=6.0)).encode(),
            {"max_current_ma": 600.0},
            id="units-ma-mpa",
        ),
        pytest.param(
            _csv(
                ("Strom [mA]", "Druck [bar]", "Durchfluss [l/min]", "T [°C]"),
                [(*r, 42.0) for r in _rows(u_scale=6.0)],
                sep=";",
                decimal=",",
            ).encode(),
            {"max_current_ma": 600.0},
            id="units-only-german-header",
        ),
        pytest.param(
            _csv(
                ('"Q [l/min]"', '"note; text"', '"dp [bar]"', '"command [%]"'),
                [(q, '"a;b"', dp, u) for u, dp, q in _rows()],
                sep=";",
                decimal=",",
            ).encode(),
            {},
            id="quoted-fields-any-order",
        ),
    ],
)
def test_real_world_files_read_to_the_reference_grid(data: bytes, kwargs: dict[str, Any]) -> None:
    fm = parse_flowmap_csv(data, name="x", **kwargs)
    _same_grid(fm)
    assert not any("Latin-1" in w for w in fm.warnings)


def test_latin1_file_is_read_with_a_warning() -> None:
    text = _csv(("command [%]", "dp [bar]", "Q [l/min]"), _rows(), sep=";", decimal=",")
    fm = parse_flowmap_csv(text.encode("latin-1"), name="latin")
    _same_grid(fm)
    assert "not valid UTF-8" in fm.warnings[0] and "Latin-1" in fm.warnings[0]
    assert "line 1" in fm.warnings[0]
    assert fm.comments[0] == COMMENT[1:].strip()  # Ö and ° decoded as Latin-1


def test_latin1_file_with_an_error_elsewhere_names_that_line_and_column() -> None:
    rows: list[Sequence[object]] = list(_rows())
    rows[10] = (rows[10][0], rows[10][1], -1.0)
    text = _csv(BAR_LPM, rows)
    with pytest.raises(FlowMapError, match=r"line 13, column 'q_lpm': flow must be >= 0.*Latin-1"):
        parse_flowmap_csv(text.encode("latin-1"), name="latin")


def test_default_map_written_by_to_csv_still_reads_back() -> None:
    _same_grid(parse_flowmap_csv(FM.to_csv(), name="round"), rtol=1e-14)


# --------------------------------------------------------------------- files that are refused


def _ref_text(**kw: object) -> str:
    return _csv(BAR_LPM, _rows(), **kw)  # type: ignore[arg-type]


def _replace_line(text: str, line_no: int, new: str | None) -> str:
    lines = text.split("\n")
    if new is None:
        del lines[line_no - 1]
    else:
        lines[line_no - 1] = new
    return "\n".join(lines)


# line 1 is the comment, line 2 the header, line 3 the first point (0 %, 3.5 bar)
@pytest.mark.parametrize(
    ("data", "line", "column", "match"),
    [
        pytest.param(
            _csv(("command [%]", "dp [bar]", "Q [m3/h]"), _rows()),
            2,
            "Q [m3/h]",
            r"unknown unit 'm3/h' for a flow column",
            id="unknown-flow-unit",
        ),
        pytest.param(
            _csv(("command [V]", "dp [bar]", "Q [l/min]"), _rows()),
            2,
            "command [V]",
            r"unknown unit 'V' for a command column",
            id="unknown-command-unit",
        ),
        pytest.param(
            _csv(("command [%]", "p [kPa]", "Q [l/min]"), _rows()),
            2,
            "p [kPa]",
            r"unknown unit 'kPa' for a pressure drop column",
            id="unknown-pressure-unit",
        ),
        pytest.param(
            _csv(
                ("command [%]", "dp [bar]", "dp [psi]", "Q [gpm]"),
                [(*r[:2], 1.0, r[2]) for r in _rows()],
            ),
            2,
            None,
            r"several pressure drop columns \(dp \[bar\], dp \[psi\]\)",
            id="two-pressure-columns",
        ),
        pytest.param(
            _ref_text(decimal=","),
            3,
            None,
            r"expected 3 fields as in the header, got 4 \(decimal commas need ';'",
            id="decimal-comma-with-comma-separator",
        ),
        pytest.param(
            _ref_text(sep="\t", decimal=","),
            3,
            "dp_bar",
            r"not a number: '3,5' \(a decimal comma is read only in ';'-separated files\)",
            id="decimal-comma-with-tabs",
        ),
        pytest.param(
            _replace_line(_ref_text(sep=";"), 5, "5;3,5;0,0"),
            5,
            "command_pct",
            r"duplicate point .*first given on line 4 with the same flow",
            id="duplicate-same",
        ),
        pytest.param(
            _replace_line(_ref_text(), 5, "5,3.5,0.2"),
            5,
            "command_pct",
            r"duplicate point .*first given on line 4 with flow 0",
            id="duplicate-conflicting",
        ),
        pytest.param(
            _replace_line(_ref_text(), 30, None),
            24,
            "command_pct",
            r"not a full grid: the curve at dp_bar = 7 has no point at command_pct = 30",
            id="ragged-grid",
        ),
        pytest.param(
            _replace_line(_ref_text(), 7, "20,3.5"),
            7,
            None,
            r"expected 3 fields",
            id="ragged-row",
        ),
        pytest.param(
            _replace_line(_ref_text(), 7, "20,3.5,NaN"),
            7,
            "q_lpm",
            r"non-finite number 'NaN'",
            id="nan",
        ),
        pytest.param(
            _replace_line(_ref_text(), 7, "20,-inf,0"),
            7,
            "dp_bar",
            r"non-finite number '-inf'",
            id="inf",
        ),
        pytest.param(
            _replace_line(_ref_text(), 7, "20,3.5,#N/A"),
            7,
            "q_lpm",
            r"not a number: '#N/A'",
            id="excel-na",
        ),
        pytest.param(
            _replace_line(_ref_text(), 7, "20,3.5,-0.1"),
            7,
            "q_lpm",
            r"flow must be >= 0",
            id="negative-flow",
        ),
        pytest.param(
            _replace_line(_ref_text(), 7, "20,-3.5,0"),
            7,
            "dp_bar",
            r"pressure drop must be > 0",
            id="negative-dp",
        ),
        pytest.param(
            _replace_line(_ref_text(), 7, "-20,3.5,0"),
            7,
            "command_pct",
            r"command -20 is outside \[0, 100\]",
            id="negative-command",
        ),
        pytest.param(
            _replace_line(_ref_text(), 7, "20,3.5e9,0"),
            7,
            "dp_bar",
            r"beyond the plausible maximum of 10000 ",
            id="implausible-dp",
        ),
        pytest.param(
            _replace_line(_ref_text(sep=";"), 7, "20;3,5;1.234,5"),
            7,
            "q_lpm",
            r"not a number: '1.234,5' \(thousands separators",
            id="thousands-separator",
        ),
        pytest.param(
            "sep=|\n" + _ref_text(),
            1,
            None,
            r"unsupported separator '\|'",
            id="sep-pipe",
        ),
        pytest.param(
            b"command_pct,dp_bar,q_lpm\n0,1\x00,0\n",
            2,
            None,
            r"contains NUL characters",
            id="binary-nul",
        ),
        pytest.param(
            b"\xff\xfec\x00o\x00\n",
            1,
            None,
            r"not valid UTF-16",
            id="broken-utf16",
        ),
    ],
)
def test_real_world_files_refused_with_line_and_column(
    data: str | bytes, line: int, column: str | None, match: str
) -> None:
    with pytest.raises(FlowMapError, match=match) as info:
        parse_flowmap_csv(data, name="bad")
    assert (info.value.line, info.value.column) == (line, column)
    assert str(info.value).startswith(f"line {line}")


@pytest.mark.parametrize(
    ("data", "match"),
    [
        (b"", r"empty flow map: no header row \(the file is empty\)"),
        (b"\xef\xbb\xbf\r\n \r\n", r"empty flow map: no header row \(the file is empty\)"),
        (b"# only a comment\n", r"empty flow map: no header row \(only comments"),
    ],
    ids=["empty", "bom-and-blank-lines", "only-comments"],
)
def test_empty_files_are_refused(data: bytes, match: str) -> None:
    with pytest.raises(FlowMapError, match=match):
        parse_flowmap_csv(data, name="empty")


def test_ten_megabyte_file_is_refused_naming_its_size() -> None:
    data = _ref_text().encode()
    data += b"# padding\n" * ((10 * 1024 * 1024 - len(data)) // 10 + 1)
    with pytest.raises(FlowMapError, match=rf"file is {len(data)} bytes, more than the limit"):
        parse_flowmap_csv(data, name="huge")
    # with a limit that admits it, the padding is only comments
    _same_grid(parse_flowmap_csv(data, name="huge", max_bytes=len(data)))


# ------------------------------------------------------------------------------------ fuzzing


def _check_valid(fm: FlowMap) -> None:
    """What a parsed map guarantees (docs/model/flowmaps.md, §Flow maps), beyond its constructor's
    checks."""
    n_dp, n_u = fm.q_m3_s.shape
    assert n_dp >= 2 and n_u >= 3
    for arr in (fm.command_pct, fm.dp_pa, fm.q_m3_s, fm.cracking_pct):
        assert np.isfinite(arr).all()
    assert (np.diff(fm.command_pct) > 0).all() and fm.command_pct[0] >= 0
    assert fm.command_pct[-1] <= 100 and (np.diff(fm.dp_pa) > 0).all() and fm.dp_pa[0] > 0
    assert (fm.q_m3_s >= 0).all() and (np.diff(fm.q_m3_s, axis=1) >= 0).all()
    dp = np.array([0.0, fm.dp_pa[0], fm.dp_pa[-1] * 2.0, -fm.dp_pa[-1]])
    assert np.isfinite(fm.flow(dp[:, None], fm.command_pct[None, :])).all()
    q = fm.flow_scalar(float(fm.dp_pa[-1]), 100.0)
    assert math.isfinite(q) and q >= 0
    assert math.isfinite(fm.command_for_flow_scalar(0.5 * q, float(fm.dp_pa[-1])))


def _parse_or_refuse(data: bytes | str, **kwargs: object) -> FlowMap | None:
    try:
        fm = parse_flowmap_csv(data, name="fuzz", **kwargs)  # type: ignore[arg-type]
    except FlowMapError as exc:
        assert str(exc)
        return None
    _check_valid(fm)
    return fm


@fuzz
@given(st.binary(max_size=400))
def test_random_bytes_give_a_map_or_a_flowmap_error(data: bytes) -> None:
    _parse_or_refuse(data)
    _parse_or_refuse(b"command_pct,dp_bar,q_lpm\n" + data)
    _parse_or_refuse(b"I [mA];dp [bar];Q [l/min]\r\n" + data, max_current_ma=500.0)


CSV_CHARS = st.sampled_from(list('0123456789.,;\t-+eE"# \r\n[]%()abcinfNAqudpQ_lm/gs\x00\xe9'))


@fuzz
@given(st.lists(CSV_CHARS, max_size=300).map("".join))
def test_random_csv_like_text_gives_a_map_or_a_flowmap_error(text: str) -> None:
    _parse_or_refuse(text)
    _parse_or_refuse("command_pct;dp_bar;q_lpm\n" + text)
    _parse_or_refuse(text.encode("latin-1", errors="replace"))


HEADERS = {
    ("pct", "bar", "lpm"): (("command_pct", "dp_bar", "q_lpm"), 1.0, PA_PER_BAR, M3_S_PER_LPM),
    ("pct", "psi", "gpm"): (("command [%]", "p [psi]", "Q [gpm]"), 1.0, PA_PER_PSI, M3_S_PER_GPM),
    ("ma", "mpa", "lpm"): (("I [mA]", "dp [MPa]", "Q [l/min]"), 5.0, PA_PER_MPA, M3_S_PER_LPM),
}


@st.composite
def grids(draw: st.DrawFn) -> tuple[list[float], list[float], list[list[float]]]:
    """A valid grid in file units: commands (%), ΔP and Q rows non-decreasing in command."""
    n_u = draw(st.integers(3, 8))
    n_dp = draw(st.integers(2, 5))
    commands = sorted(
        draw(st.sets(st.integers(0, 1000), min_size=n_u, max_size=n_u)),
    )
    dps = sorted(draw(st.sets(st.integers(1, 5000), min_size=n_dp, max_size=n_dp)))
    rows = []
    for _ in dps:
        steps = draw(st.lists(st.integers(0, 500), min_size=n_u, max_size=n_u))
        rows.append([float(q) / 4.0 for q in np.cumsum(steps)])
    return [c / 10.0 for c in commands], [d / 10.0 for d in dps], rows


@fuzz
@given(
    grid=grids(),
    units=st.sampled_from(sorted(HEADERS)),
    dialect=st.sampled_from([(",", "."), (";", ","), (";", "."), ("\t", ".")]),
    eol=st.sampled_from(["\n", "\r\n", "\r"]),
    encoding=st.sampled_from(["utf-8", "utf-8-sig", "utf-16", "latin-1"]),
    order=st.randoms(use_true_random=False),
)
def test_random_grids_in_any_dialect_read_back_exactly(
    grid: tuple[list[float], list[float], list[list[float]]],
    units: tuple[str, str, str],
    dialect: tuple[str, str],
    eol: str,
    encoding: str,
    order: object,
) -> None:
    commands, dps, rows = grid
    header, u_scale, dp_scale, q_scale = HEADERS[units]
    sep, decimal = dialect
    points = [(u * u_scale, dp, q) for dp, row in zip(dps, rows) for u, q in zip(commands, row)]
    order.shuffle(points)  # type: ignore[attr-defined]
    text = _csv(header, points, sep=sep, decimal=decimal, eol=eol, comments=("# ¼ Grad",))
    fm = parse_flowmap_csv(
        text.encode(encoding), name="grid", max_current_ma=100.0 * u_scale if u_scale != 1 else None
    )
    assert_allclose(fm.command_pct, commands, rtol=1e-12, atol=1e-12)
    assert_allclose(fm.dp_pa, np.array(dps) * dp_scale, rtol=1e-12)
    assert_allclose(fm.q_m3_s, np.array(rows) * q_scale, rtol=1e-12)
    assert any("Latin-1" in w for w in fm.warnings) == (encoding == "latin-1")
    _check_valid(fm)


JUNK = st.sampled_from(["", "x", "nan", "-1", "1e999", "1,5", '"', "0", "100.5", "1e-320", ";"])


@fuzz
@given(
    grid=grids(),
    edits=st.lists(
        st.tuples(st.sampled_from(["drop", "dup", "cell", "line"]), st.integers(0, 10_000), JUNK),
        min_size=1,
        max_size=4,
    ),
)
def test_damaged_grids_give_a_map_or_a_flowmap_error_naming_the_line(
    grid: tuple[list[float], list[float], list[list[float]]],
    edits: list[tuple[str, int, str]],
) -> None:
    commands, dps, rows = grid
    lines = [
        f"{u:.15g},{dp:.15g},{q:.15g}" for dp, row in zip(dps, rows) for u, q in zip(commands, row)
    ]
    for kind, where, junk in edits:
        i = where % len(lines)
        if kind == "drop" and len(lines) > 1:
            del lines[i]
        elif kind == "dup":
            lines.insert(i, lines[i])
        elif kind == "cell":
            cells = lines[i].split(",")
            cells[where % len(cells)] = junk
            lines[i] = ",".join(cells)
        else:
            lines.insert(i, junk)
    text = "command_pct,dp_bar,q_lpm\n" + "\n".join(lines) + "\n"
    try:
        fm = parse_flowmap_csv(text, name="damaged")
    except FlowMapError as exc:
        if exc.line is not None:
            assert 1 <= exc.line <= len(lines) + 1
            assert str(exc).startswith(f"line {exc.line}")
        return
    _check_valid(fm)
