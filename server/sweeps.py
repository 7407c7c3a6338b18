"""Batch sweeps: dotted/indexed paths into a run config and their cartesian product.

A path names one field of the run config of docs/service/api.md, §HTTP API: ``payload_kg``,
``gains.k1``,
``valves[2].gain_error``, ``adaptation.gamma[0]``. A sweep maps paths to lists of values; the
batch is every combination (:func:`itertools.product` in the order the paths were given, the
last path varying fastest), each validated as a run config before anything is stored.
"""

from __future__ import annotations

import copy
import itertools
import re
from collections.abc import Sequence
from typing import Any

from progvalve import ConfigError, RunConfig
from progvalve_server.exceptions import InvalidInputError

PathToken = str | int
_PATH = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(?:\.[A-Za-z_][A-Za-z0-9_]*|\[\d+\])*")
_TOKEN = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)|\[(\d+)\]")


def parse_path(path: str) -> list[PathToken]:
    """``"valves[2].gain_error"`` → ``["valves", 2, "gain_error"]``; ValueError if malformed."""
    if not isinstance(path, str) or _PATH.fullmatch(path) is None:
        raise ValueError(
            f"malformed path {path!r}; use names, dots and [index], e.g. valves[2].gain_error"
        )
    return [name if name else int(index) for name, index in _TOKEN.findall(path)]


def field_loc(field: str) -> list[PathToken]:
    """Location tokens of a config field path as named by :class:`ConfigError`."""
    try:
        return parse_path(field)
    except ValueError:
        return [field]


def set_path(doc: dict[str, Any], tokens: Sequence[PathToken], value: Any) -> None:
    """Set the existing field at ``tokens`` in a full config dict; KeyError if there is none."""
    node: Any = doc
    for depth, tok in enumerate(tokens):
        last = depth == len(tokens) - 1
        where = _render(tokens[: depth + 1])
        if isinstance(tok, str):
            if not isinstance(node, dict) or tok not in node:
                raise KeyError(f"{where} is not a run-config field")
            if last:
                node[tok] = value
            else:
                node = node[tok]
        else:
            if not isinstance(node, list) or not 0 <= tok < len(node):
                size = len(node) if isinstance(node, list) else 0
                raise KeyError(f"{where}: index out of range (the list has {size} entries)")
            if last:
                node[tok] = value
            else:
                node = node[tok]


def _render(tokens: Sequence[PathToken]) -> str:
    out = ""
    for tok in tokens:
        out += f"[{tok}]" if isinstance(tok, int) else (f".{tok}" if out else tok)
    return out


def expand(
    base: dict[str, Any], sweep: Sequence[tuple[str, Sequence[Any]]], *, max_runs: int
) -> list[tuple[dict[str, Any], RunConfig]]:
    """Every combination of the sweep applied to ``base``: ``(swept values, config)`` pairs.

    Raises :class:`InvalidInputError` naming ``base.<field>`` or ``sweep.<path>`` for the first
    problem (malformed or unknown path, empty value list, too many runs, invalid value).
    """
    try:
        base_cfg = RunConfig.from_dict(base)
    except ConfigError as exc:
        raise InvalidInputError(
            ("body", "base", *field_loc(exc.field)),
            exc.message,
            field=exc.field,
            kind="config_error",
        ) from None
    full = base_cfg.to_dict()
    parsed: list[tuple[str, list[PathToken], list[Any]]] = []
    n_runs = 1
    for path, values in sweep:
        loc = ("body", "sweep", path)
        try:
            tokens = parse_path(path)
            set_path(copy.deepcopy(full), tokens, None)
        except (ValueError, KeyError) as exc:
            raise InvalidInputError(loc, str(exc.args[0]), field=path) from None
        if not isinstance(values, list | tuple) or not values:
            raise InvalidInputError(loc, "must be a non-empty list of values", field=path)
        parsed.append((path, tokens, list(values)))
        n_runs *= len(values)
    if n_runs > max_runs:
        raise InvalidInputError(
            ("body", "sweep"), f"expands to {n_runs} runs, more than the limit of {max_runs}"
        )
    out = []
    for combo in itertools.product(*(values for _, _, values in parsed)):
        doc = copy.deepcopy(full)
        swept = {}
        for (path, tokens, _), value in zip(parsed, combo, strict=True):
            set_path(doc, tokens, value)
            swept[path] = value
        try:
            cfg = RunConfig.from_dict(doc)
        except ConfigError as exc:
            culprit = _swept_path(exc.field, [p for p, _, _ in parsed])
            where = f" (at {', '.join(f'{p} = {v!r}' for p, v in swept.items())})"
            if culprit is None:
                raise InvalidInputError(
                    ("body", "base", *field_loc(exc.field)),
                    exc.message + where,
                    field=exc.field,
                    kind="config_error",
                ) from None
            raise InvalidInputError(
                ("body", "sweep", culprit),
                exc.message + where,
                field=exc.field,
                kind="config_error",
            ) from None
        out.append((swept, cfg))
    return out


def _swept_path(field: str, paths: Sequence[str]) -> str | None:
    """The swept path responsible for an error at ``field`` (exact, prefix or parent)."""
    for p in paths:
        if (
            field == p
            or field.startswith((p + ".", p + "["))
            or p.startswith((field + ".", field + "["))
        ):
            return p
    return None
