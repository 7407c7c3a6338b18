"""Measured logs from a real rig: read, validate and convert to SI; write a run as one.

A measured log is a CSV with one row per sample and units in the header names
(docs/calibration.md, §Measured logs): time ``t_s``/``t_ms``; the boom angle ``q_rad``/``q_deg``
or the cylinder's pin-to-pin length ``x_m``/``x_mm``; chamber pressures ``p1_*``, ``p2_*`` and
optionally supply and tank pressure ``ps_*``, ``pr_*`` in ``_pa``, ``_bar``, ``_psi`` or
``_mpa``; the five valve commands ``u1_pct … u5_pct`` or ``u1_ma … u5_ma``; optionally the
working ``mode``. It is read in every dialect of :mod:`progvalve.csv_dialect`.

:func:`read_measured_log` returns a :class:`MeasuredLog` whose series carry the SI names of a
run's logged series (``t_s``, ``q_rad``, ``p1_pa``, ..., ``u1_pct``); a bad file raises
:class:`~progvalve.errors.MeasuredLogError` naming the line, the column and the problem.
:func:`write_measured_log` writes the *measured* series of a simulated run
(``q_meas_rad``, ``p1_meas_pa``, ...) as such a file, in chosen units and rate.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import math
import os
import re
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import IO, Any, Literal

import numpy as np
from numpy.typing import NDArray

from progvalve import csv_dialect as dialect
from progvalve import logformats
from progvalve.boom import BoomParams
from progvalve.config import RIG_PLANT
from progvalve.errors import ConfigError, MeasuredLogError
from progvalve.modes import Mode
from progvalve.units import PA_PER_BAR, PA_PER_MPA, PA_PER_PSI
from progvalve.valves import N_VALVES

__all__ = [
    "ANGLE_MARGIN_RAD",
    "LOG_SERIES",
    "MAX_LOG_BYTES",
    "MIN_ROWS",
    "P_MAX_PA",
    "P_MIN_PA",
    "UNIFORM_TOLERANCE",
    "LogChannels",
    "MeasuredLog",
    "guess_channel_map",
    "inspect_log",
    "read_measured_log",
    "resolution",
    "write_measured_log",
]

FloatArray = NDArray[np.float64]

MAX_LOG_BYTES = 50 * 1024 * 1024
"""Largest log file read by default (50 MiB)."""
MIN_ROWS = 10
"""Fewest samples of a log: fewer give neither a sample rate nor a derivative worth the name."""
P_MIN_PA = -101_325.0
"""Lowest gauge pressure a sensor can read: absolute vacuum (−1 standard atmosphere)."""
P_MAX_PA = 1.2 * RIG_PLANT["line_relief_pa"]
"""Highest pressure accepted: the line relief setting (docs/model/rig.md, §Line reliefs) plus 20 %
for the override of a relief valve at full flow; above it the unit is wrong or the sensor
broken."""
ANGLE_MARGIN_RAD = 0.05
"""Angles (and the equivalent cylinder lengths) may lie this far outside the joint range
(end-stop compliance, an encoder's zero offset)."""
X_MARGIN_M = 0.005
"""Pin-to-pin lengths may lie this far outside ``x_min … x_min + stroke``."""
UNIFORM_TOLERANCE = 0.01
"""Sampling is uniform when every interval is within this fraction of the median interval."""

LOG_SERIES: tuple[str, ...] = (
    "t_s",
    "q_rad",
    "p1_pa",
    "p2_pa",
    "ps_pa",
    "pr_pa",
    *(f"u{i}_pct" for i in range(1, N_VALVES + 1)),
)
"""SI series of every log, in this order; ``mode`` follows when the file has the column."""

_PRESSURE_UNITS = {"pa": 1.0, "bar": PA_PER_BAR, "psi": PA_PER_PSI, "mpa": PA_PER_MPA}
_QUANTITIES: dict[str, tuple[str, Mapping[str, float | None]]] = {
    # header name: (SI series, {unit: factor to SI}); None: mA, scaled by the max current
    "t": ("t_s", {"s": 1.0, "ms": 1.0e-3}),
    "q": ("q_rad", {"rad": 1.0, "deg": math.pi / 180.0}),
    "x": ("x_m", {"m": 1.0, "mm": 1.0e-3}),
    "p1": ("p1_pa", _PRESSURE_UNITS),
    "p2": ("p2_pa", _PRESSURE_UNITS),
    "ps": ("ps_pa", _PRESSURE_UNITS),
    "pr": ("pr_pa", _PRESSURE_UNITS),
    **{f"u{i}": (f"u{i}_pct", {"pct": 1.0, "ma": None}) for i in range(1, N_VALVES + 1)},
}
_UNIT_ALIASES = {"%": "pct", "percent": "pct", "°": "deg", "degree": "deg", "degrees": "deg"}
"""Units in brackets (``u1 [%]``, ``q [°]``) and their names in ``name_unit`` headers."""
_GROUPS = {"q": "angle", "x": "angle"}
"""Header names that give the same quantity: only one may be present."""
_REQUIRED = ("t", "angle", "p1", "p2", *(f"u{i}" for i in range(1, N_VALVES + 1)))
_NUMERIC_CHARS = re.compile(r"[^0-9eE+\-.\s]")
"""A cell with any other character is checked by the strict number parser."""

TimeUnit = Literal["s", "ms"]
AngleUnit = Literal["rad", "deg", "m", "mm"]
PressureUnit = Literal["pa", "bar", "psi", "mpa"]
CommandUnit = Literal["pct", "ma"]
_DECIMALS: dict[str, int] = {
    "s": 6,
    "ms": 3,
    "rad": 6,
    "deg": 4,
    "m": 6,
    "mm": 3,
    "pa": 0,
    "bar": 4,
    "psi": 2,
    "mpa": 6,
    "pct": 3,
    "ma": 4,
}
"""Decimals written by :func:`write_measured_log` per unit (see :func:`resolution`)."""


def resolution(unit: str, max_current_ma: float | None = None) -> float:
    """The step, in SI units (s, rad, m, Pa, %), of a value written in ``unit`` by
    :func:`write_measured_log`: reading it back is within half of it."""
    if unit not in _DECIMALS:
        raise ConfigError("units", f"unknown unit {unit!r}; known: {', '.join(_DECIMALS)}")
    step = 10.0 ** -_DECIMALS[unit]
    if unit == "ma":
        if max_current_ma is None:
            raise ConfigError("max_current_ma", "commands in mA need max_current_ma")
        return step / max_current_ma * 100.0
    factors: dict[str, float] = {
        **_PRESSURE_UNITS,
        "s": 1.0,
        "ms": 1.0e-3,
        "rad": 1.0,
        "deg": math.pi / 180.0,
        "m": 1.0,
        "mm": 1.0e-3,
        "pct": 1.0,
    }
    return step * factors[unit]


@dataclass(frozen=True)
class MeasuredLog:
    """A parsed, validated measured log in SI units (docs/calibration.md, §Measured logs)."""

    series: dict[str, FloatArray]
    """:data:`LOG_SERIES` (and ``mode``, the :class:`~progvalve.modes.Mode` value, when the
    file gives it), each ``n_rows`` float64 values."""
    duration_s: float
    """Time from the first to the last sample."""
    sample_rate_hz: float
    """1 / the median sampling interval."""
    uniform: bool
    """Every interval within :data:`UNIFORM_TOLERANCE` of the median."""
    dt_min_s: float
    dt_max_s: float
    columns: tuple[str, ...]
    """The file's header fields that were read, as written."""
    sources: dict[str, str]
    """Per SI series, the file column it came from, or ``"default"``."""
    warnings: tuple[str, ...] = ()
    comments: tuple[str, ...] = ()
    ignored_columns: tuple[str, ...] = ()
    max_current_ma: float | None = None
    format: str = "csv"
    """The file's format (:func:`progvalve.logformats.detect_format`)."""
    channel_map: dict[str, str] = field(default_factory=dict)
    """The channel map it was read with (project name → the log's own name), as given."""

    @property
    def n_rows(self) -> int:
        return int(self.series["t_s"].size)

    @property
    def mode(self) -> NDArray[np.int64] | None:
        """The logged working mode per sample, or None when the file has no ``mode`` column
        (then it is to be inferred from the commands)."""
        m = self.series.get("mode")
        return None if m is None else m.astype(np.int64)

    @property
    def ranges(self) -> dict[str, tuple[float, float]]:
        """Smallest and largest value of each series."""
        return {k: (float(v.min()), float(v.max())) for k, v in self.series.items()}

    def metadata(self) -> dict[str, Any]:
        """Everything but the series, as JSON-ready values."""
        return {
            "n_rows": self.n_rows,
            "duration_s": self.duration_s,
            "sample_rate_hz": self.sample_rate_hz,
            "uniform": self.uniform,
            "dt_min_s": self.dt_min_s,
            "dt_max_s": self.dt_max_s,
            "columns": list(self.columns),
            "sources": dict(self.sources),
            "ranges": {k: list(v) for k, v in self.ranges.items()},
            "fields": list(self.series),
            "has_mode": "mode" in self.series,
            "warnings": list(self.warnings),
            "comments": list(self.comments),
            "ignored_columns": list(self.ignored_columns),
            "max_current_ma": self.max_current_ma,
            "format": self.format,
            "channel_map": dict(self.channel_map),
        }


@dataclass(frozen=True)
class _Column:
    index: int
    name: str  # as written
    quantity: str  # header quantity: t, q, x, p1, ..., mode
    unit: str | None
    factor: float | None  # to SI; None for mA


@dataclass
class _Header:
    fields: list[str]
    delimiter: str
    columns: dict[str, _Column] = field(default_factory=dict)  # by quantity group
    ignored: list[str] = field(default_factory=list)

    @property
    def decimal_comma(self) -> bool:
        return self.delimiter == ";"


def _split_name(text: str) -> tuple[str, str | None]:
    """(quantity name, unit) of a header field: ``p1_bar``, ``P1 [bar]``, ``u1 [%]``."""
    s = text.strip()
    m = dialect.UNIT_HEADER.fullmatch(s)
    if m is not None:
        name = re.sub(r"[\s_\-.]+", "", m.group("name")).lower()
        unit = re.sub(r"\s+", "", m.group("unit")).lower()
        return name, _UNIT_ALIASES.get(unit, unit)
    name, sep, unit = s.lower().partition("_")
    return name.strip(), (_UNIT_ALIASES.get(unit, unit) if sep else None)


def _column(text: str, index: int, line_no: int | None, shown: str | None = None) -> _Column | None:
    """The column a header field (or a channel's project name) ``text`` reads, None for an
    extra column; an unknown unit raises. ``shown`` is the name the file gives it (default
    ``text``): the column's name and the one a refusal names."""
    name, unit = _split_name(text)
    label = (shown if shown is not None else text).strip()
    if name == "mode" and unit is None:
        return _Column(index, label, "mode", None, 1.0)
    if name not in _QUANTITIES:
        return None
    units = _QUANTITIES[name][1]
    if unit is None or unit not in units:
        got = "no unit" if unit is None else f"unknown unit {unit!r}"
        known = ", ".join(f"{name}_{u}" for u in units)
        named = f" (the channel map's {text.strip()!r})" if shown is not None else ""
        raise MeasuredLogError(
            f"{got} for {name}{named}; use one of {known}", line=line_no, column=label
        )
    return _Column(index, label, name, unit, units[unit])


_ALTERNATIVES = {
    "t": "t_s or t_ms",
    "angle": "q_rad, q_deg, x_m or x_mm",
    "p1": "p1_pa, p1_bar, p1_psi or p1_mpa",
    "p2": "p2_pa, p2_bar, p2_psi or p2_mpa",
    **{f"u{i}": f"u{i}_pct or u{i}_ma" for i in range(1, N_VALVES + 1)},
}
"""The names each required quantity may have."""


def _resolve_columns(
    fields: Sequence[tuple[str, str]],
    line_no: int | None,
    max_current_ma: float | None,
    *,
    noun: str = "column",
    required: Sequence[str] = _REQUIRED,
    prefer: Mapping[str, str] | None = None,
) -> tuple[dict[str, _Column], list[str]]:
    """The columns by quantity group, and the names of the extra ones, of ``fields``: per
    field (or channel) the name it is read as and the name the file gives it.

    ``prefer`` (group → name in the file) is what a channel map named: another field of the
    same group is then extra, not a conflict. Raises for a duplicate or conflicting column,
    a missing required one, or commands in mA without ``max_current_ma``.
    """
    prefer = prefer or {}
    columns: dict[str, _Column] = {}
    ignored: list[str] = []
    for i, (text, shown) in enumerate(fields):
        name, _ = _split_name(text)
        group = _GROUPS.get(name, name)
        if group in prefer and prefer[group] != shown.strip():
            ignored.append(shown.strip())
            continue
        col = _column(text, i, line_no, None if text == shown else shown)
        if col is None:
            ignored.append(shown.strip())
            continue
        group = _GROUPS.get(col.quantity, col.quantity)
        first = columns.get(group)
        if first is not None:
            same = first.quantity == col.quantity and first.unit == col.unit
            problem = f"duplicate {noun}" if same else f"conflicting {noun}s"
            fix = "give it once" if noun == "column" else "map one of them with channels"
            raise MeasuredLogError(
                f"{problem}: {first.name!r} and {col.name!r} both give the "
                f"{'angle' if group == 'angle' else col.quantity}; {fix}",
                line=line_no,
                column=col.name,
            )
        columns[group] = col
    missing = [q for q in required if q not in columns]
    if missing:
        listed = "; ".join(_ALTERNATIVES[q] for q in missing)
        has = "the header has" if noun == "column" else "the file's channels are"
        raise MeasuredLogError(
            f"missing required {noun}(s): {listed}; {has} "
            f"{', '.join(repr(shown.strip()) for _, shown in fields) or 'none'}",
            line=line_no,
            column=_ALTERNATIVES[missing[0]].split(" ")[0].rstrip(","),
        )
    for col in columns.values():
        if col.unit == "ma" and not (
            max_current_ma is not None and math.isfinite(max_current_ma) and max_current_ma > 0.0
        ):
            raise MeasuredLogError(
                "commands given as current need the coil's maximum current "
                f"(max_current_ma > 0), got {max_current_ma!r}",
                line=line_no,
                column=col.name,
            )
    return columns, ignored


def _checked_map(channels: Mapping[str, str] | None) -> dict[str, str]:
    """The channel map (project name with its unit → the log's own name), checked: every
    key a known quantity with a known unit (:func:`_column`), each quantity and each of the
    log's names at most once. Returns it as the log's name → the project name."""
    if not channels:
        return {}
    out: dict[str, str] = {}
    groups: dict[str, str] = {}
    for key, source in channels.items():
        if not (isinstance(key, str) and isinstance(source, str) and source.strip()):
            raise MeasuredLogError(
                f"channels: {key!r} must map to the name of one of the log's channels, got "
                f"{source!r}",
                column=str(key),
            )
        col = _column(key, 0, None, source)
        if col is None:
            known = "t_s, t_ms, q_rad, q_deg, x_m, x_mm, p1_bar, …, u1_pct, u1_ma, …, mode"
            raise MeasuredLogError(
                f"channels: {key!r} is not a quantity of a log ({known}); its name carries "
                "the unit",
                column=source,
            )
        group = _GROUPS.get(col.quantity, col.quantity)
        if group in groups:
            raise MeasuredLogError(
                f"channels: {groups[group]!r} and {key!r} both give the "
                f"{'angle' if group == 'angle' else col.quantity}; map it once",
                column=source,
            )
        if source in out:
            raise MeasuredLogError(
                f"channels: the channel {source!r} is mapped twice ({out[source]!r} and {key!r})",
                column=source,
            )
        groups[group] = key
        out[source] = key
    return out


def _parse_header(
    line: str,
    line_no: int,
    delimiter: str | None,
    max_current_ma: float | None,
    renamed: Mapping[str, str],
) -> _Header:
    def known(f: str) -> bool:
        return _column(renamed.get(f.strip(), f), 0, line_no) is not None

    fields, sep = dialect.choose_delimiter(line, line_no, delimiter, known, MeasuredLogError)
    while len(fields) > 1 and not fields[-1].strip():  # trailing separators of a spreadsheet
        fields.pop()
    header = _Header(fields, sep)
    absent = [name for name in renamed if name not in {f.strip() for f in fields}]
    if absent:
        raise MeasuredLogError(
            f"channels: {renamed[absent[0]]!r} is mapped to the column {absent[0]!r}, which "
            f"the header does not have; it has {', '.join(repr(f.strip()) for f in fields)}",
            line=line_no,
            column=absent[0],
        )
    prefer = {_group_of(key): name for name, key in renamed.items()}
    header.columns, header.ignored = _resolve_columns(
        [(renamed.get(f.strip(), f), f) for f in fields], line_no, max_current_ma, prefer=prefer
    )
    return header


def _group_of(key: str) -> str:
    name, _ = _split_name(key)
    return _GROUPS.get(name, name)


def _columns(body: list[tuple[int, str]], header: _Header) -> list[list[str]]:
    """The cells of the data lines, column by column, each line as many as the header.

    Plain lines are split all at once; a line with quotes or another number of separators
    goes through :func:`progvalve.csv_dialect.split_fields` alone (which names its line).
    """
    n, sep = len(header.fields), header.delimiter
    texts = [line for _, line in body]
    for k, (line_no, line) in enumerate(body):
        if line.count(sep) == n - 1 and '"' not in line:
            continue
        cells = dialect.split_fields(line, line_no, sep, MeasuredLogError)
        if len(cells) > n and not any(c.strip() for c in cells[n:]):
            cells = cells[:n]  # trailing empty fields of a spreadsheet export
        if len(cells) != n:
            hint = ""
            if len(cells) > n and sep == ",":
                hint = " (decimal commas need ';' as the separator)"
            raise MeasuredLogError(
                f"expected {n} fields as in the header, got {len(cells)}{hint}", line=line_no
            )
        for j, cell in enumerate(cells):
            if sep in cell:
                raise MeasuredLogError(
                    f"the quoted cell {cell!r} holds the separator {sep!r}",
                    line=line_no,
                    column=header.fields[j].strip(),
                )
        texts[k] = sep.join(cells)
    flat = sep.join(texts).split(sep)
    return [flat[j::n] for j in range(n)]


def _numbers(
    cells: Sequence[str], lines: NDArray[np.int64], header: _Header, col: _Column
) -> FloatArray:
    """A column's cells as float64: vectorised for plain numbers, each cell through the strict
    parser of :mod:`progvalve.csv_dialect` where anything else appears (to name the line)."""
    comma = header.decimal_comma
    values: Sequence[str] = [c.replace(",", ".") for c in cells] if comma else cells
    if _NUMERIC_CHARS.search("".join(values)) is None and all(values):
        try:
            out = np.array(values, dtype=np.float64)
        except ValueError:
            pass  # a malformed number: the strict parser below names it
        else:
            if np.isfinite(out).all():
                return out  # else an overflow such as 1e999, named below
    return np.array(
        [
            dialect.parse_number(c, n, col.name, comma, MeasuredLogError)
            for c, n in zip(cells, lines.tolist(), strict=True)
        ],
        dtype=np.float64,
    )


def _first(mask: NDArray[np.bool_]) -> int | None:
    idx = np.flatnonzero(mask)
    return int(idx[0]) if idx.size else None


def _fmt_range(lo: float, hi: float, col: _Column) -> str:
    factor = col.factor
    if factor is None or col.unit is None:  # already in the file's unit
        return f"[{lo:g}, {hi:g}] {col.unit or ''}".rstrip()
    return f"[{lo / factor:.6g}, {hi / factor:.6g}] {col.unit}"


def read_measured_log(
    data: dialect.Source,
    boom: BoomParams | None = None,
    max_current_ma: float | None = None,
    *,
    channels: Mapping[str, str] | None = None,
    max_bytes: int = MAX_LOG_BYTES,
) -> MeasuredLog:
    """Parse and validate a measured log into SI units (docs/calibration.md, §Measured logs).

    The format is recognised from the file's bytes (:func:`progvalve.logformats.detect_format`):
    a CSV, or a MATLAB, HDF5, Parquet, TDMS or MDF file whose channels are read one at a time
    (:mod:`progvalve.logformats`, docs/calibration.md, §Formats). A CSV is read in chunks
    (:class:`progvalve.csv_dialect.TextSource`) and its numbers are converted a chunk at a
    time into preallocated float64 columns, so a large log needs little more memory than its
    series: neither its text nor a Python object per cell is held whole (docs/calibration.md,
    §Large logs).

    Parameters
    ----------
    data:
        File contents (bytes, or already decoded text, which is a CSV), a path or a seekable
        binary file.
    boom:
        The machine: its kinematics turn a cylinder length into the angle, its joint range
        bounds the angle, its P_s and P_r stand in for missing ``ps_*``/``pr_*`` columns.
        Default: the reference boom.
    max_current_ma:
        Full-scale coil current, mA, needed when the commands are ``u*_ma``.
    channels:
        The channel map: a project name with its unit (``t_s``, ``q_deg``, ``p1_bar``,
        ``u3_ma``, ``mode``, …) → the log's own name of that column or channel
        (``"Zeit"``, ``"rig/P_head"``). Quantities it does not name are found by their
        names in the file.
    max_bytes:
        Size limit of the file.

    Raises
    ------
    MeasuredLogError
        With ``line`` (1-based physical line of a CSV) and ``column`` (as written in the
        header, or the channel's name) where they apply.
    """
    boom = boom or BoomParams()
    renamed = _checked_map(channels)
    with _Binary.open(data, max_bytes) as binary:
        if binary is not None:
            limit = logformats.max_samples(max_bytes)
            with (
                logformats.open_channels(binary.stream, binary.format, limit=limit) as cf,
                logformats.unreadable(binary.format),
            ):
                log = _channel_log(cf, renamed, boom, max_current_ma)
            return dataclasses.replace(log, format=binary.format, channel_map=dict(channels or {}))
    with dialect.TextSource(data, max_bytes, MeasuredLogError) as source:
        try:
            log = _parse(source, boom, max_current_ma, renamed)
        except MeasuredLogError as exc:
            if not source.latin1:
                raise
            raise dialect.encoding_error(source.decoded(), exc) from None
        if source.latin1:
            log = _with_warning(log, dialect.latin1_note(source.decoded()))
    return dataclasses.replace(log, channel_map=dict(channels or {}))


class _Binary:
    """A log file that is not text: its stream (at 0) and format; ``open`` yields None for
    a CSV (text, or bytes without a binary format's magic number)."""

    def __init__(self, stream: IO[bytes], fmt: logformats.LogFormat) -> None:
        self.stream, self.format = stream, fmt

    @staticmethod
    @contextlib.contextmanager
    def open(data: dialect.Source, max_bytes: int) -> Iterator[_Binary | None]:
        if isinstance(data, str):
            yield None
            return
        with contextlib.ExitStack() as stack:
            if isinstance(data, bytes | bytearray | memoryview):
                stream: IO[bytes] = io.BytesIO(bytes(data[: logformats.HEAD_BYTES]))
                size = len(data)
            elif isinstance(data, os.PathLike):
                stream = stack.enter_context(open(data, "rb"))
                size = os.fstat(stream.fileno()).st_size
            else:
                stream = data  # type: ignore[assignment]
                size = stream.seek(0, os.SEEK_END)
            stream.seek(0)
            fmt = logformats.detect_format(stream.read(logformats.HEAD_BYTES))
            stream.seek(0)
            if fmt == "csv":
                yield None
                return
            if size > max_bytes:
                raise dialect.too_large(MeasuredLogError, size, max_bytes)
            if isinstance(data, bytes | bytearray | memoryview):
                stream = io.BytesIO(bytes(data))
            elif not isinstance(stream, io.BufferedReader):
                stream = stack.enter_context(_on_disk(stream))
            yield _Binary(stream, fmt)


def _on_disk(stream: IO[bytes]) -> contextlib.AbstractContextManager[IO[bytes]]:
    """The file on disk behind ``stream`` opened again as a plain buffered file with its own
    offset (the libraries read such a file in place; through a wrapper such as a spooled
    temporary file some of them copy what they read), else ``stream`` itself, left open."""
    try:
        fd = stream.fileno()
        stream.flush()
        return open(f"/proc/self/fd/{fd}", "rb")
    except (OSError, AttributeError, ValueError, io.UnsupportedOperation):
        return contextlib.nullcontext(stream)


def _auto_name(channel: logformats.Channel) -> str:
    """The project name a channel is read as without a map: its name's last part
    (``rig/p1_bar`` is ``p1_bar``) or, with no unit in it, that part with the unit the file
    gives the channel (``P1`` in ``bar`` is ``p1_bar``)."""
    leaf = channel.leaf
    name, unit = _split_name(leaf)
    if unit is None and channel.unit and name in _QUANTITIES:
        return f"{name}_{channel.unit.strip()}"
    return leaf


def _channel_log(
    cf: logformats.ChannelFile,
    renamed: Mapping[str, str],
    boom: BoomParams,
    max_current_ma: float | None,
) -> MeasuredLog:
    """The log of a binary file's channels: mapped by ``renamed`` (the file's name → the
    project name) or found by name, put on one time base, then checked as a CSV's columns."""
    names = {c.name for c in cf.channels}
    absent = [n for n in renamed if n not in names]
    if absent:
        listed = ", ".join(repr(c.name) for c in cf.channels[:40]) or "none"
        raise MeasuredLogError(
            f"missing channel: {renamed[absent[0]]!r} is mapped to {absent[0]!r}, which the "
            f"file does not have; its channels are {listed}",
            column=absent[0],
        )
    if not cf.channels:
        raise MeasuredLogError(
            f"no recognisable channel: the {logformats.BINARY_FORMATS[cf.format]} file holds no "
            "vector of numbers"
        )
    fields = [(renamed.get(c.name) or _auto_name(c), c.name) for c in cf.channels]
    prefer = {_group_of(key): name for name, key in renamed.items()}
    timed = all(c.time_base is not None for c in cf.channels)
    required = [q for q in _REQUIRED if not (q == "t" and timed)]
    columns, ignored = _resolve_columns(
        fields, None, max_current_ma, noun="channel", required=required, prefer=prefer
    )
    rasters = _Rasters(cf, columns)
    return _validated(
        rasters.columns,
        rasters.values,
        _Where(),
        boom,
        max_current_ma,
        ignored=ignored,
        warnings=rasters.warnings,
    )


class _Rasters:
    """The used channels of a binary log on one time base
    (docs/calibration.md, §Channel maps): each channel's samples lie on its own time base
    or, without one, on the time channel's; when these differ, every channel is resampled
    linearly (the mode: the last sample before) onto the fastest of them, over the time they
    all cover."""

    def __init__(self, cf: logformats.ChannelFile, columns: dict[str, _Column]) -> None:
        self.cf = cf
        self.warnings: list[str] = []
        self._t_values: FloatArray | None = None
        self.channel = {g: cf.channels[c.index] for g, c in columns.items()}
        tcol = columns.get("t")
        bases: dict[str, FloatArray] = {}  # time base key → its times, s
        self.base_of: dict[str, str] = {}  # group → its time base key
        for group, ch in self.channel.items():
            if group == "t":
                continue
            if ch.time_base is not None:
                key = ch.time_base
                if key not in bases:
                    bases[key] = self._increasing(cf.time_s(ch.name), ch.name, "its time base")
            elif tcol is not None:
                key = "t"
                if key not in bases:
                    t_raw = cf.values(self.channel["t"].name)
                    self._numeric(t_raw, self.channel["t"], tcol)
                    t = t_raw * float(tcol.factor or 1.0)
                    bases[key] = self._increasing(t, tcol.name, "time", t_raw, tcol)
                    self._t_values = t_raw
            else:
                raise MeasuredLogError(
                    f"channel {ch.name!r} has no time base of its own: map a time channel "
                    "(t_s or t_ms) to put it on one",
                    column=ch.name,
                )
            if ch.n_samples != bases[key].size:
                base = tcol.name if key == "t" and tcol is not None else key
                raise MeasuredLogError(
                    f"channel {ch.name!r} has {ch.n_samples} samples but its time base "
                    f"({base}) has {bases[key].size}: the raster cannot be resampled",
                    column=ch.name,
                )
            self.base_of[group] = key
        fastest = min(bases, key=lambda k: (float(np.median(np.diff(bases[k]))), k != "t"))
        t0 = max(float(b[0]) for b in bases.values())
        t1 = min(float(b[-1]) for b in bases.values())
        target = bases[fastest]
        self.target = target[(target >= t0) & (target <= t1)]
        if self.target.size < MIN_ROWS:
            spans = "; ".join(f"{self._owner(k)}: {b[0]:g} … {b[-1]:g} s" for k, b in bases.items())
            raise MeasuredLogError(
                f"the channels' time bases do not overlap ({spans}): the rasters cannot be "
                "resampled onto one",
                column=self._owner(fastest),
            )
        self.bases = bases
        self.fastest = fastest
        # the mode first: a logger's texts may cost a reader more than the numbers, and
        # nothing else is held yet
        mode = self.channel.get("mode")
        self._mode = None if mode is None else _mode_codes(cf, mode)
        others = [k for k in bases if k != fastest]
        if others:
            rate = 1.0 / float(np.median(np.diff(target)))
            moved = ", ".join(
                f"{self._owner(k)} ({1.0 / float(np.median(np.diff(bases[k]))):.6g} Hz)"
                for k in others
            )
            self.warnings.append(
                f"channels on {len(bases)} time bases: resampled linearly onto the fastest, "
                f"{self._owner(fastest)} ({rate:.6g} Hz): {moved}"
            )
        if self.target.size < target.size:
            self.warnings.append(
                f"kept {t0:g} … {t1:g} s, the time every channel covers "
                f"({target.size - self.target.size} samples of the fastest raster left out)"
            )
        self.columns = dict(columns)
        if tcol is None or fastest != "t" or self.target.size < target.size or others:
            name = tcol.name if tcol is not None else f"time of {self._owner(fastest)}"
            factor = float(tcol.factor or 1.0) if tcol is not None else 1.0
            unit = tcol.unit if tcol is not None else "s"
            self.columns["t"] = _Column(-1, name, "t", unit, factor)
            self._t_raw: FloatArray | None = self.target / factor
        else:
            self._t_raw = None

    def _owner(self, key: str) -> str:
        """A channel on time base ``key``, to name it."""
        for group, k in self.base_of.items():
            if k == key:
                return (
                    repr(self.channel[group].name) if key != "t" else repr(self.channel["t"].name)
                )
        return repr(key)

    @staticmethod
    def _increasing(
        t: FloatArray,
        name: str,
        what: str,
        raw: FloatArray | None = None,
        col: _Column | None = None,
    ) -> FloatArray:
        dt = np.diff(t)
        i = _first(~(dt > 0.0))
        if i is not None:
            r = t if raw is None else raw
            unit = col.unit if col is not None else "s"
            raise MeasuredLogError(
                f"non-monotonic time: {what} of channel {name!r} goes from {r[i]:g} {unit} to "
                f"{r[i + 1]:g} {unit} at sample {i + 1}; samples must be in strictly "
                "increasing time",
                column=name,
            )
        if t.size < 2:
            raise MeasuredLogError(f"{what} of channel {name!r} has {t.size} samples", column=name)
        return t

    @staticmethod
    def _numeric(v: NDArray[Any], ch: logformats.Channel, col: _Column) -> None:
        if v.dtype.kind not in "f":
            raise MeasuredLogError(
                f"channel {ch.name!r} ({col.quantity}) holds text, not numbers", column=ch.name
            )
        i = _first(~np.isfinite(v))
        if i is not None:
            raise MeasuredLogError(
                f"not a finite number: {v[i]!r} at sample {i} of channel {ch.name!r}",
                column=ch.name,
            )

    def values(self, col: _Column) -> FloatArray:
        """The column's samples on the common time base (the time itself for ``t``)."""
        group = _GROUPS.get(col.quantity, col.quantity)
        if group == "t":
            if self._t_raw is not None:
                return self._t_raw
            t_raw, self._t_values = self._t_values, None  # read once, for its time base
            assert t_raw is not None
            return t_raw
        ch = self.channel[group]
        if group == "mode":
            codes, self._mode = self._mode, None
            assert codes is not None
            t = self.bases[self.base_of[group]]
            if t is self.target or (t.size == self.target.size and np.array_equal(t, self.target)):
                return codes
            k = np.searchsorted(t, self.target, side="right") - 1
            return codes[np.clip(k, 0, t.size - 1)]
        raw = self.cf.values(ch.name)
        self._numeric(raw, ch, col)
        t = self.bases[self.base_of[group]]
        if t.size == self.target.size and np.array_equal(t, self.target):
            return np.asarray(raw, dtype=np.float64)
        out: FloatArray = np.interp(self.target, t, raw)
        return out


def _mode_values(values: FloatArray, ch: logformats.Channel, known: str) -> FloatArray:
    """Mode values given as numbers: each one of the modes' integer values."""
    i = _first(~np.isin(values, [float(m.value) for m in Mode]))
    if i is not None:
        raise MeasuredLogError(
            f"unknown mode {values[i]:g} at sample {i} of channel {ch.name!r}; a mode is one "
            f"of {known}",
            column=ch.name,
        )
    return values


def _mode_codes(cf: logformats.ChannelFile, ch: logformats.Channel) -> FloatArray:
    """The working modes of a channel, as names (any case) or as their integer values."""
    known = ", ".join(f"{m.name} ({m.value})" for m in Mode)
    pieces: Iterator[NDArray[Any]] = cf.text_chunks(ch.name)
    if not ch.text:
        raw = cf.values(ch.name)
        if raw.dtype.kind not in "USO":
            return _mode_values(np.asarray(raw, dtype=np.float64), ch, known)
        pieces = iter([raw])  # texts the file did not declare as such
    codes = np.empty(ch.n_samples)
    k = 0
    for piece in pieces:
        labels, inverse = np.unique(piece.astype(str), return_inverse=True)
        lut = np.empty(labels.size)
        for j, label in enumerate(labels.tolist()):
            name = label.strip().upper()
            if name not in Mode.__members__:
                i = k + int(np.argmax(inverse.reshape(-1) == j))
                raise MeasuredLogError(
                    f"unknown mode {label!r} at sample {i} of channel {ch.name!r}; a mode is "
                    f"one of {known}",
                    column=ch.name,
                )
            lut[j] = float(Mode[name].value)
        codes[k : k + piece.size] = lut[inverse.reshape(-1)]
        k += piece.size
    return codes[:k]


@dataclass(frozen=True)
class LogChannels:
    """What a log file holds, read without its samples: its format, its columns or channels
    and a guess of the channel map (docs/calibration.md, §Channel maps)."""

    format: str
    channels: tuple[logformats.Channel, ...]
    guess: dict[str, str]
    """Project name with its unit → the channel it probably is (:func:`guess_channel_map`)."""


def inspect_log(data: dialect.Source, *, max_bytes: int = MAX_LOG_BYTES) -> LogChannels:
    """The format and the channels of a log file (a CSV's header columns, a binary file's
    channels with their sample counts, units and time bases), and a guess of their map; the
    samples are not read (a CSV's lines are counted)."""
    with _Binary.open(data, max_bytes) as binary:
        if binary is not None:
            with logformats.open_channels(binary.stream, binary.format) as cf:
                found = cf.channels
            return LogChannels(binary.format, found, guess_channel_map(found))
    with dialect.TextSource(data, max_bytes, MeasuredLogError) as source:
        lines = dialect.Lines()
        rows = 0
        for first_line_no, batch in source.lines():
            rows += dialect.sort_lines(lines, first_line_no, batch, MeasuredLogError)
            lines.body = []
        if lines.header is None:
            raise MeasuredLogError("empty log: no header row")
        fields, _ = dialect.choose_delimiter(
            lines.header,
            lines.header_line,
            lines.delimiter,
            lambda f: _split_name(f)[0] in _QUANTITIES,
            MeasuredLogError,
        )
        found = tuple(
            logformats.Channel(f.strip(), rows, unit=_split_name(f)[1]) for f in fields if f.strip()
        )
    return LogChannels("csv", found, guess_channel_map(found))


_GUESS_WORDS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("t", ("t", "time", "zeit", "timestamp", "timestamps", "sec", "seconds")),
    ("q", ("q", "angle", "boomangle", "winkel", "theta", "boom", "joint")),
    ("x", ("x", "stroke", "length", "position", "cylinder", "cyl", "hub", "weg")),
    ("p1", ("p1", "head", "cap", "bore", "kolben", "pa", "phead", "pcap", "pbore")),
    ("p2", ("p2", "rod", "ring", "annulus", "stange", "pb", "prod", "pring")),
    ("ps", ("ps", "supply", "pump", "system", "pp", "psupply", "ppump", "versorgung")),
    ("pr", ("pr", "tank", "return", "pt", "ptank", "preturn", "ruecklauf")),
    ("mode", ("mode", "modus", "workmode", "workingmode", "state")),
)
"""Words in channel names that hint at a quantity (after lower-casing, and with digits
telling the valve for commands)."""
_GUESS_UNITS = {
    "t": ("s", "ms"),
    "q": ("rad", "deg"),
    "x": ("m", "mm"),
    **{p: tuple(_PRESSURE_UNITS) for p in ("p1", "p2", "ps", "pr")},
}


