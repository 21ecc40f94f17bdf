"""YAML behaviour trees: ``load(path) -> TreeSpec`` (validated), ``TreeSpec.build() -> root``."""

from racetree.loader.loader import NodeSpec, TreeSpec, check, load, parse_assignments

__all__ = ["NodeSpec", "TreeSpec", "check", "load", "parse_assignments"]
