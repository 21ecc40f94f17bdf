"""Tree files: parse and validate everything first, then build py_trees objects.

A tree file is YAML with a ``root`` node (and optionally ``name`` and ``doc``). A node is a mapping
with ``type`` and, optionally, ``name``, ``doc``, ``remap`` and the type's own fields; composites
take ``children``, decorators ``child`` (and EternalGuard a ``condition`` subtree); any node may be
replaced by ``{include: other.yaml}`` (path relative to the including file) with optional ``name``
and ``remap``. See docs/trees.md.

Tree arguments: a file may declare ``args: {name: default, ...}`` and any parameter may then be
``$name``. :func:`load` binds them (``args={"map": "/data/basement.yaml"}``, what ``racetree run
--set map=FILE`` passes), else takes the declared defaults, and checks the bound value against the
parameter it fills exactly as if the file had said it. So one tree drives any world, and ``racetree
check`` still resolves and checks the defaults.

:func:`load` returns a validated :class:`TreeSpec` or raises one :class:`InputError` listing every
problem; :meth:`TreeSpec.build` then makes the tree. Nothing is built before every check passed,
so a bad file never leaves a half-made tree (or half-registered blackboard clients) behind.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import py_trees
import yaml

from behaviors.base import RaceBehaviour
from racetree.diagnostics import Diagnostic, InputError, compose_yaml, mapping_items, to_python
from racetree.loader.kinds import COMPOSITE, DECORATOR, LEAF, Kind, all_kinds

RESERVED = {"type", "name", "doc", "remap", "children", "child", "condition", "include"}
TOP_LEVEL = {"root", "name", "doc", "args"}


@dataclass
class TreeArg:
    """A declared tree argument and the value it is bound to.

    ``base`` is the directory a relative path value is resolved against: the declaring file's for
    the default, the working directory for a value given on the command line."""

    name: str
    value: Any
    base: Path
    origin: str  # "default (FILE:LINE:COL)" or "--set"


@dataclass
class NodeSpec:
    kind: Kind
    name: str
    params: dict[str, Any]
    children: list[NodeSpec] = field(default_factory=list)
    condition: NodeSpec | None = None
    remap: dict[str, str] = field(default_factory=dict)  # effective, outer remaps applied
    where: Diagnostic | None = None  # position of the node (message empty)
    explicit_name: bool = False  # named in the file (duplicates are errors) or named after its type
    #: this node's own remaps, inner to outer (its own, then its include's), with their YAML entries
    local_remaps: list[tuple[dict[str, str], str, Any]] = field(default_factory=list)

    def iterate(self):
        yield self
        if self.condition is not None:
            yield from self.condition.iterate()
        for child in self.children:
            yield from child.iterate()


@dataclass
class TreeSpec:
    name: str
    root: NodeSpec
    files: list[str]
    args: dict[str, Any] = field(default_factory=dict)  # tree arguments: name -> the value bound (or the default)

    def build(self) -> py_trees.behaviour.Behaviour:
        """The py_trees root. Errors raised by a behaviour's own constructor are reported with the
        node's position, and nothing built so far is kept."""
        before = set(py_trees.blackboard.Blackboard.clients)
        try:
            return _build(self.root, [])
        except _BuildError as exc:
            _forget_clients(set(py_trees.blackboard.Blackboard.clients) - before)
            raise InputError([exc.diagnostic]) from None

    def node_count(self) -> int:
        return sum(1 for _ in self.root.iterate())


def _forget_clients(ids: set) -> None:
    """Drop the blackboard clients a failed build registered, including one whose constructor
    raised half-way, so a tree that does not exist leaves nothing on the blackboard."""
    board = py_trees.blackboard.Blackboard
    for uid in ids:
        board.clients.pop(uid, None)
    for meta in board.metadata.values():
        meta.read -= ids
        meta.write -= ids
        meta.exclusive -= ids


class _BuildError(Exception):
    def __init__(self, diagnostic: Diagnostic):
        self.diagnostic = diagnostic


def _build(spec: NodeSpec, built: list) -> py_trees.behaviour.Behaviour:
    node = _build_one(spec, built)
    built.append(node)
    return node


def _build_one(spec: NodeSpec, built: list) -> py_trees.behaviour.Behaviour:
    kind = spec.kind
    if kind.category == LEAF and kind.leaf_class is not None:
        try:
            return kind.leaf_class(name=spec.name, remap=spec.remap, **spec.params)
        except (TypeError, ValueError) as exc:
            w = spec.where
            raise _BuildError(Diagnostic(w.file, w.line, w.col, f"{kind.name} '{spec.name}': {exc}")) from exc
    children = [_build(c, built) for c in spec.children]
    if spec.condition is not None:
        children.append(_build(spec.condition, built))
    return kind.build(spec.name, spec.params, children)


