"""The CSV dialects of manufacturer flow maps: long format, units, spreadsheet exports.

:func:`read_flowmap_csv` turns a file as spreadsheets and catalogues write it (see its
docstring for the dialects: encodings, separators, decimal commas, units in brackets) into the
grid of a flow map in SI units, and hands it to a constructor (``build``, in practice
:class:`progvalve.flowmap.FlowMap`, whose :func:`progvalve.flowmap.parse_flowmap_csv` is the
public entry point). Errors name the line and column (:class:`~progvalve.errors.FlowMapError`).
This module knows nothing of the map's interpolation.
"""

from __future__ import annotations

import itertools
import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np

from progvalve import csv_dialect as dialect
from progvalve.csv_dialect import UNIT_HEADER as _UNIT_HEADER
from progvalve.errors import FlowMapError
from progvalve.units import (
    M3_S_PER_GPM,
    M3_S_PER_LPM,
    PA_PER_BAR,
    PA_PER_MPA,
    PA_PER_PSI,
)

__all__ = ["read_flowmap_csv"]

M = TypeVar("M")
Build = Callable[..., M]
"""Constructor of the map: called with name, command_pct, dp_pa, q_m3_s, comments, warnings
(and dp_reg_pa when a map is rebuilt with extra warnings)."""


_COMMAND_COLUMNS = ("command_pct", "current_ma")
_DP_COLUMNS = {"dp_bar": PA_PER_BAR, "dp_psi": PA_PER_PSI, "dp_mpa": PA_PER_MPA}
_Q_COLUMNS = {"q_lpm": M3_S_PER_LPM, "q_gpm": M3_S_PER_GPM}
# Header fields with units in brackets: quantity names (lower case, without spaces, ``_``,
# ``-`` and ``.``; Δ read as d) and, per quantity, the units mapped to the canonical columns.
_QUANTITY_NAMES: dict[str, frozenset[str]] = {
    "command": frozenset(
        {"command", "cmd", "u", "signal", "input", "current", "i", "coilcurrent", "controlsignal"}
    ),
    "pressure drop": frozenset(
        {
            "dp",
            "deltap",
            "p",
            "pressure",
            "pressuredrop",
            "pressuredifference",
            "differentialpressure",
        }
    ),
    "flow": frozenset({"q", "flow", "flowrate", "qv"}),
}
_UNITS: dict[str, dict[str, str]] = {
    "command": {
        "%": "command_pct",
        "pct": "command_pct",
        "percent": "command_pct",
        "ma": "current_ma",
    },
    "pressure drop": {"bar": "dp_bar", "psi": "dp_psi", "psid": "dp_psi", "mpa": "dp_mpa"},
    "flow": {
        "l/min": "q_lpm",
        "lpm": "q_lpm",
        "dm3/min": "q_lpm",
        "dm³/min": "q_lpm",
        "gpm": "q_gpm",
        "gal/min": "q_gpm",
        "usgpm": "q_gpm",
        "usgal/min": "q_gpm",
    },
}
_CANONICAL: dict[str, tuple[str, ...]] = {
    "command": _COMMAND_COLUMNS,
    "pressure drop": tuple(_DP_COLUMNS),
    "flow": tuple(_Q_COLUMNS),
}
_MAX_DP_PA = 1.0e9
"""Largest plausible pressure drop of a catalogue point (10 000 bar); larger is a unit error."""
_MAX_Q_M3_S = 1.0e5 * M3_S_PER_LPM
"""Largest plausible flow of a catalogue point (100 000 L/min)."""


@dataclass(frozen=True)
class _Point:
    u: float  # command in the file's unit (% or mA)
    dp: float  # ΔP in the file's unit
    q: float  # flow in the file's unit
    line: int


@dataclass(frozen=True)
class _Header:
    n_fields: int
    index: tuple[int, int, int]  # command, ΔP, flow field positions
    names: tuple[str, str, str]  # as written in the file
    keys: tuple[str, str, str]  # canonical lower-case names
    delimiter: str = ","

    @property
    def decimal_comma(self) -> bool:
        """Numbers may use a decimal comma (only in ``;``-separated files)."""
        return self.delimiter == ";"


