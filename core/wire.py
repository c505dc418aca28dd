"""Generic dict (JSON) conversion for the frozen message dataclasses.

Every wire message carries a ``schema`` string ``gazetable.<kind>/<version>`` so a reader can
refuse what it does not understand instead of misreading it.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from typing import Any, ClassVar, Self

import numpy as np


class WireError(ValueError):
    """A message that cannot be decoded; the text names the message type and the field."""


def _encode(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return [_encode(v) for v in value.tolist()]
    if isinstance(value, (np.floating, float)):
        f = float(value)
        return f if math.isfinite(f) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, (tuple, list)):
        return [_encode(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _encode(v) for k, v in value.items()}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return value.to_dict() if hasattr(value, "to_dict") else dataclasses.asdict(value)
    return value


def _decode(tp: Any, value: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        last: Exception | None = None
        for a in args:
            if a is type(None):
                continue
            try:
                return _decode(a, value, where)
            except WireError as exc:
                last = exc
        raise last or WireError(f"{where}: bad value {value!r}")
    if origin is typing.Literal:
        if value not in args:
            raise WireError(f"{where}: {value!r} is not one of {list(args)}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise WireError(f"{where}: expected a list, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_decode(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise WireError(f"{where}: expected {len(args)} items, got {len(value)}")
        return tuple(_decode(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if origin is dict:
        if not isinstance(value, dict):
            raise WireError(f"{where}: expected an object, got {type(value).__name__}")
        return {str(k): _decode(args[1], v, f"{where}.{k}") for k, v in value.items()}
    if tp is float:
        if value is None:  # non-finite numbers travel as null
            return math.nan
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise WireError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise WireError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise WireError(f"{where}: expected a string, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise WireError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is Any:
        return value
    raise WireError(f"{where}: unsupported field type {tp!r}")


class WireMessage:
    """Mixin for frozen slotted dataclasses that travel over Zenoh or REST."""

    SCHEMA: ClassVar[str] = ""

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"schema": self.SCHEMA}
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            out[f.name] = _encode(getattr(self, f.name))
        return out

    @classmethod
    def from_dict(cls, data: Any) -> Self:
        name = cls.__name__
        if not isinstance(data, dict):
            raise WireError(f"{name}: expected a JSON object, got {type(data).__name__}")
        schema = data.get("schema")
        if schema != cls.SCHEMA:
            raise WireError(f"{name}.schema: expected {cls.SCHEMA!r}, got {schema!r}")
        hints = typing.get_type_hints(cls)
        kwargs: dict[str, Any] = {}
        for f in dataclasses.fields(cls):  # type: ignore[arg-type]
            if f.name in data:
                kwargs[f.name] = _decode(hints[f.name], data[f.name], f"{name}.{f.name}")
            elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise WireError(f"{name}.{f.name}: missing")
        unknown = set(data) - {f.name for f in dataclasses.fields(cls)} - {"schema"}  # type: ignore[arg-type]
        if unknown:
            raise WireError(f"{name}: unknown fields {sorted(unknown)}")
        return cls(**kwargs)

    @classmethod
    def json_schema(cls) -> dict[str, Any]:
        """A JSON Schema (draft 2020-12) of this message, generated from the field types."""
        hints = typing.get_type_hints(cls)
        props: dict[str, Any] = {"schema": {"const": cls.SCHEMA}}
        required = ["schema"]
        for f in dataclasses.fields(cls):  # type: ignore[arg-type]
            props[f.name] = _type_schema(hints[f.name])
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                required.append(f.name)
        return {
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "$id": cls.SCHEMA,
            "title": cls.__name__,
            "description": (cls.__doc__ or "").strip().split("\n")[0],
            "type": "object",
            "properties": props,
            "required": required,
            "additionalProperties": False,
        }


def _type_schema(tp: Any) -> dict[str, Any]:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        return {"anyOf": [_type_schema(a) for a in args]}
    if origin is typing.Literal:
        return {"enum": list(args)}
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return {"type": "array", "items": _type_schema(args[0])}
        return {"type": "array", "prefixItems": [_type_schema(a) for a in args],
                "minItems": len(args), "maxItems": len(args)}
    if origin is dict:
        return {"type": "object", "additionalProperties": _type_schema(args[1])}
    simple = {float: {"type": ["number", "null"]}, int: {"type": "integer"}, str: {"type": "string"},
              bool: {"type": "boolean"}, type(None): {"type": "null"}}
    if tp in simple:
        return simple[tp]
    return {}