def guess_channel_map(channels: Sequence[logformats.Channel]) -> dict[str, str]:
    """A guess of the channel map from the channels' names and units: a name that is already
    a project name (its last part, ``rig/p1_bar``) is taken as it is; otherwise words such as
    ``Zeit``, ``BoomAngle``, ``P_head``, ``rod``, ``supply``, ``tank``, ``valve 3`` or
    ``cmd3`` and the channel's unit (bar, psi, °, mA, %, …) suggest the quantity and its unit.
    Each quantity is guessed once, from the first channel that fits."""
    out: dict[str, str] = {}
    taken: set[str] = set()

    def put(key: str, name: str) -> None:
        group = _group_of(key)
        if group not in {_group_of(k) for k in out} and name not in taken:
            out[key] = name
            taken.add(name)

    for ch in channels:  # names that are project names already
        try:
            col = _column(ch.leaf, 0, None)
        except MeasuredLogError:
            col = None
        if col is not None:
            put("mode" if col.quantity == "mode" else f"{col.quantity}_{col.unit}", ch.name)
    for ch in channels:
        if ch.name in taken:
            continue
        words = [w for w in re.split(r"[^a-z0-9]+", ch.name.lower()) if w]
        squashed = "".join(words)
        unit = _UNIT_ALIASES.get((ch.unit or "").strip().lower(), (ch.unit or "").strip().lower())
        valve = re.search(r"([1-5])\D*$", ch.name)
        command_words = ("u", "cmd", "command", "valve", "ventil", "v", "i", "current", "y")
        if valve and (
            unit in ("ma", "pct") or any(w.rstrip("12345") in command_words for w in words)
        ):
            k = valve.group(1)
            put(f"u{k}_{'ma' if unit == 'ma' else 'pct'}", ch.name)
            continue
        for quantity, hints in _GUESS_WORDS:
            if not (set(words) & set(hints) or squashed in hints):
                continue
            units = _GUESS_UNITS.get(quantity)
            if units is None:  # the mode
                if ch.text or unit == "":
                    put("mode", ch.name)
                break
            if quantity in ("p1", "p2", "ps", "pr") and unit not in units and unit:
                continue
            if quantity == "q" and unit in ("m", "mm"):
                quantity, units = "x", _GUESS_UNITS["x"]
            default = {"t": "s", "q": "deg", "x": "mm"}.get(quantity, "bar")
            put(f"{quantity}_{unit if unit in units else default}", ch.name)
            break
    return out