def read_flowmap_csv(
    data: bytes | str,
    *,
    name: str,
    build: Build[M],
    max_current_ma: float | None = None,
    max_bytes: int = 2 * 1024 * 1024,
    max_rows: int = 20000,
) -> M:
    """Parse and validate a long-format flow-map CSV into SI units (docs/model/flowmaps.md).

    One point per row; a header names the columns: command ``command_pct`` or ``current_ma``,
    pressure drop ``dp_bar``, ``dp_psi`` or ``dp_mpa``, flow ``q_lpm`` or ``q_gpm`` (case and
    surrounding spaces ignored, extra columns ignored). A header may instead give the unit in
    brackets, as spreadsheets do: ``command [%]``, ``I [mA]``, ``dp [bar]``, ``p [psi]``,
    ``Q [l/min]``, ``Q [gpm]``; a known quantity with an unknown unit is refused. Lines
    starting with ``#`` are comments, blank lines are skipped.

    Spreadsheet exports are read as they come: UTF-8 with or without a byte-order mark,
    UTF-16 with one, or, failing UTF-8, Latin-1 (with a warning); CRLF, CR or LF line ends;
    fields separated by ``,``, ``;`` or tabs (detected from the header, or from an Excel
    ``sep=`` first line); decimal commas in ``;``-separated files (``0,56``); trailing empty
    fields.

    Parameters
    ----------
    data:
        File contents (bytes, or already decoded text).
    name:
        Label of the resulting map.
    max_current_ma:
        Full-scale coil current, mA, required when the command column is ``current_ma``.
    max_bytes, max_rows:
        Size limit of the file in bytes and of the number of data rows.

    Returns
    -------
    The map ``build`` returns (a validated :class:`~progvalve.flowmap.FlowMap`); non-fatal
    findings (flow decreasing with ΔP at some command, a curve that never closes or never
    opens, a Latin-1 file) are in its ``warnings``.

    Raises
    ------
    FlowMapError
        With ``line`` (1-based physical line) and ``column`` (header name) where they apply.
    """
    decoded = dialect.decode(data, max_bytes, FlowMapError)
    try:
        fm = _parse_text(
            decoded.text, name=name, build=build, max_current_ma=max_current_ma, max_rows=max_rows
        )
    except FlowMapError as exc:
        if not decoded.latin1:
            raise
        raise dialect.encoding_error(decoded, exc) from None
    if decoded.latin1:
        note = dialect.latin1_note(decoded)
        f: Any = fm
        fm = build(
            name=f.name,
            command_pct=f.command_pct,
            dp_pa=f.dp_pa,
            q_m3_s=f.q_m3_s,
            comments=f.comments,
            warnings=(note, *f.warnings),
            dp_reg_pa=f.dp_reg_pa,
        )
    return fm


def _parse_text(
    text: str, *, name: str, build: Build[M], max_current_ma: float | None, max_rows: int
) -> M:
    lines = dialect.split_lines(text, FlowMapError)
    comments = lines.comments
    header: _Header | None = None
    header_line = lines.header_line
    points: dict[tuple[float, float], _Point] = {}
    if lines.header is not None:
        header = _parse_header(lines.header, header_line, max_current_ma, lines.delimiter)
    for line_no, line in lines.body:
        assert header is not None
        if len(points) >= max_rows:
            raise FlowMapError(f"more than {max_rows} data rows", line=line_no)
        point = _parse_row(
            dialect.split_fields(line, line_no, header.delimiter, FlowMapError),
            line_no,
            header,
            max_current_ma,
        )
        key = (point.dp, point.u)
        if key in points:
            first = points[key]
            same = "the same flow" if first.q == point.q else f"flow {first.q:g}"
            raise FlowMapError(
                f"duplicate point ({header.names[1]} = {point.dp:g}, "
                f"{header.names[0]} = {point.u:g}), first given on line {first.line} with "
                f"{same}; give each point once",
                line=line_no,
                column=header.names[0],
            )
        points[key] = point
    if header is None:
        what = "the file is empty" if not text.strip() else "only comments and blank lines"
        raise FlowMapError(f"empty flow map: no header row ({what})")
    if not points:
        raise FlowMapError("no data rows after the header", line=header_line)
    grid, warnings = _build_grid(points, header)
    u_col, dp_col, q_col = header.keys
    command_pct = np.array(grid[0], dtype=np.float64)
    if u_col == "current_ma":
        assert max_current_ma is not None  # checked with the header
        command_pct = command_pct / max_current_ma * 100.0
    return build(
        name=name,
        command_pct=command_pct,
        dp_pa=np.array(grid[1], dtype=np.float64) * _DP_COLUMNS[dp_col],
        q_m3_s=np.array(grid[2], dtype=np.float64) * _Q_COLUMNS[q_col],
        comments=tuple(comments),
        warnings=tuple(warnings),
    )


def _normalise_name(name: str) -> str:
    s = name.strip().lower().replace("δ", "d").replace("∆", "d")
    return re.sub(r"[\s_\-.]+", "", s)


