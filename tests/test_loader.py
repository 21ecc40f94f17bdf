"""The YAML tree loader: every error class with its position, includes, remaps, and what it builds."""

from __future__ import annotations

import textwrap

import py_trees
import pytest
from py_trees.common import Status

from behaviors.base import Key, Param, RaceBehaviour
from behaviors.registry import default_registry
from racetree.clock import SimClock
from racetree.diagnostics import InputError
from racetree.loader import check, load


def write(tmp_path, name: str, text: str):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text).lstrip("\n"))
    return path


def errors(path, registry=None) -> list[str]:
    return [f"{d.line}:{d.col}: {d.message}" for d in check(path, registry)]


GOOD = """
name: demo
root:
  type: Selector
  name: Root
  memory: false
  children:
    - type: Sequence
      name: Go
      memory: false
      children:
        - type: HaveGoals
        - type: ConstantDrive
          speed: 1.5
    - type: Stop
      priority: idle
      reason: no goals
"""


def test_good_tree_loads_and_builds_plain_py_trees(tmp_path):
    spec = load(write(tmp_path, "t.yaml", GOOD))
    assert spec.name == "demo" and spec.node_count() == 5
    root = spec.build()
    assert type(root) is py_trees.composites.Selector and root.memory is False
    assert [c.name for c in root.children] == ["Go", "Stop"]
    assert type(root.children[0]) is py_trees.composites.Sequence
    assert root.children[0].children[1].p.speed == 1.5


def test_yaml_syntax_error_has_position(tmp_path):
    path = write(tmp_path, "t.yaml", "root:\n  type: Sequence\n  children: [a, b\n")
    (e,) = errors(path)
    assert e.startswith("4:1: YAML syntax error")


def test_unknown_type_suggests_and_all_errors_reported_at_once(tmp_path):
    path = write(tmp_path, "t.yaml", """
        root:
          type: Selectr
          memory: false
          children:
            - type: Sequence
              children:
                - type: HaveGoals
                  speeed: 3
                - type: ConstantDrive
                  speed: fast
            - type: Timeout
              child:
                type: Stop
            - type: Sequence
              memory: true
              children: []
        """)
    assert errors(path) == [
        "2:9: unknown node type 'Selectr' (did you mean 'Selector'?)",
        "5:13: Sequence 'Sequence' needs parameter 'memory' (true or false): "
        "resume at the running child (true) or re-check every child each tick (false)",
        "8:11: HaveGoals 'HaveGoals' has no parameter 'speeed' (parameters: none)",
        "10:18: ConstantDrive 'ConstantDrive': parameter 'speed' must be a number, got 'fast'",
        "11:13: Timeout 'Timeout' needs parameter 'duration' (a number): seconds on the service clock",
        "16:17: Sequence 'Sequence' has no children",
    ]


def test_unknown_parameter_did_you_mean(tmp_path):
    path = write(tmp_path, "t.yaml", """
        root:
          type: ConstantDrive
          sped: 1.0
        """)
    (e,) = errors(path)
    assert e.startswith("3:3: ConstantDrive 'ConstantDrive' has no parameter 'sped' (did you mean 'speed'?)")


@pytest.mark.parametrize("value, why", [
    ("9.0", "must be <= 4.0, got 9.0"),
    ("true", "must be a number, got True"),
    ("[1, 2]", "must be a number, got [1, 2]"),
])
def test_mistyped_and_out_of_range_parameters(tmp_path, value, why):
    path = write(tmp_path, "t.yaml", f"root:\n  type: ConstantDrive\n  speed: {value}\n")
    assert errors(path) == [f"3:10: ConstantDrive 'ConstantDrive': parameter 'speed' {why}"]


def test_choice_parameter(tmp_path):
    path = write(tmp_path, "t.yaml", "root:\n  type: Stop\n  priority: urgent\n")
    (e,) = errors(path)
    assert e == "3:13: Stop 'Stop': parameter 'priority' must be one of idle, mission, traffic, safety, got 'urgent'"


def test_missing_children_and_child(tmp_path):
    path = write(tmp_path, "t.yaml", """
        root:
          type: Sequence
          memory: false
          children:
            - type: Selector
              memory: true
            - type: Inverter
            - type: Inverter
              child: [{type: Success}]
            - type: Success
              children: [{type: Success}]
        """)
    assert errors(path) == [
        "5:7: Selector 'Selector' needs 'children' (a list of nodes)",
        "7:7: Inverter 'Inverter' needs 'child' (one node)",
        "9:14: Inverter 'Inverter': 'child' is one node, not a list",
        "11:7: leaf 'Success' (Success) takes no 'children'",
    ]