def _with_warning(log: MeasuredLog, note: str) -> MeasuredLog:
    return dataclasses.replace(log, warnings=(note, *log.warnings))


class _Body:
    """The data lines of a log, converted a batch at a time into float64 columns.

    The columns are allocated once, for the most rows the file can hold
    (:meth:`progvalve.csv_dialect.TextSource.max_rows`, about the number of its lines), and
    filled in place: pages past the last row are never touched, so they take no memory, and
    there is no second copy to join. A refusal is kept, not raised, until the whole file is
    read, so that the error reported is the one a reading of the whole file at once reports:
    too few rows first, then the first malformed line, then column by column (time, angle,
    pressures, commands, mode) the first bad cell, each before that column's range checks.
    """

    def __init__(self, header: _Header, capacity: int) -> None:
        self.header = header
        self.used = sorted(header.columns.values(), key=lambda c: c.index)
        self.n_rows = 0
        """Data lines read."""
        self.filled = 0
        """Rows converted into the columns (all of them unless a line is malformed)."""
        self.last_line = 0
        self.malformed: MeasuredLogError | None = None
        self.values: dict[int, FloatArray] = {c.index: np.empty(capacity) for c in self.used}
        self.errors: dict[int, MeasuredLogError] = {}
        self.lines = np.empty(capacity, dtype=np.int64)

    def add(self, body: list[tuple[int, str]]) -> None:
        self.n_rows += len(body)
        self.last_line = body[-1][0]
        if self.malformed is not None:
            return
        try:
            cells_by_index = _columns(body, self.header)
        except MeasuredLogError as exc:
            self.malformed = exc  # nothing but this error is reported now
            self.values.clear()
            return
        start, end = self.filled, self.filled + len(body)
        if end > self.lines.size:  # not for a file read whole; kept for safety
            self._grow(end)
        line_nos = self.lines[start:end]
        line_nos[:] = np.fromiter((n for n, _ in body), dtype=np.int64, count=len(body))
        for col in self.used:
            if col.index in self.errors:
                continue
            cells = cells_by_index[col.index]
            try:
                if col.quantity == "mode":
                    values = _modes(cells, line_nos, col)
                else:
                    values = _numbers(cells, line_nos, self.header, col)
            except MeasuredLogError as exc:
                self.errors[col.index] = exc
                del self.values[col.index]
                continue
            self.values[col.index][start:end] = values
        self.filled = end

    def _grow(self, end: int) -> None:
        size = max(end, 2 * self.lines.size)
        self.lines = np.resize(self.lines, size)
        for index, values in self.values.items():
            self.values[index] = np.resize(values, size)

    def line_nos(self) -> NDArray[np.int64]:
        return self.lines[: self.filled]

    def column(self, col: _Column) -> FloatArray:
        """The column's values (released from here), or its first bad cell's error."""
        error = self.errors.get(col.index)
        if error is not None:
            raise error
        return self.values.pop(col.index)[: self.filled]


