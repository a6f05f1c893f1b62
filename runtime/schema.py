"""Strict JSON files checked against the JSON Schemas in runtime/schemas/ (numpy-free, no jsonschema).

    schema = load_schema("rig")                      # runtime/schemas/rig.schema.json
    doc = runtime.jsonio.read_json(path)             # InputError naming the file on any bad byte
    check(doc, schema)                               # InputError naming the field, e.g. cameras[1].intrinsics[0][0]

The schema files are the one written description of the fields; this module applies the part
of JSON Schema (2020-12) that they use, and refuses a schema that uses any other keyword (so
nothing in a schema is silently ignored):

    type ("object", "array", "string", "integer", "number", "boolean", "null", or a list of them),
    const, enum, properties, required, additionalProperties (false, or a schema),
    items (one schema), minItems, maxItems, minimum, maximum, exclusiveMinimum, exclusiveMaximum,
    minLength, maxLength, pattern, $ref ("#/$defs/NAME"), $defs; and the annotations
    $schema, $id, title, description.

Stricter than JSON Schema on purpose: a boolean is never a number or an integer, an integer
is an int (1.0 is a number, not an integer), a number is finite (a 400-digit integer is not a
number), const/enum compare types too (true is not 1). runtime.jsonio.read_json refuses NaN/Infinity,
numbers that overflow a float, duplicate keys, invalid UTF-8 and files over a size limit.
"""

from __future__ import annotations

import functools
import json
import math
import operator
import re
from pathlib import Path
from typing import Any

from .errors import InputError, describe

SCHEMA_DIR = Path(__file__).resolve().parent / "schemas"
KEYWORDS = {
    "type",
    "const",
    "enum",
    "properties",
    "required",
    "additionalProperties",
    "items",
    "minItems",
    "maxItems",
    "minimum",
    "maximum",
    "exclusiveMinimum",
    "exclusiveMaximum",
    "minLength",
    "maxLength",
    "pattern",
    "$ref",
    "$defs",
    "$schema",
    "$id",
    "title",
    "description",
}
TYPES = {
    "object": lambda v: isinstance(v, dict),
    "array": lambda v: isinstance(v, list),
    "string": lambda v: isinstance(v, str),
    "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
    "boolean": lambda v: isinstance(v, bool),
    "null": lambda v: v is None,
}
TYPE_WORDS = {
    "object": "an object",
    "array": "a list",
    "string": "a string",
    "integer": "an integer",
    "number": "a number",
    "boolean": "true or false",
    "null": "null",
}


@functools.cache
def load_schema(name: str) -> dict[str, Any]:
    """runtime/schemas/<name>.schema.json, with every keyword checked to be one this module applies."""
    schema: dict[str, Any] = json.loads((SCHEMA_DIR / f"{name}.schema.json").read_text())
    _check_keywords(schema, name)
    return schema


def _check_keywords(node: Any, where: str) -> None:
    if isinstance(node, dict):
        unknown = set(node) - KEYWORDS
        if unknown:
            raise RuntimeError(f"schema {where}: keywords {sorted(unknown)} are not applied by runtime.schema")
        for key in ("properties", "$defs"):
            for name, sub in node.get(key, {}).items():
                _check_keywords(sub, f"{where}/{key}/{name}")
        for key in ("items", "additionalProperties"):
            if isinstance(node.get(key), dict):
                _check_keywords(node[key], f"{where}/{key}")


def join_field(path: str, key: str | int) -> str:
    """Dotted path: cameras[1].cam2lidar[1][0]; a key that is not an identifier in brackets: files['a.onnx']."""
    if isinstance(key, int):
        return f"{path}[{key}]"
    if not key.isidentifier():
        return f"{path}[{key!r}]"
    return f"{path}.{key}" if path else key


def _fail(path: str, expected: str, value: object) -> InputError:
    return InputError(path or "(document)", f"expected {expected}, got {describe(value)}")


def _same(a: Any, b: Any) -> bool:
    """JSON equality that tells types apart (true != 1, 1 != 1.0)."""
    if type(a) is not type(b):
        return False
    if isinstance(a, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return bool(a == b)


def check(value: Any, schema: dict[str, Any], path: str = "", root: dict[str, Any] | None = None) -> None:
    """Raise InputError naming the first field (dotted path) of `value` that `schema` refuses."""
    root = schema if root is None else root
    if "$ref" in schema:
        ref = schema["$ref"]
        if not ref.startswith("#/$defs/"):
            raise RuntimeError(f"schema: unsupported $ref {ref!r}")
        check(value, root["$defs"][ref[len("#/$defs/") :]], path, root)
    desc = schema.get("description", "")
    if "type" in schema:
        types = schema["type"] if isinstance(schema["type"], list) else [schema["type"]]
        if not any(TYPES[t](value) for t in types):
            raise _fail(path, " or ".join(TYPE_WORDS[t] for t in types), value)
        if isinstance(value, int) and not isinstance(value, bool) and "integer" not in types:
            try:
                float(value)
            except OverflowError:
                raise _fail(path, "a finite number", value) from None
    if "const" in schema and not _same(value, schema["const"]):
        raise _fail(path, json.dumps(schema["const"]), value)
    if "enum" in schema and not any(_same(value, e) for e in schema["enum"]):
        raise _fail(path, "one of " + ", ".join(json.dumps(e) for e in schema["enum"]), value)
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        for key, ok, word in (
            ("minimum", operator.ge, ">="),
            ("maximum", operator.le, "<="),
            ("exclusiveMinimum", operator.gt, ">"),
            ("exclusiveMaximum", operator.lt, "<"),
        ):
            if key in schema and not ok(value, schema[key]):
                what = "an integer" if isinstance(value, int) and "integer" in str(schema.get("type")) else "a number"
                raise _fail(path, f"{what} {word} {schema[key]:g}" + (f" ({desc})" if desc else ""), value)
    if isinstance(value, str):
        if len(value) < schema.get("minLength", 0) or len(value) > schema.get("maxLength", math.inf):
            raise _fail(
                path, f"a string of {schema.get('minLength', 0)} to {schema.get('maxLength', 'any')} characters", value
            )
        if "pattern" in schema and not re.search(schema["pattern"], value):
            raise _fail(path, f"a string matching {schema['pattern']}" + (f" ({desc})" if desc else ""), value)
    if isinstance(value, list):
        lo, hi = schema.get("minItems", 0), schema.get("maxItems", math.inf)
        if not lo <= len(value) <= hi:
            count = str(lo) if lo == hi else f"{lo} to {hi}"
            raise InputError(
                path or "(document)",
                f"expected a list of {count} items" + (f" ({desc})" if desc else "") + f", got {len(value)} items",
            )
        if "items" in schema:
            for i, item in enumerate(value):
                check(item, schema["items"], join_field(path, i), root)
    if isinstance(value, dict):
        missing = [k for k in schema.get("required", []) if k not in value]
        if missing:
            raise InputError(join_field(path, missing[0]), "expected this key, missing")
        props = schema.get("properties", {})
        extra = schema.get("additionalProperties", True)
        for key, item in value.items():
            if key in props:
                check(item, props[key], join_field(path, key), root)
            elif extra is False:
                raise InputError(join_field(path, key), f"unknown key (expected only {sorted(props)})")
            elif isinstance(extra, dict):
                check(item, extra, join_field(path, key), root)