def load(path: str | Path, registry: dict[str, type[RaceBehaviour]] | None = None,
         args: dict[str, Any] | None = None, args_base: str | Path | None = None) -> TreeSpec:
    """Parse and validate a tree file and everything it includes.

    ``args`` binds tree arguments by name (a relative path among them is resolved against
    ``args_base``, default the working directory); an argument the tree does not declare is an
    error."""
    if registry is None:
        from behaviors.registry import default_registry

        registry = default_registry()
    checker = _Checker(all_kinds(registry), args or {}, Path(args_base) if args_base is not None else Path.cwd())
    path = Path(path)
    root, name = checker.load_file(path, include_stack=(), where=None)
    checker.check_bindings(str(path))
    if not checker.problems and root is not None:
        checker.check_names(root)
        checker.check_selected(root)
        checker.check_remaps(root)
    if checker.problems:
        raise InputError(checker.problems)
    assert root is not None
    return TreeSpec(name or path.stem, root, checker.files, checker.bound_args())


def parse_assignments(items: list[str]) -> dict[str, Any]:
    """``["map=FILE", "speed=2.5"]`` (``--set`` on the command line) as ``{"map": "FILE", "speed": 2.5}``.

    Values are YAML scalars, so numbers and booleans arrive typed; raises ValueError for an item
    without ``=``, an empty name or a name given twice."""
    out: dict[str, Any] = {}
    for item in items:
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep or not name:
            raise ValueError(f"--set {item!r}: expected NAME=VALUE, e.g. --set map=maps/city/city.yaml")
        if name in out:
            raise ValueError(f"--set {name}: given twice")
        try:
            value = yaml.safe_load(text) if text.strip() else ""
        except yaml.YAMLError:
            value = text
        out[name] = value if isinstance(value, str | int | float | bool) else text
    return out


def check(path: str | Path, registry: dict[str, type[RaceBehaviour]] | None = None) -> list[Diagnostic]:
    """Every problem in a tree file, building it too so constructor checks run; [] when it is fine."""
    try:
        load(path, registry).build()
    except InputError as exc:
        return exc.diagnostics
    return []


def _suggest(word: str, options) -> str:
    close = difflib.get_close_matches(word, list(options), n=1, cutoff=0.6)
    return f" (did you mean '{close[0]}'?)" if close else ""


