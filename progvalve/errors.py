"""Error hierarchy of the domain library.

Every error raised for bad input names what was wrong: the field of a run config, or the line
and column of an uploaded CSV (a flow map or a measured log). The service maps these to 4xx
responses in one place.
"""

from __future__ import annotations


class ProgvalveError(ValueError):
    """Base class of all input errors raised by progvalve."""


class ConfigError(ProgvalveError):
    """A run-config field is missing, of the wrong type or out of range.

    Parameters
    ----------
    field:
        Dotted path of the offending field, e.g. ``"valves[2].gain_error"``.
    message:
        What is wrong with it, including the value received.
    """

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}")


class CsvFileError(ProgvalveError):
    """An uploaded CSV file (a flow map, a measured log) is malformed or physically
    inconsistent.

    Parameters
    ----------
    message:
        What is wrong.
    line:
        1-based line number in the uploaded file, when the problem has one.
    column:
        Column name as written in the header, when the problem has one.
    """

    def __init__(self, message: str, *, line: int | None = None, column: str | None = None) -> None:
        self.line = line
        self.column = column
        self.message = message
        where = []
        if line is not None:
            where.append(f"line {line}")
        if column is not None:
            where.append(f"column '{column}'")
        prefix = ", ".join(where)
        super().__init__(f"{prefix}: {message}" if prefix else message)


class FlowMapError(CsvFileError):
    """A flow-map CSV is malformed or physically inconsistent (line and column as in
    :class:`CsvFileError`)."""


class MeasuredLogError(CsvFileError):
    """A measured log from a rig is malformed or outside the machine's range (line and
    column as in :class:`CsvFileError`)."""


class ChartError(ProgvalveError):
    """A catalogue chart cannot be read as specified (docs/chart-digitising.md).

    Parameters
    ----------
    message:
        What is wrong, naming the value received.
    field:
        Dotted path of the offending part of the request, e.g. ``spec.curves[2].pick.color``,
        ``spec.x.ref`` or ``file``.
    curve:
        0-based index of the curve in ``spec.curves``, when the problem is one curve's.
    region:
        ``(x0, y0, x1, y1)`` on the page (page units, from the top-left corner, y downwards)
        where the problem lies, e.g. the columns where a curve is not a function of x.
    """

    def __init__(
        self,
        message: str,
        *,
        field: str | None = None,
        curve: int | None = None,
        region: tuple[float, float, float, float] | None = None,
    ) -> None:
        self.message = message
        self.field = field
        self.curve = curve
        self.region = region
        super().__init__(f"{field}: {message}" if field else message)

    def __reduce__(self) -> tuple[object, ...]:
        """Pickled with its keyword arguments (it crosses a process boundary)."""
        return (_chart_error, (self.message, self.field, self.curve, self.region))


def _chart_error(
    message: str,
    field: str | None,
    curve: int | None,
    region: tuple[float, float, float, float] | None,
) -> ChartError:
    return ChartError(message, field=field, curve=curve, region=region)


class SimulationError(RuntimeError):
    """A simulation diverged or hit an internal invariant (not an input error)."""


class EngineUnavailableError(ImportError):
    """A simulation engine was requested whose optional dependency is not installed."""
