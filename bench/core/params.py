"""Typed plug-in parameters: frozen dataclasses, overridden from ``key=value`` text."""

from __future__ import annotations

import dataclasses
import json
import typing
from typing import Any, Mapping

from bench.core.errors import ParameterError

BUDGET = "time_budget_s"
"""The parameter of a wall-clock budget, s, that every iterative method declares (a study's shared key)."""


def _coerce(value: Any, kind: Any, name: str) -> Any:
    """Convert ``value`` (often CLI text) to the annotated type ``kind``."""
    origin = typing.get_origin(kind)
    args = typing.get_args(kind)
    if origin is typing.Union or str(origin) == "<class 'types.UnionType'>":
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null")):
            if type(None) in args:
                return None
        errors = []
        for arg in (a for a in args if a is not type(None)):
            try:
                return _coerce(value, arg, name)
            except ParameterError as exc:
                errors.append(str(exc))
        raise ParameterError(errors[0] if errors else f"parameter {name!r}: cannot read {value!r}")
    if origin is tuple:
        items = value
        if isinstance(value, str):
            text = value.strip().strip("()[]")
            items = [p for p in text.replace(";", ",").split(",") if p.strip()]
        inner = args[0] if args else str
        return tuple(_coerce(v, inner, name) for v in items)
    if kind is bool:
        if isinstance(value, bool):
            return value
        text = str(value).strip().lower()
        if text in ("true", "1", "yes", "on"):
            return True
        if text in ("false", "0", "no", "off"):
            return False
        raise ParameterError(f"parameter {name!r} must be true or false, not {value!r}")
    if kind in (int, float):
        if isinstance(value, bool):
            raise ParameterError(f"parameter {name!r} must be a number, not {value!r}")
        try:
            if kind is int:
                number = float(value)
                if not number.is_integer():
                    raise ValueError
                return int(number)
            return float(value)
        except (TypeError, ValueError):
            raise ParameterError(f"parameter {name!r} must be {kind.__name__}, not {value!r}") from None
    if kind is str:
        return str(value)
    return value


def field_types(params_cls: type) -> dict[str, Any]:
    """Resolved type annotation of every field of a parameter dataclass."""
    hints = typing.get_type_hints(params_cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(params_cls)}


def make_params(params_cls: type, overrides: Mapping[str, Any] | None = None, *, owner: str = "") -> Any:
    """An instance of ``params_cls`` with ``overrides`` converted to the field types.

    Raises :class:`ParameterError` naming the unknown key and the known ones.
    """
    types = field_types(params_cls)
    values = {}
    for key, value in (overrides or {}).items():
        if key not in types:
            where = f" of {owner}" if owner else ""
            raise ParameterError(
                f"unknown parameter {key!r}{where}; known: {', '.join(sorted(types))}"
            )
        values[key] = _coerce(value, types[key], f"{owner}.{key}" if owner else key)
    return params_cls(**values)


def params_dict(params: Any) -> dict[str, Any]:
    """JSON-ready dict of a parameter dataclass (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(params)))


def parse_assignments(items: list[str] | None) -> dict[str, str]:
    """``["a=1", "b.c=x"]`` → ``{"a": "1", "b.c": "x"}``; a missing ``=`` is an error."""
    out: dict[str, str] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ParameterError(f"--set takes key=value, not {item!r}")
        out[key.strip()] = value.strip()
    return out
