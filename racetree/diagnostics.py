"""Errors in user files, reported the way compilers do: ``FILE:LINE:COL: message``.

Loaders collect every problem they find into one :class:`InputError` rather than stopping at the
first, so a user fixes a tree, a profile or a world in one pass. Lines and columns are 1-based.
"""

from __future__ import annotations

from dataclasses import dataclass

import yaml


@dataclass(frozen=True, order=True)
class Diagnostic:
    file: str
    line: int
    col: int
    message: str

    def __str__(self) -> str:
        return f"{self.file}:{self.line}:{self.col}: {self.message}"

    @classmethod
    def at(cls, file: str, node: yaml.Node | None, message: str) -> Diagnostic:
        """A diagnostic at a YAML node's start (or line 1 when the node is unknown)."""
        if node is None:
            return cls(str(file), 1, 1, message)
        return cls(str(file), node.start_mark.line + 1, node.start_mark.column + 1, message)


class InputError(Exception):
    """One or more problems in user input files; ``str()`` lists them one per line."""

    def __init__(self, diagnostics: list[Diagnostic]):
        self.diagnostics = sorted(diagnostics)
        super().__init__("\n".join(str(d) for d in self.diagnostics))


def compose_yaml(path: str, text: str) -> yaml.Node | None:
    """Parse YAML to a node graph with positions; syntax errors become an :class:`InputError`."""
    try:
        return yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        line, col = (mark.line + 1, mark.column + 1) if mark else (1, 1)
        problem = exc.problem or exc.context or "invalid YAML"
        raise InputError([Diagnostic(str(path), line, col, f"YAML syntax error: {problem}")]) from None
    except yaml.YAMLError as exc:
        raise InputError([Diagnostic(str(path), 1, 1, f"YAML error: {exc}")]) from None


_CONSTRUCTOR = yaml.SafeLoader("")


def to_python(node: yaml.Node):
    """The plain Python value of a composed YAML node."""
    return _CONSTRUCTOR.construct_object(node, deep=True)


def mapping_items(file: str, node: yaml.MappingNode, problems: list[Diagnostic]):
    """``(key, key_node, value_node)`` of a mapping, reporting duplicate and non-string keys."""
    seen: dict[str, yaml.Node] = {}
    for key_node, value_node in node.value:
        if not isinstance(key_node, yaml.ScalarNode):
            problems.append(Diagnostic.at(file, key_node, "mapping keys must be plain names"))
            continue
        key = key_node.value
        if key in seen:
            first = seen[key].start_mark.line + 1
            problems.append(Diagnostic.at(file, key_node, f"duplicate key '{key}' (first on line {first})"))
            continue
        seen[key] = key_node
        yield key, key_node, value_node