def _modes(cells: Sequence[str], lines: NDArray[np.int64], col: _Column) -> FloatArray:
    """The working mode cells as :class:`~progvalve.modes.Mode` values (float64)."""
    codes = np.empty(len(cells), dtype=np.float64)
    for k, (cell, line_no) in enumerate(zip(cells, lines.tolist(), strict=True)):
        label = cell.strip().strip('"').upper()
        try:
            codes[k] = Mode[label].value
        except KeyError:
            known = ", ".join(m.name for m in Mode)
            what = "empty cell" if not label else f"unknown mode {cell.strip()!r}"
            raise MeasuredLogError(
                f"{what}; a mode is one of {known}", line=line_no, column=col.name
            ) from None
    return codes


Q_CHUNK = 65_536
"""Cylinder lengths converted to angles at a time (the kinematics are evaluated per value)."""


def _parse(
    source: dialect.TextSource,
    boom: BoomParams,
    max_current_ma: float | None,
    renamed: Mapping[str, str],
) -> MeasuredLog:
    lines = dialect.Lines()
    body: _Body | None = None
    for first_line_no, batch in source.lines():
        dialect.sort_lines(lines, first_line_no, batch, MeasuredLogError)
        if lines.header is not None and body is None:
            header = _parse_header(
                lines.header, lines.header_line, lines.delimiter, max_current_ma, renamed
            )
            body = _Body(header, source.max_rows(len(header.fields)))
        if lines.body:
            assert body is not None
            body.add(lines.body)
            lines.body = []
    if body is None:
        empty = not lines.comments and lines.delimiter is None
        what = "the file is empty" if empty else "only comments and blank lines"
        raise MeasuredLogError(f"empty log: no header row ({what})")
    header = body.header
    if body.n_rows < MIN_ROWS:
        raise MeasuredLogError(
            f"only {body.n_rows} data rows; a log needs at least {MIN_ROWS}",
            line=body.last_line if body.n_rows else lines.header_line,
        )
    if body.malformed is not None:
        raise body.malformed
    return _validated(
        header.columns,
        body.column,
        _Lines(body.line_nos()),
        boom,
        max_current_ma,
        ignored=header.ignored,
        comments=lines.comments,
    )