def _column_key(field_text: str, line_no: int) -> str | None:
    """Canonical column of a header field (``q_lpm``, ...), None for an extra column.

    Raises FlowMapError for a known quantity with an unknown unit.
    """
    key = field_text.strip().lower()
    for options in _CANONICAL.values():
        if key in options:
            return key
    m = _UNIT_HEADER.fullmatch(field_text.strip())
    if m is None:
        return None
    name = _normalise_name(m.group("name"))
    unit = re.sub(r"\s+", "", m.group("unit")).lower()
    for what, names in _QUANTITY_NAMES.items():
        canonical = _CANONICAL[what]
        if name in names or name in {_normalise_name(c) for c in canonical}:
            column = _UNITS[what].get(unit)
            if column is None:
                known = ", ".join(sorted({u for u in _UNITS[what]}))
                raise FlowMapError(
                    f"unknown unit {m.group('unit')!r} for a {what} column; known units: {known}",
                    line=line_no,
                    column=field_text.strip(),
                )
            return column
    return None


def _parse_header(
    line: str, line_no: int, max_current_ma: float | None, delimiter: str | None = None
) -> _Header:
    fields, sep = dialect.choose_delimiter(
        line, line_no, delimiter, lambda f: _column_key(f, line_no) is not None, FlowMapError
    )
    while len(fields) > 1 and not fields[-1].strip():  # trailing separators of a spreadsheet
        fields.pop()
    keys = [_column_key(f, line_no) for f in fields]
    _by_unit_only(fields, keys)
    index: list[int] = []
    missing: list[str] = []
    for what, options in _CANONICAL.items():
        found = [n for n, key in enumerate(keys) if key in options]
        if len(found) > 1:
            listed = ", ".join(fields[n].strip() for n in found)
            raise FlowMapError(f"several {what} columns ({listed}); give exactly one", line=line_no)
        if found:
            index.append(found[0])
        else:
            missing.append(f"{what} ({' or '.join(options)})")
    if missing:
        raise FlowMapError(
            f"missing required column(s): {', '.join(missing)}; "
            f"the header has {', '.join(repr(f.strip()) for f in fields)} "
            "(fields separated by commas, semicolons or tabs; units may be given in brackets, "
            "e.g. 'Q [l/min]')",
            line=line_no,
        )
    u_i, dp_i, q_i = index
    names = (fields[u_i].strip(), fields[dp_i].strip(), fields[q_i].strip())
    canon = (str(keys[u_i]), str(keys[dp_i]), str(keys[q_i]))
    if canon[0] == "current_ma" and not (
        max_current_ma is not None and math.isfinite(max_current_ma) and max_current_ma > 0.0
    ):
        raise FlowMapError(
            "commands given as current need the maximum coil current (max_current_ma > 0), "
            f"got {max_current_ma!r}",
            line=line_no,
            column=names[0],
        )
    return _Header(len(fields), (u_i, dp_i, q_i), names, canon, sep)


def _by_unit_only(fields: list[str], keys: list[str | None]) -> None:
    """Fill in a missing quantity from the one unnamed column carrying its unit, in place.

    ``Druck [bar]`` or ``Durchfluss [l/min]`` name no known quantity, but their units do.
    """
    for what, options in _CANONICAL.items():
        if any(key in options for key in keys):
            continue
        candidates = []
        for n, (text, key) in enumerate(zip(fields, keys)):
            m = _UNIT_HEADER.fullmatch(text.strip())
            if key is None and m is not None:
                unit = re.sub(r"\s+", "", m.group("unit")).lower()
                if unit in _UNITS[what]:
                    candidates.append((n, _UNITS[what][unit]))
        if len(candidates) == 1:
            n, column = candidates[0]
            keys[n] = column


def _parse_number(text: str, line_no: int, column: str, decimal_comma: bool = False) -> float:
    return dialect.parse_number(text, line_no, column, decimal_comma, FlowMapError)