class _Checker:
    def __init__(self, kinds: dict[str, Kind], bindings: dict[str, Any] | None = None, bindings_base: Path | None = None):
        self.kinds = kinds
        self.problems: list[Diagnostic] = []
        self.files: list[str] = []
        self.bindings = dict(bindings or {})
        self.bindings_base = bindings_base or Path.cwd()
        self.args: dict[str, TreeArg] = {}  # declared arguments, outermost file first
        self.args_where: Diagnostic | None = None  # the root file's args block (or its top)

    def error(self, file: str, node: yaml.Node | None, message: str) -> None:
        self.problems.append(Diagnostic.at(file, node, message))

    # --- files --------------------------------------------------------------------------------
    def load_file(self, path: Path, include_stack: tuple[Path, ...], where: tuple[str, yaml.Node] | None):
        resolved = path.resolve()
        if resolved in include_stack:
            cycle = " -> ".join(p.name for p in (*include_stack, resolved))
            self.error(where[0], where[1], f"include cycle: {cycle}")
            return None, None
        try:
            text = path.read_text()
        except OSError as exc:
            if where is None:
                self.problems.append(Diagnostic(str(path), 1, 1, f"cannot read tree file: {exc.strerror or exc}"))
            else:
                self.error(where[0], where[1], f"cannot read included file {path}: {exc.strerror or exc}")
            return None, None
        file = str(path)
        self.files.append(file)
        try:
            doc = compose_yaml(file, text)
        except InputError as exc:
            self.problems.extend(exc.diagnostics)
            return None, None
        if not isinstance(doc, yaml.MappingNode):
            self.error(file, doc, "a tree file must be a mapping with a 'root' node")
            return None, None
        fields = {}
        for key, key_node, value in mapping_items(file, doc, self.problems):
            if key not in TOP_LEVEL:
                self.error(file, key_node, f"unknown top-level key '{key}'{_suggest(key, TOP_LEVEL)}; expected root, name, doc")
                continue
            fields[key] = (key_node, value)
        if "root" not in fields:
            self.error(file, doc, "missing 'root': the tree's top node")
            return None, None
        if self.args_where is None:
            self.args_where = Diagnostic.at(file, fields["args"][0] if "args" in fields else doc, "")
        if "args" in fields:
            self.declare_args(file, fields["args"][1])
        name = None
        if "name" in fields:
            name = to_python(fields["name"][1])
            if not isinstance(name, str):
                self.error(file, fields["name"][1], "'name' must be a string")
                name = None
        stack = (*include_stack, resolved)
        return self.node(file, fields["root"][1], stack, outer_remap={}), name

    # --- tree arguments -------------------------------------------------------------------------
    def declare_args(self, file: str, node: yaml.Node) -> None:
        """``args: {name: default}``; an outer file's declaration (or a binding) wins over an included one's."""
        if not isinstance(node, yaml.MappingNode):
            self.error(file, node, "'args' must map argument names to their defaults, e.g. {map: ../maps/city/city.yaml}")
            return
        for key, key_node, value_node in mapping_items(file, node, self.problems):
            if not key.isidentifier():
                self.error(file, key_node, f"tree argument name '{key}' must be a plain name (letters, digits, _)")
                continue
            if key in self.args:
                continue
            default = to_python(value_node)
            if isinstance(default, dict | list) or default is None:
                self.error(file, value_node, f"tree argument '{key}' needs a default value (a number, string or "
                           "true/false)")
                continue
            where = Diagnostic.at(file, value_node, "")
            if key in self.bindings:
                self.args[key] = TreeArg(key, self.bindings[key], self.bindings_base, "--set")
            else:
                self.args[key] = TreeArg(key, default, Path(file).parent, f"default at {where.file}:{where.line}:{where.col}")

    def check_bindings(self, file: str) -> None:
        w = self.args_where or Diagnostic(file, 1, 1, "")
        declared = ", ".join(sorted(self.args)) or "none"
        for name in self.bindings:
            if name not in self.args:
                self.problems.append(Diagnostic(w.file, w.line, w.col, f"--set {name}: the tree declares no argument "
                                                f"'{name}'{_suggest(name, self.args)} (arguments: {declared})"))

    def bound_args(self) -> dict[str, Any]:
        return {name: arg.value for name, arg in self.args.items()}

    def argument(self, file: str, value_node: yaml.Node, value: Any) -> TreeArg | None:
        """The argument a ``$name`` parameter value refers to (None for an ordinary value)."""
        if not (isinstance(value, str) and value.startswith("$")):
            return None
        name = value[1:]
        arg = self.args.get(name)
        if arg is None:
            declared = ", ".join(sorted(self.args)) or "none; declare them under 'args:'"
            self.error(file, value_node, f"'{value}' names no tree argument{_suggest(name, self.args)} "
                       f"(arguments: {declared})")
            return None
        return arg

    # --- nodes --------------------------------------------------------------------------------
    def node(self, file: str, node: yaml.Node, stack: tuple[Path, ...], outer_remap: dict[str, str]) -> NodeSpec | None:
        if not isinstance(node, yaml.MappingNode):
            self.error(file, node, "a node must be a mapping with a 'type' (or an 'include')")
            return None
        fields: dict[str, tuple[yaml.Node, yaml.Node]] = {
            key: (key_node, value) for key, key_node, value in mapping_items(file, node, self.problems)}
        local = self.local_remap(file, fields.get("remap"))
        remap = _compose(local, outer_remap)
        if "include" in fields:
            return self.include(file, node, fields, stack, remap, local)
        if "type" not in fields:
            self.error(file, node, "node has no 'type'")
            return None
        type_node = fields["type"][1]
        type_name = to_python(type_node)
        kind = self.kinds.get(type_name) if isinstance(type_name, str) else None
        if kind is None:
            self.error(file, type_node, f"unknown node type '{type_name}'{_suggest(str(type_name), self.kinds)}")
            self.check_orphans(file, fields, stack, remap)
            return None
        name = type_name
        if "name" in fields:
            name = to_python(fields["name"][1])
            if not isinstance(name, str) or not name:
                self.error(file, fields["name"][1], "'name' must be a non-empty string")
                name = type_name
        params = self.params(file, kind, name, fields)
        spec = NodeSpec(kind, name, params, remap=remap, where=Diagnostic.at(file, node, ""),
                        explicit_name="name" in fields, local_remaps=[(local, file, fields.get("remap"))])
        allowed = {"children"} if kind.category == COMPOSITE else {"child"} if kind.category == DECORATOR else set()
        if kind.name == "EternalGuard":
            allowed = {"child", "condition"}
        for field_name in ("children", "child", "condition"):
            if field_name in fields and field_name not in allowed:
                self.error(file, fields[field_name][0], f"{kind.category} '{name}' ({kind.name}) takes no '{field_name}'")
        if kind.category == COMPOSITE:
            spec.children = self.children(file, node, fields, name, kind, stack, remap)
        elif kind.category == DECORATOR:
            child = self.single(file, node, fields, "child", name, kind, stack, remap)
            spec.children = [child] if child else []
            if kind.name == "EternalGuard":
                spec.condition = self.single(file, node, fields, "condition", name, kind, stack, remap)
        return spec

    def check_orphans(self, file, fields, stack, remap) -> None:
        """Still validate the subtrees of a node that cannot be built, so all errors show at once."""
        for field_name in ("children", "child", "condition"):
            value = fields.get(field_name, (None, None))[1]
            nodes = value.value if isinstance(value, yaml.SequenceNode) else [value] if value is not None else []
            for child in nodes:
                self.node(file, child, stack, remap)

    def include(self, file, node, fields, stack, remap, local) -> NodeSpec | None:
        for key in fields:
            if key not in ("include", "name", "remap", "doc"):
                self.error(file, fields[key][0], f"an include takes only name, remap and doc, not '{key}'")
        target = to_python(fields["include"][1])
        if not isinstance(target, str):
            self.error(file, fields["include"][1], "'include' must be a file path")
            return None
        path = Path(file).parent / target
        sub, _ = self.load_file(path, stack, where=(file, fields["include"][1]))
        if sub is None:
            return None
        _apply_remap(sub, remap)
        if "name" in fields:
            name = to_python(fields["name"][1])
            if isinstance(name, str) and name:
                sub.name = name
                sub.where = Diagnostic.at(file, node, "")
                sub.explicit_name = True
        sub.local_remaps.append((local, file, fields.get("remap")))
        return sub

    def params(self, file, kind: Kind, name: str, fields) -> dict[str, Any]:
        out = {}
        for key, (key_node, value_node) in fields.items():
            if key in RESERVED:
                continue
            spec = kind.params.get(key)
            if spec is None:
                known = ", ".join(sorted(kind.params)) or "none"
                self.error(file, key_node, f"{kind.name} '{name}' has no parameter '{key}'"
                           f"{_suggest(key, list(kind.params) + list(RESERVED))} (parameters: {known})")
                continue
            value = to_python(value_node)
            base, via = Path(file).parent, ""
            if isinstance(value, str) and value.startswith("$"):
                arg = self.argument(file, value_node, value)
                if arg is None:
                    continue
                value, base, via = arg.value, arg.base, f" ({value} = {arg.value!r}, {arg.origin})"
                if spec.kind == "path" and isinstance(value, int | float) and not isinstance(value, bool):
                    value = str(value)
            problem = spec.check(value)
            if problem:
                self.error(file, value_node, f"{kind.name} '{name}': parameter '{key}' {problem}{via}")
                continue
            if spec.kind == "path":
                resolved = (base / value).resolve()
                if not resolved.exists():
                    self.error(file, value_node, f"{kind.name} '{name}': parameter '{key}': no such file {resolved}{via}")
                    continue
                value = str(resolved)
            out[key] = spec.convert(value)
        for pname, spec in kind.params.items():
            if pname not in fields:
                if spec.required:
                    self.error(file, fields["type"][1], f"{kind.name} '{name}' needs parameter '{pname}' ({spec.type_name})"
                               + (f": {spec.doc}" if spec.doc else ""))
                else:
                    out[pname] = spec.default
        return out

    def children(self, file, node, fields, name, kind, stack, remap) -> list[NodeSpec]:
        if "children" not in fields:
            self.error(file, node, f"{kind.name} '{name}' needs 'children' (a list of nodes)")
            return []
        seq = fields["children"][1]
        if not isinstance(seq, yaml.SequenceNode):
            self.error(file, seq, f"{kind.name} '{name}': 'children' must be a list of nodes")
            return []
        if not seq.value:
            self.error(file, seq, f"{kind.name} '{name}' has no children")
            return []
        kids = [self.node(file, child, stack, remap) for child in seq.value]
        return [k for k in kids if k is not None]

    def single(self, file, node, fields, field_name, name, kind, stack, remap) -> NodeSpec | None:
        if field_name not in fields:
            self.error(file, node, f"{kind.name} '{name}' needs '{field_name}' (one node)")
            return None
        value = fields[field_name][1]
        if isinstance(value, yaml.SequenceNode):
            self.error(file, value, f"{kind.name} '{name}': '{field_name}' is one node, not a list")
            return None
        return self.node(file, value, stack, remap)

    # --- remapping ------------------------------------------------------------------------------
    def local_remap(self, file, entry) -> dict[str, str]:
        """This node's own remaps (absolute keys); descendants see them composed with ancestors'."""
        if entry is None:
            return {}
        key_node, value = entry
        if not isinstance(value, yaml.MappingNode):
            self.error(file, value, "'remap' must map blackboard keys to keys, e.g. {/mission/goal: /mission/goal_2}")
            return {}
        local = {}
        for src, _src_node, dst_node in mapping_items(file, value, self.problems):
            dst = to_python(dst_node)
            if not isinstance(dst, str) or not dst.strip("/"):
                self.error(file, dst_node, f"remap of '{src}' must name a blackboard key")
                continue
            local[_absolute(src)] = _absolute(dst)
        return local

    def check_remaps(self, spec: NodeSpec) -> set[str]:
        """The keys a subtree uses as seen from above it; reports remaps that match none of them,
        which are almost always typos that would silently leave a behaviour reading the wrong key."""
        if spec.kind.leaf_class is not None:
            keys = {k.default for k in spec.kind.leaf_class.KEYS.values()}
        else:
            keys = set()
            for child in ([spec.condition] if spec.condition else []) + spec.children:
                keys |= self.check_remaps(child)
        for local, file, entry in spec.local_remaps:
            if entry is not None and isinstance(entry[1], yaml.MappingNode):
                for src, src_node, _ in mapping_items(file, entry[1], []):
                    if _absolute(src) not in keys:
                        self.error(file, src_node, f"remap of '{_absolute(src)}' matches no key used below"
                                   f"{_suggest(_absolute(src), keys)}")
            keys = {local.get(k, k) for k in keys}
        return keys

    # --- whole-tree checks -------------------------------------------------------------------
    def check_names(self, root: NodeSpec) -> None:
        """Names identify nodes in status, events and the viewer, so they must be unique. Unnamed
        nodes take their type's name, numbered when it repeats; explicit duplicates are errors."""
        first: dict[str, NodeSpec] = {}
        counts: dict[str, int] = {}
        for spec in root.iterate():
            if spec.explicit_name:
                if spec.name in first:
                    f = first[spec.name].where
                    w = spec.where
                    self.problems.append(Diagnostic(w.file, w.line, w.col,
                                                    f"duplicate name '{spec.name}' (first at {f.file}:{f.line}:{f.col})"))
                else:
                    first[spec.name] = spec
        for spec in root.iterate():
            if not spec.explicit_name:
                base = spec.name
                counts[base] = counts.get(base, 0) + 1
                candidate = base if counts[base] == 1 and base not in first else f"{base} #{counts[base]}"
                while candidate in first:
                    counts[base] += 1
                    candidate = f"{base} #{counts[base]}"
                spec.name = candidate
                first[candidate] = spec

    def check_selected(self, root: NodeSpec) -> None:
        for spec in root.iterate():
            if spec.kind.name != "Parallel":
                continue
            names = {c.name for c in spec.children}
            w = spec.where
            if spec.params["policy"] == "SuccessOnSelected" and not spec.params["selected"]:
                self.problems.append(Diagnostic(w.file, w.line, w.col, f"Parallel '{spec.name}': SuccessOnSelected needs 'selected'"))
            for sel in spec.params["selected"]:
                if sel not in names:
                    self.problems.append(Diagnostic(w.file, w.line, w.col,
                                                    f"Parallel '{spec.name}': selected '{sel}' is not a child{_suggest(sel, names)}"))


def _absolute(key: str) -> str:
    return "/" + str(key).strip("/")


def _compose(inner: dict[str, str], outer: dict[str, str]) -> dict[str, str]:
    out = dict(outer)
    for src, dst in inner.items():
        out[src] = outer.get(dst, dst)
    return out


def _apply_remap(spec: NodeSpec, remap: dict[str, str]) -> None:
    """Push an include's remaps into the included subtree (which was loaded without them)."""
    if not remap:
        return
    for node in spec.iterate():
        node.remap = _compose(node.remap, remap)
