"""``racetree schema``: a JSON Schema of the tree file format, from the same declarations the loader checks.

Editors that validate YAML against a JSON Schema (VS Code's YAML extension, JetBrains IDEs, ...)
then complete node types and parameters and flag a wrong one as it is typed:
``# yaml-language-server: $schema=racetree-tree.schema.json`` at the top of a tree file, or the
editor's schema mapping. The loader stays the authority (it also checks names, remaps, includes
and ranges that depend on other fields); tests/test_catalog.py validates every shipped tree.
"""

from __future__ import annotations

from typing import Any

from behaviors.base import Param
from racetree.loader.kinds import COMPOSITE, DECORATOR, Kind, all_kinds

_POINT = {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2}


def param_schema(p: Param) -> dict[str, Any]:
    if p.choices:
        out: dict[str, Any] = {"enum": list(p.choices)}
    elif p.kind is float:
        out = {"type": "number"}
    elif p.kind is int:
        out = {"type": "integer"}
    elif p.kind is bool:
        out = {"type": "boolean"}
    elif p.kind is str:
        out = {"type": "string"}
    elif p.kind == "point":
        out = dict(_POINT)
    elif p.kind == "points":
        out = {"type": "array", "items": _POINT}
    elif p.kind == "names":
        out = {"type": "array", "items": {"type": "string"}}
    elif p.kind == "path":
        out = {"type": "string", "minLength": 1}
    else:
        raise TypeError(f"no JSON Schema for parameter kind {p.kind!r}")
    if p.minimum is not None:
        out["minimum"] = p.minimum
    if p.maximum is not None:
        out["maximum"] = p.maximum
    if not p.required and isinstance(p.default, bool | int | float | str):
        out["default"] = p.default
    if p.doc:
        out["description"] = p.doc
    return out


def kind_schema(kind: Kind) -> dict[str, Any]:
    props: dict[str, Any] = {
        "type": {"const": kind.name, "description": kind.doc or kind.name},
        "name": {"type": "string", "minLength": 1, "description": "unique in the tree; defaults to the type"},
        "doc": {"type": "string"},
        "remap": {"$ref": "#/$defs/remap"},
    }
    required = ["type"]
    if kind.category == COMPOSITE:
        props["children"] = {"type": "array", "minItems": 1, "items": {"$ref": "#/$defs/node"}}
        required.append("children")
    elif kind.category == DECORATOR:
        props["child"] = {"$ref": "#/$defs/node"}
        required.append("child")
        if kind.name == "EternalGuard":
            props["condition"] = {"$ref": "#/$defs/node"}
            required.append("condition")
    for name, p in kind.params.items():
        # any parameter may name a tree argument instead of a value (docs/trees.md, "Tree arguments")
        props[name] = {"anyOf": [param_schema(p), {"$ref": "#/$defs/argument"}]}
        if p.required:
            required.append(name)
    return {"type": "object", "properties": props, "required": required, "additionalProperties": False,
            "description": kind.doc}


def tree_schema() -> dict[str, Any]:
    from racetree.catalog import shipped_registry

    kinds = all_kinds(shipped_registry())
    defs: dict[str, Any] = {name: kind_schema(kind) for name, kind in kinds.items()}
    defs["include"] = {"type": "object", "required": ["include"], "additionalProperties": False,
                       "description": "another tree file's root node (path relative to this file)",
                       "properties": {"include": {"type": "string", "minLength": 1}, "name": {"type": "string"},
                                      "doc": {"type": "string"}, "remap": {"$ref": "#/$defs/remap"}}}
    defs["argument"] = {"type": "string", "pattern": "^\\$[A-Za-z_][A-Za-z0-9_]*$",
                        "description": "$name: the value of the tree argument name (args:, racetree run --set)"}
    defs["args"] = {"type": "object", "propertyNames": {"pattern": "^[A-Za-z_][A-Za-z0-9_]*$"},
                    "additionalProperties": {"type": ["string", "number", "boolean"]},
                    "description": "tree arguments and their defaults, bound at run time (racetree run --set NAME=VALUE)"}
    defs["remap"] = {"type": "object", "additionalProperties": {"type": "string"},
                     "description": "blackboard key -> key, for every leaf below"}
    # A node is an include or one of the kinds; "type" picks the kind (if/then gives an editor
    # the one kind's fields to complete, and an error about that kind alone).
    branches = [{"if": {"properties": {"type": {"const": name}}, "required": ["type"]},
                 "then": {"$ref": f"#/$defs/{name}"}} for name in kinds]
    defs["node"] = {
        "type": "object",
        "anyOf": [{"required": ["include"]}, {"required": ["type"]}],
        "if": {"required": ["include"]},
        "then": {"$ref": "#/$defs/include"},
        "else": {"properties": {"type": {"enum": list(kinds)}}, "allOf": branches},
    }
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "racetree tree file",
        "description": "A mission behaviour tree (docs/trees.md). Generated by `racetree schema`.",
        "type": "object",
        "required": ["root"],
        "additionalProperties": False,
        "properties": {"name": {"type": "string"}, "doc": {"type": "string"}, "args": {"$ref": "#/$defs/args"},
                       "root": {"$ref": "#/$defs/node"}},
        "$defs": defs,
    }
