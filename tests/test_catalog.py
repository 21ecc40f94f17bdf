"""The node catalogue, docs/trees.md's leaf table and the tree JSON Schema come from the declarations."""

from __future__ import annotations

import difflib
import json
from pathlib import Path

import jsonschema
import pytest
import yaml

from racetree.catalog import catalog, markdown_leaves
from racetree.cli import main
from racetree.loader import check
from racetree.schema import tree_schema
from tests.conftest import REPO

SHIPPED_TREES = sorted((REPO / "trees").rglob("*.yaml"))


def test_docs_trees_md_lists_the_leaves_as_declared():
    doc = (REPO / "docs" / "trees.md").read_text()
    want = markdown_leaves()
    start, end = doc.find(want.splitlines()[0]), doc.find(want.splitlines()[-1])
    have = doc[start:end + len(want.splitlines()[-1])] if start >= 0 <= end else ""
    diff = "\n".join(difflib.unified_diff(have.splitlines(), want.splitlines(), "docs/trees.md", "declared", lineterm=""))
    assert have == want, f"docs/trees.md is out of step: run `racetree nodes --update-doc docs/trees.md`\n{diff}"


def test_catalogue_has_every_registered_leaf_with_its_parameters_and_keys():
    kinds = catalog()
    plan = kinds["PlanPath"]
    assert plan["params"]["lane_offset"] == {"type": "number", "required": False, "default": 0.3175, "minimum": 0.0,
                                             "maximum": 2.0, "doc": "m right of the centerline the lane runs"}
    assert plan["params"]["map"]["required"] is True
    assert plan["keys"]["path"] == {"key": "/mission/path", "access": "write",
                                    "doc": "route to the goal, N x 2 array (m, map frame)"}
    assert kinds["Sequence"]["params"]["memory"]["required"] is True
    assert all(k["doc"] for k in kinds.values()), [n for n, k in kinds.items() if not k["doc"]]


@pytest.fixture(scope="module")
def validator():
    schema = tree_schema()
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


@pytest.mark.parametrize("path", SHIPPED_TREES, ids=lambda p: p.name)
def test_every_shipped_tree_fits_the_schema(validator, path: Path):
    errors = [f"{'/'.join(map(str, e.absolute_path))}: {e.message}" for e in validator.iter_errors(yaml.safe_load(path.read_text()))]
    assert not errors
    assert check(path) == []  # and the loader agrees


def _first(node: dict, kind: str) -> dict:
    """The first node of type ``kind`` under ``node``, depth first (the tree's layout may change)."""
    if node.get("type") == kind:
        return node
    for child in node.get("children", []):
        try:
            return _first(child, kind)
        except LookupError:
            pass
    raise LookupError(kind)


@pytest.mark.parametrize(("change", "why"), [
    (lambda root: _first(root, "ObstacleAhead").update(half_widht=0.3), "half_widht"),
    (lambda root: _first(root, "Sequence").update(type="Sequense"), "Sequense"),
    (lambda root: _first(root, "ObstacleAhead").update(distance="far"), "far"),
    (lambda root: root.pop("memory"), "memory"),
    (lambda root: _first(root, "PlanPath").pop("map"), "map"),
])
def test_the_schema_rejects_what_the_loader_rejects(validator, tmp_path: Path, change, why):
    tree = yaml.safe_load((REPO / "trees" / "city_driving.yaml").read_text())
    change(tree["root"])
    assert list(validator.iter_errors(tree)), f"the schema took a tree with {why}"
    bad = tmp_path / "city_driving.yaml"
    bad.write_text(yaml.safe_dump(tree, sort_keys=False).replace("../maps", str(REPO / "maps")))
    assert check(bad), f"the loader took a tree with {why}"


def test_nodes_and_schema_commands(tmp_path: Path, capsys):
    assert main(["nodes", "FollowPath"]) == 0
    out = capsys.readouterr().out
    assert "lookahead" in out and "default 0.4" in out and "read   /mission/path" in out
    assert main(["nodes", "FollowPth"]) == 2
    assert "did you mean FollowPath" in capsys.readouterr().err
    assert main(["schema", "-o", str(tmp_path / "tree.schema.json")]) == 0
    assert json.loads((tmp_path / "tree.schema.json").read_text())["title"] == "racetree tree file"