def test_node_shape_errors(tmp_path):
    path = write(tmp_path, "t.yaml", """
        root:
          type: Sequence
          memory: false
          children:
            - just a string
            - name: no type here
        """)
    assert errors(path) == [
        "5:7: a node must be a mapping with a 'type' (or an 'include')",
        "6:7: node has no 'type'",
    ]


def test_top_level_errors(tmp_path):
    assert errors(write(tmp_path, "a.yaml", "- a list\n")) == ["1:1: a tree file must be a mapping with a 'root' node"]
    assert errors(write(tmp_path, "b.yaml", "name: x\n")) == ["1:1: missing 'root': the tree's top node"]
    assert errors(write(tmp_path, "c.yaml", "rot: {type: Success}\nroot: {type: Success}\n")) == [
        "1:1: unknown top-level key 'rot' (did you mean 'root'?); expected root, name, doc"]
    assert errors(write(tmp_path, "d.yaml", "root: {type: Success}\nroot: {type: Failure}\n")) == [
        "2:1: duplicate key 'root' (first on line 1)"]
    missing = tmp_path / "missing.yaml"
    assert [d.message for d in check(missing)][0].startswith("cannot read tree file")


def test_duplicate_names(tmp_path):
    path = write(tmp_path, "t.yaml", """
        root:
          type: Sequence
          name: Main
          memory: false
          children:
            - {type: Success, name: Check}
            - {type: Failure, name: Check}
            - {type: Success, name: Main}
        """)
    assert errors(path) == [
        f"7:7: duplicate name 'Check' (first at {path}:6:7)",
        f"8:7: duplicate name 'Main' (first at {path}:2:3)",
    ]


def test_unnamed_nodes_get_unique_names(tmp_path):
    path = write(tmp_path, "t.yaml", """
        root:
          type: Sequence
          memory: false
          children: [{type: Success}, {type: Success}, {type: Success, name: "Success #2"}]
        """)
    names = [n.name for n in load(path).build().iterate()]
    assert len(names) == len(set(names)) == 4


def test_include_with_rename_and_remap(tmp_path):
    (tmp_path / "sub").mkdir()
    write(tmp_path, "sub/check.yaml", """
        root:
          type: Sequence
          name: Check goals
          memory: false
          children:
            - type: HaveGoals
        """)
    path = write(tmp_path, "main.yaml", """
        root:
          type: Sequence
          memory: false
          children:
            - include: sub/check.yaml
              name: Check A
              remap: {/mission/goals: /mission/goals_a}
            - include: sub/check.yaml
              name: Check B
              remap: {mission/goals: /mission/goals_b}
        """)
    spec = load(path)
    assert len(spec.files) == 3
    root = spec.build()
    a, b = root.children
    assert (a.name, b.name) == ("Check A", "Check B")
    leaf_a, leaf_b = a.children[0], b.children[0]
    assert leaf_a.name != leaf_b.name
    assert leaf_a.bb.remappings["/goals"] == "/mission/goals_a"
    assert leaf_b.bb.remappings["/goals"] == "/mission/goals_b"
    # The remap is real: only goals_b is filled, so only B succeeds.
    writer = py_trees.blackboard.Client(name="test")
    writer.register_key("/mission/goals_b", access=py_trees.common.Access.WRITE)
    writer.register_key("/mission/goals_a", access=py_trees.common.Access.WRITE)
    writer.set("/mission/goals_a", [])
    writer.set("/mission/goals_b", [(1.0, 2.0)])
    leaf_a.tick_once()
    leaf_b.tick_once()
    assert (leaf_a.status, leaf_b.status) == (Status.FAILURE, Status.SUCCESS)


def test_nested_remaps_compose_inner_first(tmp_path):
    path = write(tmp_path, "t.yaml", """
        root:
          type: Sequence
          memory: false
          remap: {/mission/g2: /final}
          children:
            - type: Inverter
              remap: {/mission/goals: /mission/g2}
              child: {type: HaveGoals}
        """)
    leaf = load(path).build().children[0].children[0]
    assert leaf.bb.remappings["/goals"] == "/final"


def test_remap_of_unused_key_is_an_error(tmp_path):
    path = write(tmp_path, "t.yaml", """
        root:
          type: Inverter
          remap: {/mission/goal: /x}
          child: {type: HaveGoals}
        """)
    assert errors(path) == ["3:11: remap of '/mission/goal' matches no key used below (did you mean '/mission/goals'?)"]