def _parse_row(
    fields: list[str], line_no: int, header: _Header, max_current_ma: float | None
) -> _Point:
    if len(fields) > header.n_fields and not any(f.strip() for f in fields[header.n_fields :]):
        fields = fields[: header.n_fields]  # trailing empty fields of a spreadsheet export
    if len(fields) != header.n_fields:
        hint = ""
        if len(fields) > header.n_fields and header.delimiter == ",":
            hint = " (decimal commas need ';' as the separator)"
        raise FlowMapError(
            f"expected {header.n_fields} fields as in the header, got {len(fields)}{hint}",
            line=line_no,
        )
    u_name, dp_name, q_name = header.names
    comma = header.decimal_comma
    u = _parse_number(fields[header.index[0]], line_no, u_name, comma)
    dp = _parse_number(fields[header.index[1]], line_no, dp_name, comma)
    q = _parse_number(fields[header.index[2]], line_no, q_name, comma)
    u_max = 100.0 if header.keys[0] == "command_pct" else float(max_current_ma or 0.0)
    if not 0.0 <= u <= u_max:
        raise FlowMapError(f"command {u:g} is outside [0, {u_max:g}]", line=line_no, column=u_name)
    if not dp > 0.0:
        raise FlowMapError(f"pressure drop must be > 0, got {dp:g}", line=line_no, column=dp_name)
    dp_limit = _MAX_DP_PA / _DP_COLUMNS[header.keys[1]]
    if dp > dp_limit:
        raise FlowMapError(
            f"pressure drop {dp:g} is beyond the plausible maximum of {dp_limit:g} "
            f"(10000 bar); check the unit",
            line=line_no,
            column=dp_name,
        )
    if q < 0.0:
        raise FlowMapError(f"flow must be >= 0, got {q:g}", line=line_no, column=q_name)
    q_limit = _MAX_Q_M3_S / _Q_COLUMNS[header.keys[2]]
    if q > q_limit:
        raise FlowMapError(
            f"flow {q:g} is beyond the plausible maximum of {q_limit:g} (100000 L/min); "
            "check the unit",
            line=line_no,
            column=q_name,
        )
    return _Point(u, dp, q, line_no)


def _build_grid(
    points: dict[tuple[float, float], _Point], header: _Header
) -> tuple[tuple[list[float], list[float], list[list[float]]], list[str]]:
    """Arrange points on the (ΔP, command) grid and check it; returns grid and warnings."""
    u_name, dp_name, q_name = header.names
    curves: dict[float, dict[float, _Point]] = {}
    for (dp, u), point in points.items():
        curves.setdefault(dp, {})[u] = point
    dps = sorted(curves)
    commands = sorted({u for _, u in points})
    for dp in dps:
        curve = curves[dp]
        if len(curve) != len(commands):
            u_missing = next(u for u in commands if u not in curve)
            other = next(points[(d, u_missing)] for d in dps if (d, u_missing) in points)
            raise FlowMapError(
                f"not a full grid: the curve at {dp_name} = {dp:g} has no point at "
                f"{u_name} = {u_missing:g} (the curve at {dp_name} = {other.dp:g} has it, "
                f"line {other.line}); every curve needs the same commands",
                line=min(p.line for p in curve.values()),
                column=u_name,
            )
    if len(dps) < 2:
        raise FlowMapError(
            f"only {len(dps)} pressure-drop curve ({dp_name} = {dps[0]:g}); need at least 2",
            column=dp_name,
        )
    if len(commands) < 3:
        raise FlowMapError(
            f"only {len(commands)} commands per curve; need at least 3", column=u_name
        )
    rows = [[curves[dp][u] for u in commands] for dp in dps]
    warnings: list[str] = []
    for dp, row in zip(dps, rows, strict=True):
        for prev, point in itertools.pairwise(row):
            if point.q < prev.q:
                raise FlowMapError(
                    f"flow decreases with command on the curve at {dp_name} = {dp:g}: "
                    f"{q_name} = {point.q:g} at {u_name} = {point.u:g} is below "
                    f"{prev.q:g} at {u_name} = {prev.u:g} (line {prev.line})",
                    line=point.line,
                    column=q_name,
                )
        if row[0].q > 0.0:
            warnings.append(
                f"the curve at {dp_name} = {dp:g} is open at its lowest command "
                f"({q_name} = {row[0].q:g} at {u_name} = {row[0].u:g}, line {row[0].line}): "
                "the valve never closes"
            )
        elif row[-1].q == 0.0:
            warnings.append(
                f"the curve at {dp_name} = {dp:g} has zero flow at every command: "
                "the valve never opens"
            )
    for j, u in enumerate(commands):
        drops = [(a[j], b[j]) for a, b in itertools.pairwise(rows) if b[j].q < a[j].q]
        if drops:
            text = "; ".join(
                f"{a.q:g} at {dp_name} = {a.dp:g} (line {a.line}) to {b.q:g} at "
                f"{dp_name} = {b.dp:g} (line {b.line})"
                for a, b in drops
            )
            warnings.append(
                f"flow is not monotone in pressure drop at {u_name} = {u:g}: {q_name} falls "
                f"from {text}"
            )
    grid = (commands, dps, [[p.q for p in row] for row in rows])
    return grid, warnings