class _Where:
    """Where the k-th sample of a series is, for a refusal: nowhere more precise than the
    column (a binary log's channel names the sample in the message)."""

    def line(self, k: int) -> int | None:
        return None

    def at(self, k: int) -> str:
        return f" at sample {k}"


class _Lines(_Where):
    """Samples of a CSV: each on its line of the file."""

    def __init__(self, line_nos: NDArray[np.int64]) -> None:
        self.line_nos = line_nos

    def line(self, k: int) -> int | None:
        return int(self.line_nos[k])

    def at(self, k: int) -> str:
        return ""


def _validated(
    columns: Mapping[str, _Column],
    numbers: Callable[[_Column], FloatArray],
    where: _Where,
    boom: BoomParams,
    max_current_ma: float | None,
    *,
    ignored: Sequence[str] = (),
    comments: Sequence[str] = (),
    warnings: Sequence[str] = (),
) -> MeasuredLog:
    """The log of the columns (by quantity group, each read by ``numbers`` when its turn
    comes and released after its checks), checked column by column: time, angle, pressures,
    commands, mode (docs/calibration.md, §Measured logs)."""
    series: dict[str, FloatArray] = {}
    sources: dict[str, str] = {}
    warnings = list(warnings)

    # time
    tcol = columns["t"]
    t_raw = numbers(tcol)
    t_s = t_raw * float(tcol.factor or 1.0)
    dt = np.diff(t_s)
    i = _first(~(dt > 0.0))
    if i is not None:
        before = where.line(i)
        after = f"on line {before}" if before is not None else f"at sample {i}"
        raise MeasuredLogError(
            f"time does not increase: {t_raw[i + 1]:g} {tcol.unit} after {t_raw[i]:g} "
            f"{after}; samples must be in strictly increasing time",
            line=where.line(i + 1),
            column=tcol.name,
        )
    series["t_s"], sources["t_s"] = t_s, tcol.name
    del t_raw  # each column's raw values only as long as its checks need them

    # angle, from the angle itself or the cylinder's length (docs/model/boom.md, §Kinematics)
    acol = columns["angle"]
    a_raw = numbers(acol)
    a_si = a_raw * float(acol.factor or 1.0)
    if acol.quantity == "x":
        x_lo, x_hi = boom.x_min_m - X_MARGIN_M, boom.x_min_m + boom.stroke_m + X_MARGIN_M
        i = _first((a_si < x_lo) | (a_si > x_hi))
        if i is not None:
            raise MeasuredLogError(
                f"cylinder length {a_raw[i]:g} {acol.unit}{where.at(i)} is outside the "
                f"machine's range {_fmt_range(x_lo, x_hi, acol)} (retracted length "
                f"{boom.x_min_m:g} m, stroke {boom.stroke_m:g} m, ± {X_MARGIN_M * 1e3:g} mm)",
                line=where.line(i),
                column=acol.name,
            )
        q_rad = np.empty_like(a_si)
        for k in range(0, a_si.size, Q_CHUNK):
            part = a_si[k : k + Q_CHUNK]
            q_rad[k : k + Q_CHUNK] = np.fromiter(
                (boom.q_from_piston_m(x - boom.x_min_m) for x in part.tolist()),
                dtype=np.float64,
                count=part.size,
            )
    else:
        q_lo, q_hi = boom.q_min_rad - ANGLE_MARGIN_RAD, boom.q_max_rad + ANGLE_MARGIN_RAD
        i = _first((a_si < q_lo) | (a_si > q_hi))
        if i is not None:
            raise MeasuredLogError(
                f"angle {a_raw[i]:g} {acol.unit}{where.at(i)} is outside the machine's range "
                f"{_fmt_range(q_lo, q_hi, acol)} (the joint range ± {ANGLE_MARGIN_RAD:g} rad)",
                line=where.line(i),
                column=acol.name,
            )
        q_rad = a_si
    series["q_rad"], sources["q_rad"] = q_rad, acol.name
    del a_raw, a_si

    # pressures
    for name, default in (
        ("p1", None),
        ("p2", None),
        ("ps", boom.p_supply_pa),
        ("pr", boom.p_tank_pa),
    ):
        key = f"{name}_pa"
        pcol = columns.get(name)
        if pcol is None:
            assert default is not None
            series[key], sources[key] = np.full(t_s.size, default), "default"
            warnings.append(
                f"no {name}_* column: {'supply' if name == 'ps' else 'tank'} pressure taken as "
                f"the boom's {default / PA_PER_BAR:g} bar"
            )
            continue
        raw = numbers(pcol)
        p_pa = raw * float(pcol.factor or 1.0)
        i = _first((p_pa < P_MIN_PA) | (p_pa > P_MAX_PA))
        if i is not None:
            raise MeasuredLogError(
                f"pressure {raw[i]:g} {pcol.unit}{where.at(i)} is outside the machine's range "
                f"{_fmt_range(P_MIN_PA, P_MAX_PA, pcol)} (vacuum to the line relief + 20 %)",
                line=where.line(i),
                column=pcol.name,
            )
        series[key], sources[key] = p_pa, pcol.name
        del raw, p_pa

    # commands
    for v in range(1, N_VALVES + 1):
        ucol = columns[f"u{v}"]
        raw = numbers(ucol)
        top = 100.0 if ucol.unit == "pct" else float(max_current_ma or 0.0)
        i = _first((raw < 0.0) | (raw > top))
        if i is not None:
            unit = "%" if ucol.unit == "pct" else "mA"
            raise MeasuredLogError(
                f"command {raw[i]:g} {unit}{where.at(i)} is outside [0, {top:g}]",
                line=where.line(i),
                column=ucol.name,
            )
        u_pct = raw if ucol.unit == "pct" else raw / top * 100.0
        series[f"u{v}_pct"], sources[f"u{v}_pct"] = u_pct + 0.0, ucol.name
        del raw, u_pct

    # working mode
    mcol = columns.get("mode")
    if mcol is not None:
        series["mode"], sources["mode"] = numbers(mcol), mcol.name
    else:
        warnings.append("no mode column: the working mode is to be inferred from the commands")

    dt_med = float(np.median(dt))
    uniform = bool(np.all(np.abs(dt - dt_med) <= UNIFORM_TOLERANCE * dt_med))
    if not uniform:
        warnings.append(
            f"non-uniform sampling: intervals from {dt.min() * 1e3:.6g} to "
            f"{dt.max() * 1e3:.6g} ms (median {dt_med * 1e3:.6g} ms)"
        )
    if ignored:
        warnings.append(f"ignored column(s): {', '.join(repr(c) for c in ignored)}")
    used = sorted(columns.values(), key=lambda c: c.index)
    return MeasuredLog(
        series=series,
        duration_s=float(t_s[-1] - t_s[0]),
        sample_rate_hz=1.0 / dt_med,
        uniform=uniform,
        dt_min_s=float(dt.min()),
        dt_max_s=float(dt.max()),
        columns=tuple(c.name for c in used),
        sources=sources,
        warnings=tuple(warnings),
        comments=tuple(comments),
        ignored_columns=tuple(ignored),
        max_current_ma=max_current_ma if any(c.unit == "ma" for c in columns.values()) else None,
    )


