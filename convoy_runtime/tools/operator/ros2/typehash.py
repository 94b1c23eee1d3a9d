"""REP-2016 type hashes (``RIHS01_<sha256>``) computed from ROS 2 type descriptions.

A type description (``type_description_interfaces/msg/TypeDescription``) lists a message's
fields, each with a numeric field type id, array capacity, string capacity and nested type
name, plus every type it references, transitively. The RIHS01 hash is the SHA-256 of that
description written as compact JSON in a fixed layout:

- top-level keys ``type_description`` then ``referenced_type_descriptions`` (the referenced
  types sorted by name, each at most once);
- each description ``{"type_name", "fields"}``, fields in declaration order, each field
  ``{"name", "type": {"type_id", "capacity", "string_capacity", "nested_type_name"}}``
  (default values are left out of the hash);
- separators ``", "`` and ``": "``, ASCII only, no sorting of keys.

Type names are ``package/msg/Name``. The field type ids are those of
``type_description_interfaces/msg/FieldType``: a value type id (1 nested, 2..9 the integer
types from int8 to uint64, 10 float32, 11 float64, 13 char, 15 bool, 16 byte, 17 string,
21 bounded string, ...) plus 48 for a fixed array, 96 for a bounded sequence and 144 for an
unbounded sequence. As in ``.msg`` to IDL conversion, ``char`` is carried as ``uint8``
and ``byte`` as ``octet`` (byte). Constants are not part of the hash.

The field lists come from the ``rosbags`` type store of the ROS 2 distribution (the
``common_interfaces`` definitions of Humble or Jazzy), so no ROS 2 install is needed.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

RIHS01_PREFIX = "RIHS01_"

_VALUE_TYPE_IDS: dict[str, int] = {
    "int8": 2, "uint8": 3, "int16": 4, "uint16": 5, "int32": 6, "uint32": 7,
    "int64": 8, "uint64": 9, "float32": 10, "float64": 11, "char": 3, "bool": 15,
    "byte": 16, "octet": 16, "string": 17, "wstring": 18,
}
"""``.msg`` primitive → FieldType id (``char`` is ``uint8`` once the message is IDL)."""
_NESTED = 1
_BOUNDED_STRING = 21
_BOUNDED_WSTRING = 22
_ARRAY_OFFSET = 48
_BOUNDED_SEQUENCE_OFFSET = 96
_UNBOUNDED_SEQUENCE_OFFSET = 144

# rosbags' node kinds (rosbags.interfaces.Nodetype): BASE 1, NAME 2, ARRAY 3, SEQUENCE 4.
_BASE, _NAME, _ARRAY, _SEQUENCE = 1, 2, 3, 4


def _value_type(spec: tuple[int, Any]) -> tuple[int, int, str]:
    """(type id, string capacity, nested type name) of one non-array field type."""
    kind, detail = int(spec[0]), spec[1]
    if kind == _NAME:
        return _NESTED, 0, str(detail)
    if kind != _BASE:
        raise ValueError(f"nested arrays are not a ROS 2 field type: {spec!r}")
    name, bound = detail
    if name in ("string", "wstring") and bound:
        return (_BOUNDED_STRING if name == "string" else _BOUNDED_WSTRING), int(bound), ""
    try:
        return _VALUE_TYPE_IDS[name], 0, ""
    except KeyError:
        raise ValueError(f"unknown primitive type {name!r}") from None


def field_type(spec: tuple[int, Any]) -> dict[str, Any]:
    """The ``FieldType`` of one field, in the key order the hash uses."""
    kind = int(spec[0])
    capacity = 0
    if kind in (_ARRAY, _SEQUENCE):
        inner, count = spec[1]
        type_id, string_capacity, nested = _value_type(inner)
        if kind == _ARRAY:
            type_id += _ARRAY_OFFSET
            capacity = int(count)
        elif count:
            type_id += _BOUNDED_SEQUENCE_OFFSET
            capacity = int(count)
        else:
            type_id += _UNBOUNDED_SEQUENCE_OFFSET
    else:
        type_id, string_capacity, nested = _value_type(spec)
    return {"type_id": type_id, "capacity": capacity, "string_capacity": string_capacity,
            "nested_type_name": nested}


def individual_description(fielddefs: dict[str, Any], type_name: str) -> dict[str, Any]:
    """One type's ``IndividualTypeDescription`` (without default values)."""
    try:
        _consts, fields = fielddefs[type_name]
    except KeyError:
        raise KeyError(f"type {type_name!r} is not in the type store") from None
    if not fields:
        # An empty IDL structure gets this placeholder member (rosidl does the same).
        fields = [("structure_needs_at_least_one_member", (_BASE, ("uint8", 0)))]
    return {"type_name": type_name,
            "fields": [{"name": name, "type": field_type(spec)} for name, spec in fields]}


def type_description(fielddefs: dict[str, Any], type_name: str) -> dict[str, Any]:
    """The full ``TypeDescription`` of ``type_name``: itself and every type it references."""
    top = individual_description(fielddefs, type_name)
    seen: dict[str, dict[str, Any]] = {}
    pending = [f["type"]["nested_type_name"] for f in top["fields"]]
    while pending:
        name = pending.pop()
        if not name or name in seen:
            continue
        seen[name] = individual_description(fielddefs, name)
        pending.extend(f["type"]["nested_type_name"] for f in seen[name]["fields"])
    return {"type_description": top,
            "referenced_type_descriptions": [seen[n] for n in sorted(seen)]}


def canonical_json(description: dict[str, Any]) -> str:
    """The exact text the RIHS01 hash is taken over."""
    return json.dumps(description, ensure_ascii=True, allow_nan=False, indent=None,
                      separators=(", ", ": "), sort_keys=False)


def rihs01(fielddefs: dict[str, Any], type_name: str) -> str:
    """``RIHS01_<64 hex>`` of ``type_name`` (``package/msg/Name``) from ``fielddefs``."""
    text = canonical_json(type_description(fielddefs, type_name))
    return RIHS01_PREFIX + hashlib.sha256(text.encode("utf-8")).hexdigest()