def test_include_cycle_and_missing_include(tmp_path):
    write(tmp_path, "a.yaml", "root:\n  include: b.yaml\n")
    write(tmp_path, "b.yaml", "root:\n  type: Inverter\n  child:\n    include: a.yaml\n")
    assert [f"{d.file.split('/')[-1]}:{d.line}:{d.col}: {d.message}" for d in check(tmp_path / "a.yaml")] == [
        "b.yaml:4:14: include cycle: a.yaml -> b.yaml -> a.yaml"]
    write(tmp_path, "c.yaml", "root:\n  include: nowhere.yaml\n")
    (e,) = errors(tmp_path / "c.yaml")
    assert e.startswith("2:12: cannot read included file")


def test_errors_inside_included_file_name_that_file(tmp_path):
    write(tmp_path, "sub.yaml", "root:\n  type: Sequance\n  memory: false\n  children: [{type: Success}]\n")
    write(tmp_path, "main.yaml", "root:\n  type: Inverter\n  child: {include: sub.yaml}\n")
    (d,) = check(tmp_path / "main.yaml")
    assert (d.file.endswith("sub.yaml"), d.line, d.col) == (True, 2, 9)
    assert "did you mean 'Sequence'" in d.message


def test_parallel_policies(tmp_path):
    path = write(tmp_path, "t.yaml", """
        root:
          type: Parallel
          policy: SuccessOnSelected
          selected: [A, C]
          children: [{type: Success, name: A}, {type: Running, name: B}]
        """)
    assert errors(path) == ["2:3: Parallel 'Parallel': selected 'C' is not a child"]
    path.write_text(path.read_text().replace("[A, C]", "[A]"))
    root = load(path).build()
    root.tick_once()
    assert root.status == Status.SUCCESS


def test_constructor_error_is_reported_and_nothing_is_half_built(tmp_path):
    built = []

    class Fussy(RaceBehaviour):
        PARAMS = {"level": Param(int, 1)}
        KEYS = {"goals": Key("/mission/goals")}

        def __init__(self, name, remap=None, **params):
            super().__init__(name, remap, **params)
            built.append(name)
            if self.p.level > 5:
                raise ValueError("level must be at most 5 for this car")

        def update(self):
            return Status.SUCCESS

    registry = {**default_registry(), "Fussy": Fussy}
    path = write(tmp_path, "t.yaml", """
        root:
          type: Sequence
          memory: false
          children:
            - {type: Fussy, name: ok}
            - {type: Fussy, name: bad, level: 9}
        """)
    spec = load(path, registry)  # validation passes: the problem is semantic
    with pytest.raises(InputError) as exc:
        spec.build()
    assert str(exc.value) == f"{path}:6:7: Fussy 'bad': level must be at most 5 for this car"
    assert built == ["ok", "bad"]
    # the node that was built before the failure left no blackboard client behind
    clients = py_trees.blackboard.Blackboard.clients.values()
    assert "ok" not in clients and "bad" not in clients


def test_decorators_build_and_behave(tmp_path):
    path = write(tmp_path, "t.yaml", """
        root:
          type: Sequence
          memory: false
          children:
            - type: Inverter
              child: {type: Failure}
            - type: FailureIsSuccess
              child: {type: Failure}
            - type: Retry
              num_failures: 2
              child: {type: Success}
            - type: OneShot
              policy: on_completion
              child: {type: Success}
            - type: Timeout
              duration: 1.0
              child: {type: Running}
        """)
    root = load(path).build()
    clock = SimClock()
    clock.set(0.0)
    tree = py_trees.trees.BehaviourTree(root)
    tree.setup(clock=clock)
    tree.tick()
    assert root.status == Status.RUNNING
    clock.set(2.0)
    tree.tick()
    assert root.status == Status.FAILURE  # the clock-driven timeout fired on simulated time
    assert "timed out" in root.children[-1].feedback_message


def test_eternal_guard_condition_subtree(tmp_path):
    path = write(tmp_path, "t.yaml", """
        root:
          type: EternalGuard
          condition: {type: HaveGoals}
          child: {type: Running, name: Work}
        """)
    root = load(path).build()
    tree = py_trees.trees.BehaviourTree(root)
    tree.setup(clock=SimClock())
    writer = py_trees.blackboard.Client(name="guard-test")
    writer.register_key("/mission/goals", access=py_trees.common.Access.WRITE)
    writer.set("/mission/goals", [(1.0, 1.0)])
    tree.tick()
    assert (root.status, root.children[0].status) == (Status.RUNNING, Status.RUNNING)
    writer.set("/mission/goals", [])
    tree.tick()
    assert root.status == Status.FAILURE and root.children[0].status == Status.INVALID