# ------------------------------------------------------------------------------- writing

_MEASURED = {"q": "q_meas_rad", "p1": "p1_meas_pa", "p2": "p2_meas_pa", "ps": "ps_pa"}
"""The series of a run that a rig's sensors would have recorded."""
_UNIT_CHOICES: dict[str, tuple[str, ...]] = {
    "time": ("s", "ms"),
    "angle": ("rad", "deg", "m", "mm"),
    "pressure": ("pa", "bar", "psi", "mpa"),
    "command": ("pct", "ma"),
}
_DEFAULT_UNITS = {"time": "s", "angle": "rad", "pressure": "bar", "command": "pct"}


def write_measured_log(
    result: Any,
    path_or_buffer: str | os.PathLike[str] | IO[str],
    *,
    units: Mapping[str, str] | None = None,
    every: int = 1,
    rate_hz: float | None = None,
    mode: bool = False,
    supply: bool = True,
    max_current_ma: float | None = None,
    delimiter: str = ",",
    boom: BoomParams | None = None,
    comments: Sequence[str] = (),
) -> None:
    """Write the measured series of a run (a :class:`progvalve.sim.SimResult`) as a log CSV.

    The columns are what a rig records: the angle sensor's ``q_meas_rad`` (as an angle or,
    for ``angle`` ``m``/``mm``, as the cylinder length of the boom's kinematics), the pressure
    sensors' ``p1_meas_pa``, ``p2_meas_pa``, the supply pressure ``ps_pa`` (``supply``), the
    five commands and optionally the ``mode``. Each value is written with the decimals of its
    unit (:func:`resolution` gives the step).

    Parameters
    ----------
    units:
        ``{"time": "s"|"ms", "angle": "rad"|"deg"|"m"|"mm", "pressure": "pa"|"bar"|"psi"|"mpa",
        "command": "pct"|"ma"}``; missing keys: s, rad, bar, pct.
    every, rate_hz:
        Keep every ``every``-th sample, or thin to ``rate_hz`` (the run's rate divided by a
        whole number).
    max_current_ma:
        The coil's full-scale current, for commands in mA.
    delimiter:
        ``,``, ``;`` (then with decimal commas) or a tab.
    """
    chosen = {**_DEFAULT_UNITS, **dict(units or {})}
    for key, unit in chosen.items():
        if key not in _UNIT_CHOICES:
            raise ConfigError(
                f"units.{key}", f"unknown quantity; known: {', '.join(_UNIT_CHOICES)}"
            )
        if unit not in _UNIT_CHOICES[key]:
            raise ConfigError(
                f"units.{key}", f"unknown unit {unit!r}; known: {', '.join(_UNIT_CHOICES[key])}"
            )
    if delimiter not in dialect.DELIMITERS:
        raise ConfigError("delimiter", f"must be ',', ';' or a tab, got {delimiter!r}")
    if chosen["command"] == "ma" and not (
        max_current_ma is not None and math.isfinite(max_current_ma) and max_current_ma > 0.0
    ):
        raise ConfigError("max_current_ma", f"commands in mA need it > 0, got {max_current_ma!r}")
    s = result.series
    for name in ("t_s", *_MEASURED.values(), *(f"u{i}_pct" for i in range(1, N_VALVES + 1))):
        if name not in s and not (name == "ps_pa" and not supply):
            raise ConfigError("result", f"the run has no {name!r} series (a rig-profile run has)")
    t = np.asarray(s["t_s"], dtype=np.float64)
    if rate_hz is not None:
        dt = float(np.median(np.diff(t)))
        ratio = 1.0 / (dt * rate_hz) if math.isfinite(rate_hz) and rate_hz > 0 else math.nan
        if not (math.isfinite(ratio) and ratio >= 1.0 - 1e-9 and abs(ratio - round(ratio)) < 1e-6):
            raise ConfigError(
                "rate_hz",
                f"must divide the run's {1.0 / dt:g} Hz by a whole number, got {rate_hz!r}",
            )
        every = round(ratio)
    if every < 1:
        raise ConfigError("every", f"must be >= 1, got {every!r}")
    boom = boom or BoomParams()
    keep = slice(None, None, every)

    columns: list[tuple[str, FloatArray, int]] = []  # header, values in the unit, decimals
    tu, au, pu, cu = chosen["time"], chosen["angle"], chosen["pressure"], chosen["command"]
    columns.append((f"t_{tu}", t[keep] / (1.0e-3 if tu == "ms" else 1.0), _DECIMALS[tu]))
    q = np.asarray(s[_MEASURED["q"]], dtype=np.float64)[keep]
    if au in ("m", "mm"):
        x = np.fromiter((boom.pin_length_m(v) for v in q.tolist()), np.float64, q.size)
        columns.append((f"x_{au}", x / (1.0e-3 if au == "mm" else 1.0), _DECIMALS[au]))
    else:
        columns.append((f"q_{au}", np.degrees(q) if au == "deg" else q, _DECIMALS[au]))
    names = ("p1", "p2", "ps") if supply else ("p1", "p2")
    for name in names:
        p = np.asarray(s[_MEASURED[name]], dtype=np.float64)[keep]
        columns.append((f"{name}_{pu}", p / _PRESSURE_UNITS[pu], _DECIMALS[pu]))
    for i in range(1, N_VALVES + 1):
        u = np.asarray(s[f"u{i}_pct"], dtype=np.float64)[keep]
        if cu == "ma":
            assert max_current_ma is not None
            u = u / 100.0 * max_current_ma
        columns.append((f"u{i}_{cu}", u, _DECIMALS[cu]))
    text_columns = [np.char.mod(f"%.{d}f", v) for _, v, d in columns]
    if delimiter == ";":
        text_columns = [np.char.replace(c, ".", ",") for c in text_columns]
    header = [c[0] for c in columns]
    if mode:
        codes = np.asarray(s["mode"], dtype=np.float64)[keep]
        text_columns.append(np.array([Mode(int(c)).name for c in codes.tolist()]))
        header.append("mode")
    out = io.StringIO()
    for line in comments:
        out.write(f"# {line}\n")
    out.write(delimiter.join(header) + "\n")
    for row in zip(*(c.tolist() for c in text_columns), strict=True):
        out.write(delimiter.join(row) + "\n")
    if isinstance(path_or_buffer, str | os.PathLike):
        with open(path_or_buffer, "w", encoding="utf-8", newline="") as f:
            f.write(out.getvalue())
    else:
        path_or_buffer.write(out.getvalue())
