"""Parameter records for the kernels, generated from the frozen dataclasses.

Compiled code takes no Python objects, so each frozen dataclass of the model
(:class:`~progvalve.boom.BoomParams`, :class:`~progvalve.config.RunConfig` and its parts) is
turned into a named tuple with the same field names, which numba passes by value and reads by
attribute (``b.a1_m2``), exactly as the Python code does:

* a float or int field stays a number;
* a ``Literal`` field becomes its position among the allowed values (:func:`codes` names
  them, e.g. ``CONTROLLER.pid``);
* a nested dataclass becomes a nested record;
* a tuple of dataclasses (the five valves) becomes a tuple of records
  (:func:`to_array_record` gives the same as one record of float64 arrays, one per field);
* a string or ``None``-able field (labels such as ``flowmap_id``, settings whose default
  depends on the profile) is left out, and so is a nested dataclass of such fields only;
* a class's ``RECORD_DERIVED`` (a dict of name → function of the instance) adds fields after
  its own: numbers derived from the fields once, such as the cosine of a fixed angle, which
  the kernels would otherwise compute at every call.

:func:`index` names the columns of a state vector or log the same way: ``index(("q_rad",
"qdot_rad_s"))`` gives a tuple with ``.q_rad == 0``, ``.qdot_rad_s == 1``; numba freezes such
a global into the machine code. Nothing here is maintained by hand.

Records hold numbers only (no arrays), so compiled code copies them freely; tables such as the
flow maps travel as arrays of their own, passed directly to the kernels that read them.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import sys
import types
import typing
from typing import Any, Literal, get_args, get_origin, get_type_hints

import numpy as np

__all__ = ["array_record_type", "codes", "index", "record_type", "to_array_record", "to_record"]

_THIS = sys.modules[__name__]


def _register(name: str, fields: tuple[str, ...]) -> type:
    cls = collections.namedtuple(name, fields, module=__name__)  # type: ignore[misc]
    setattr(_THIS, name, cls)  # importable by name, so numba can cache its signature
    return cls


def index(names: tuple[str, ...], type_name: str | None = None) -> Any:
    """Named column positions: a tuple whose field ``n`` is the position of ``n`` in names."""
    name = type_name or "Index_" + "_".join(n[:3] for n in names[:4]) + f"_{len(names)}"
    cls = getattr(_THIS, name, None) or _register(name, names)
    return cls(*range(len(names)))


def codes(literal: Any) -> Any:
    """The values of a ``Literal[...]`` type as named integer codes (their positions)."""
    values = tuple(str(v) for v in get_args(literal))
    return index(values, "Codes_" + "_".join(values))


def _skipped(tp: Any) -> bool:
    if tp is str:
        return True
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        # a nested record with no numbers is left out too
        hints = _hints(tp)
        return all(_skipped(hints[f.name]) for f in dataclasses.fields(tp))
    return get_origin(tp) in (types.UnionType, typing.Union)


@functools.cache
def record_type(cls: Any) -> Any:
    """The named-tuple type of a frozen dataclass (fields as described in the module doc)."""
    hints = _hints(cls)
    names = tuple(f.name for f in dataclasses.fields(cls) if not _skipped(hints[f.name]))
    return _register(f"{cls.__name__}Record", names + tuple(getattr(cls, "RECORD_DERIVED", {})))


@functools.cache
def array_record_type(cls: Any) -> Any:
    """The record-of-arrays type of a frozen dataclass (:func:`to_array_record`)."""
    names = tuple(f.name for f in dataclasses.fields(cls))
    return _register(f"{cls.__name__}Arrays", names)


def to_array_record(cls: type, items: Any) -> Any:
    """A tuple of ``cls`` instances as one record of float64 arrays, one per field."""
    arr_cls = array_record_type(cls)
    return arr_cls(
        *(
            np.array([float(getattr(v, f.name)) for v in items], dtype=np.float64)
            for f in dataclasses.fields(cls)
        )
    )


def _value(tp: Any, value: Any) -> Any:
    origin = get_origin(tp)
    if origin is Literal:
        return get_args(tp).index(value)
    if dataclasses.is_dataclass(tp):
        return to_record(value)
    if origin is tuple:
        args = get_args(tp)
        inner = args[0]
        if dataclasses.is_dataclass(inner):
            return tuple(to_record(v) for v in value)
        return tuple(_value(inner, v) for v in value)
    if tp is bool:
        return int(value)
    if tp is int:
        return int(value)
    return float(value)


def to_record(obj: Any) -> Any:
    """The record of a frozen dataclass instance (see the module doc)."""
    cls: Any = type(obj)
    rtype = record_type(cls)
    hints = _hints(cls)
    derived = getattr(cls, "RECORD_DERIVED", {})
    return rtype(
        *(
            float(derived[n](obj)) if n in derived else _value(hints[n], getattr(obj, n))
            for n in rtype._fields
        )
    )


@functools.cache
def _hints(cls: Any) -> dict[str, Any]:
    return get_type_hints(cls)