def test_path_parameters_resolve_against_the_tree_file(tmp_path):
    from behaviors.base import Param as P

    class UsesMap(RaceBehaviour):
        PARAMS = {"map": P("path")}

        def update(self):
            return Status.SUCCESS

    registry = {**default_registry(), "UsesMap": UsesMap}
    (tmp_path / "trees").mkdir()
    (tmp_path / "maps").mkdir()
    (tmp_path / "maps" / "m.yaml").write_text("image: m.png\n")
    path = write(tmp_path, "trees/t.yaml", "root:\n  type: UsesMap\n  map: ../maps/m.yaml\n")
    leaf = load(path, registry).build()
    assert leaf.p.map == str((tmp_path / "maps" / "m.yaml").resolve())
    path.write_text("root:\n  type: UsesMap\n  map: ../maps/nope.yaml\n")
    (d,) = check(path, registry)
    assert (d.line, d.col) == (3, 8) and "no such file" in d.message


# --- tree arguments ---------------------------------------------------------------------------------
ARGS_TREE = """
name: args
args:
  map: maps/a.yaml
  speed: 1.5
root:
  type: Sequence
  memory: false
  children:
    - type: PlanPath
      map: $map
      centerline: lane.json
    - type: ConstantDrive
      speed: $speed
"""


def _files(tmp_path):
    (tmp_path / "maps").mkdir()
    for name in ("maps/a.yaml", "lane.json", "b.yaml"):
        (tmp_path / name).write_text("")


def _params(spec, kind):
    return next(n.params for n in spec.root.iterate() if n.kind.name == kind)


def test_tree_arguments_take_their_defaults_relative_to_the_tree_or_bound_values(tmp_path, monkeypatch):
    _files(tmp_path)
    path = write(tmp_path, "t.yaml", ARGS_TREE)
    spec = load(path)  # what `racetree check` resolves: the defaults, relative to the tree file
    assert _params(spec, "PlanPath")["map"] == str(tmp_path / "maps" / "a.yaml")
    assert _params(spec, "ConstantDrive")["speed"] == 1.5
    assert spec.args == {"map": "maps/a.yaml", "speed": 1.5}
    # bound at run time (racetree run --set): a relative path is from the working directory
    monkeypatch.chdir(tmp_path / "maps")
    spec = load(path, args={"map": "../b.yaml", "speed": 2.5})
    assert _params(spec, "PlanPath")["map"] == str(tmp_path / "b.yaml")
    assert _params(spec, "ConstantDrive")["speed"] == 2.5
    assert spec.args == {"map": "../b.yaml", "speed": 2.5}


def test_bad_tree_arguments_are_errors_with_positions(tmp_path):
    _files(tmp_path)
    path = write(tmp_path, "t.yaml", ARGS_TREE.replace("speed: $speed", "speed: $sped"))
    with pytest.raises(InputError) as exc:
        load(path, args={"mapp": "x.yaml"})
    assert str(exc.value).splitlines() == [
        f"{path}:2:1: --set mapp: the tree declares no argument 'mapp' (did you mean 'map'?) (arguments: map, speed)",
        f"{path}:13:14: '$sped' names no tree argument (did you mean 'speed'?) (arguments: map, speed)",
    ]
    good = write(tmp_path, "g.yaml", ARGS_TREE)
    with pytest.raises(InputError) as exc:
        load(good, args={"map": "nothere.yaml", "speed": 9.0}, args_base=tmp_path)
    assert str(exc.value).splitlines() == [
        f"{good}:10:12: PlanPath 'PlanPath': parameter 'map': no such file {tmp_path / 'nothere.yaml'} "
        "($map = 'nothere.yaml', --set)",
        f"{good}:13:14: ConstantDrive 'ConstantDrive': parameter 'speed' must be <= 4.0, got 9.0 ($speed = 9.0, --set)",
    ]
    bad = write(tmp_path, "b2.yaml", ARGS_TREE.replace("  speed: 1.5", "  speed: [1, 2]"))
    assert errors(bad) == ["4:10: tree argument 'speed' needs a default value (a number, string or true/false)",
                           "13:14: '$speed' names no tree argument (arguments: map)"]


def test_set_assignments_parse_typed_values_and_reject_malformed_ones():
    from racetree.loader import parse_assignments

    assert parse_assignments(["map=a/b.yaml", "speed=2.5", "fast=true", "n=3"]) == {
        "map": "a/b.yaml", "speed": 2.5, "fast": True, "n": 3}
    for bad in (["map"], ["=x"], ["a=1", "a=2"]):
        with pytest.raises(ValueError, match="--set"):
            parse_assignments(bad)
