"""A config field's value as its type, and the flag that names it in a message.

Values read from a file (``--config``, a resumed run's saved config) arrive as YAML gives them;
:func:`coerce` reads each as its field's type hint and :func:`checked_values` names the field,
its flag and the file in one :class:`UsageError` line when one does not fit.
"""

from __future__ import annotations

import json
import math
import re
import types
import typing
from typing import Any, Literal, Union

from ..._utils.errors import UsageError

__all__ = ["flag", "show", "yaml_value", "field_types", "coerce", "checked_values", "check"]


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def show(value) -> str:
    return repr(value) if isinstance(value, (str, list, dict)) or value is None else str(value)


def yaml_value(value) -> str:
    return json.dumps(value) if isinstance(value, (bool, list, dict)) or value is None else show(value)


def field_types(config_cls) -> dict[str, Any]:
    """Field name -> resolved type hint (the dataclasses use ``from __future__ import annotations``)."""
    return typing.get_type_hints(config_cls)


def coerce(value, hint):
    """``value`` as the type ``hint`` (str, int, float, bool, Optional[...], Literal[...]) requires;
    raises ``ValueError`` with the rule. Numbers written as strings are read (YAML 1.1 reads ``1e-4``
    as a string), bools are only bools, ``null`` only for optional fields."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1:
            return coerce(value, inner[0])
        return value
    if value is None:
        raise ValueError("must be set (null is allowed only for optional fields)")
    if origin is Literal:
        if value not in args:
            raise ValueError(f"choose one of {', '.join(map(str, args))}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ValueError("must be true or false")
        return value
    if hint is int:
        if isinstance(value, str) and re.fullmatch(r"\s*[+-]?\d[\d_]*\s*", value):
            return int(value)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError("must be an integer")
        return value
    if hint is float:
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                raise ValueError("must be a number") from None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError("must be a number")
        return float(value)
    if hint is str:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return str(value)
        if not isinstance(value, str):
            raise ValueError("must be a string")
        return value
    return value


def checked_values(values: dict[str, Any], config_cls, where: str) -> dict[str, Any]:
    """``values`` (read from a file) as their fields' types, or one :class:`UsageError` naming the
    field, its flag and ``where`` they came from."""
    hints = field_types(config_cls)
    out = {}
    for k, v in values.items():
        try:
            out[k] = coerce(v, hints[k]) if k in hints else v
            if isinstance(out[k], float) and not math.isfinite(out[k]):
                raise ValueError("must be a finite number")
        except ValueError as err:
            raise UsageError(f"{where}: {k}: {yaml_value(v)}: {err} (the {flag(k)} flag).") from None
    return out


def check(ok: bool, name: str, value, rule: str) -> None:
    if not ok:
        raise UsageError(f"{flag(name)} {value}: {rule}.")
