"""The node types a tree may use, from their declarations: ``racetree nodes``, docs/trees.md, the schema.

One source: the loader's kinds (racetree.loader.kinds: composites, decorators, built-in leaves) and
every registered leaf's ``PARAMS`` and ``KEYS``. The CLI prints it, :func:`markdown_leaves` writes
docs/trees.md's leaf list (tests/test_catalog.py keeps the two in step), and racetree.schema turns
it into a JSON Schema.
"""

from __future__ import annotations

import inspect
import math
import re
from pathlib import Path
from typing import Any

from py_trees.common import Access

from behaviors.base import Param
from racetree.loader.kinds import Kind, all_kinds

DOC_BEGIN = "<!-- racetree nodes --markdown: begin (generated; `racetree nodes --update-doc docs/trees.md`) -->"
DOC_END = "<!-- racetree nodes --markdown: end -->"
_KIND_NAMES = {float: "number", int: "integer", bool: "bool", str: "string", "point": "point [x, y]",
               "points": "points [[x, y], ...]", "names": "names [..]", "path": "path"}


def _jsonable(value: Any) -> Any:
    if isinstance(value, tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return value


def param_entry(p: Param) -> dict[str, Any]:
    entry: dict[str, Any] = {"type": _KIND_NAMES[p.kind], "required": p.required}
    if not p.required:
        entry["default"] = _jsonable(p.default)
    if p.minimum is not None:
        entry["minimum"] = p.minimum
    if p.maximum is not None:
        entry["maximum"] = p.maximum
    if p.choices:
        entry["choices"] = list(p.choices)
    entry["doc"] = p.doc
    return entry


def kind_entry(kind: Kind) -> dict[str, Any]:
    cls = kind.leaf_class
    entry: dict[str, Any] = {"name": kind.name, "category": kind.category, "doc": kind.doc,
                             "module": cls.__module__ if cls else "py_trees",
                             "params": {n: param_entry(p) for n, p in kind.params.items()}}
    if cls is not None:
        entry["keys"] = {short: {"key": k.default, "access": "read" if k.access == Access.READ else "write",
                                 "doc": k.doc} for short, k in cls.KEYS.items()}
        entry["description"] = " ".join((cls.__doc__ or "").split())
    return entry


def shipped_registry() -> dict[str, type]:
    """The leaves of the behaviors package (a test or a plug-in may register more in its process),
    by module and then in the order they are written there, whatever order imported them."""
    from behaviors.registry import default_registry

    leaves = [cls for cls in default_registry().values() if cls.__module__.split(".")[0] == "behaviors"]
    leaves.sort(key=lambda cls: (cls.__module__, inspect.getsourcelines(cls)[1]))
    return {cls.__name__: cls for cls in leaves}


def catalog() -> dict[str, dict[str, Any]]:
    return {name: kind_entry(kind) for name, kind in all_kinds(shipped_registry()).items()}


def _range(p: dict) -> str:
    lo, hi = p.get("minimum"), p.get("maximum")
    if lo is None and hi is None:
        return ""
    return f"[{'' if lo is None else f'{lo:g}'}, {'' if hi is None else f'{hi:g}'}]"


def format_kind(kind: dict[str, Any]) -> str:
    """One node type for a terminal: doc, parameters (type, default, range, doc) and keys."""
    lines = [f"{kind['name']} ({kind['category']}, {kind['module']})", f"  {kind.get('description') or kind['doc']}"]
    if kind["params"]:
        lines.append("parameters:")
        for name, p in kind["params"].items():
            default = "required" if p["required"] else f"default {p['default']!r}"
            extra = ", ".join(x for x in (default, _range(p), "one of " + "/".join(p["choices"]) if p.get("choices") else "") if x)
            lines.append(f"  {name:<16} {p['type']:<14} {extra}" + (f"\n  {'':<16} {p['doc']}" if p["doc"] else ""))
    if kind.get("keys"):
        lines.append("blackboard keys (remap with `remap: {KEY: OTHER}`):")
        for k in kind["keys"].values():
            lines.append(f"  {k['access']:<6} {k['key']:<28} {k['doc']}")
    return "\n".join(lines)


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def markdown_leaves(kinds: dict[str, dict[str, Any]] | None = None) -> str:
    """docs/trees.md's list of leaves: one table row each, with parameters and keys."""
    kinds = catalog() if kinds is None else kinds
    rows = ["| leaf | module | does | parameters (default) | keys (r: read, w: write) |", "|---|---|---|---|---|"]
    for kind in kinds.values():
        if kind["category"] != "leaf":
            continue
        params = "; ".join(f"`{n}`" + ("" if p["required"] else f" ({_cell(repr(p['default']))})")
                           for n, p in kind["params"].items()) or "-"
        keys = "; ".join(f"{k['access'][0]}: `{k['key']}`" for k in (kind.get("keys") or {}).values()) or "-"
        module = kind["module"].removeprefix("behaviors.")
        rows.append(f"| {kind['name']} | {module} | {_cell(kind['doc'])} | {params} | {keys} |")
    return "\n".join([DOC_BEGIN, *rows, DOC_END])


def update_doc(path: str | Path) -> bool:
    """Rewrite the generated section of ``path``; True if it changed."""
    path = Path(path)
    text = path.read_text()
    pattern = re.compile(re.escape(DOC_BEGIN) + r".*?" + re.escape(DOC_END), re.S)
    if not pattern.search(text):
        raise ValueError(f"{path}: no generated section (a line {DOC_BEGIN!r} ... {DOC_END!r})")
    new = pattern.sub(lambda _: markdown_leaves(), text)
    if new != text:
        path.write_text(new)
    return new != text
