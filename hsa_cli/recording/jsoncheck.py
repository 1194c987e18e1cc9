"""A checker for the JSON-schema subset the shipped schemas use, with no dependency.

The writer checks each hsa.SweepState against its schema before it goes into a recording.
The ``jsonschema`` package would do that too, but it is a test-only dependency (a plain
``pip install .`` does not have it) and it costs ~2 ms a message; this costs ~30 µs. Only
the keywords below are understood. A schema with any other keyword is refused when it is
compiled, so the checker never lets through something the schema forbids.
``tests/recording/test_jsoncheck.py`` checks it against ``jsonschema`` on every shipped
schema.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

# Keywords that only describe (they constrain nothing).
_ANNOTATIONS = {"$schema", "$comment", "title", "description"}
_KNOWN = _ANNOTATIONS | {
    "type",
    "properties",
    "required",
    "additionalProperties",
    "items",
    "minItems",
    "maxItems",
    "enum",
    "minimum",
    "maximum",
}


def _is_type(value: Any, name: str) -> bool:
    if name == "null":
        return value is None
    if name == "boolean":
        return isinstance(value, bool)
    if name == "string":
        return isinstance(value, str)
    if name == "object":
        return isinstance(value, dict)
    if name == "array":
        return isinstance(value, list | tuple)
    if isinstance(value, bool):  # JSON true/false are not numbers
        return False
    if name == "integer":
        return isinstance(value, int) or (isinstance(value, float) and value.is_integer())
    if name == "number":
        return isinstance(value, int | float)
    raise ValueError(f"unknown JSON type {name!r}")


Check = Callable[[Any, str], "str | None"]


def compile_schema(schema: dict[str, Any]) -> Check:
    """A function ``check(value, path) -> None | "path: what is wrong"`` for ``schema``.
    Raises ValueError for a keyword this module does not understand."""
    unknown = set(schema) - _KNOWN
    if unknown:
        raise ValueError(f"unsupported JSON-schema keyword(s): {', '.join(sorted(unknown))}")
    types = schema.get("type")
    type_list = [types] if isinstance(types, str) else list(types or [])
    for t in type_list:
        _is_type(None, t)  # raises for a name that is not a JSON type
    enum = schema.get("enum")
    lo, hi = schema.get("minimum"), schema.get("maximum")
    min_items, max_items = schema.get("minItems"), schema.get("maxItems")
    props = {k: compile_schema(v) for k, v in (schema.get("properties") or {}).items()}
    required = list(schema.get("required") or [])
    extra = schema.get("additionalProperties", True)
    if not isinstance(extra, bool):
        raise ValueError("additionalProperties: only true/false are supported")
    items = compile_schema(schema["items"]) if "items" in schema else None

    def check(value: Any, path: str) -> str | None:
        if type_list and not any(_is_type(value, t) for t in type_list):
            return f"{path}: {value!r} is not of type {' or '.join(type_list)}"
        if enum is not None and value not in enum:
            return f"{path}: {value!r} is not one of {enum}"
        if (lo is not None or hi is not None) and _is_type(value, "number"):
            if isinstance(value, float) and not math.isfinite(value):
                return f"{path}: {value!r} is not a finite number"
            if lo is not None and value < lo:
                return f"{path}: {value!r} is less than the minimum of {lo}"
            if hi is not None and value > hi:
                return f"{path}: {value!r} is greater than the maximum of {hi}"
        if isinstance(value, dict):
            for key in required:
                if key not in value:
                    return f"{path}: {key!r} is a required property"
            for key, sub in value.items():
                rule = props.get(key)
                if rule is not None:
                    err = rule(sub, f"{path}/{key}")
                    if err:
                        return err
                elif not extra:
                    return f"{path}: additional property {key!r} is not allowed"
        if isinstance(value, list | tuple):
            if min_items is not None and len(value) < min_items:
                return f"{path}: {len(value)} items, expected at least {min_items}"
            if max_items is not None and len(value) > max_items:
                return f"{path}: {len(value)} items, expected at most {max_items}"
            if items is not None:
                for i, sub in enumerate(value):
                    err = items(sub, f"{path}/{i}")
                    if err:
                        return err
        return None

    return check


__all__ = ["compile_schema"]
