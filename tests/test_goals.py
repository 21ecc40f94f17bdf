"""Goal messages: accepted whole or rejected with a reason."""

import json
import math

import pytest

from racetree.goals import GoalCommand, GoalError, goal_message, parse_goal_message


def test_replace_append_cancel():
    assert parse_goal_message(b'{"goals": [[1, 2], [3.5, -4]]}') == GoalCommand("replace", ((1.0, 2.0), (3.5, -4.0)))
    assert parse_goal_message(b'{"goals": [[1, 2]], "mode": "append"}').mode == "append"
    assert parse_goal_message(b'{"cancel": true}') == GoalCommand("cancel")
    assert parse_goal_message(goal_message([(1, 2)])) == GoalCommand("replace", ((1.0, 2.0),))


@pytest.mark.parametrize("payload, reason", [
    (b"not json", "not JSON"),
    (b"\xff\xfe", "not UTF-8"),
    (b"[1, 2]", "expected a JSON object"),
    (b'{"goals": [[1, 2]], "speed": 3}', "unknown field(s) ['speed']"),
    (b'{"goals": [[1, 2, 3]]}', "goal 0 must be [x, y]"),
    (b'{"goals": [[1, "2"]]}', "goal 0 must be [x, y]"),
    (b'{"goals": [[true, 2]]}', "goal 0 must be [x, y]"),
    (b'{"goals": [[NaN, 2]]}', "NaN is not a valid coordinate"),
    (b'{"goals": [[1, Infinity]]}', "Infinity is not a valid coordinate"),
    (b'{"goals": [[1e400, 0]]}', "goal 0 is not finite"),
    (b'{"goals": [[1e6, 0]]}', "from the map origin"),
    (b'{"goals": []}', "is empty"),
    (b'{"goals": {"x": 1}}', "must be a list"),
    (b'{"mode": "append"}', 'missing "goals"'),
    (b'{"goals": [[1, 2]], "mode": "prepend"}', "mode must be replace or append"),
    (b'{"cancel": false}', "cancel must be sent alone"),
    (json.dumps({"goals": [[0, 0]] * 101}).encode(), "too many goals: 101"),
    (b" " * 70000, "the limit is 65536"),
])
def test_rejections_say_why(payload, reason):
    with pytest.raises(GoalError) as exc:
        parse_goal_message(payload)
    assert reason in str(exc.value)


def test_pose_arrays_replace_append_and_cancel_by_their_frame():
    from racetree.goals import pose_array_command

    assert pose_array_command("map", [(-2.9, 23.2), (1.0, 2.0)]) == GoalCommand("replace", ((-2.9, 23.2), (1.0, 2.0)))
    assert pose_array_command("", [(1.0, 2.0)]).mode == "replace"
    assert pose_array_command("map:append", [(1.0, 2.0)]) == GoalCommand("append", ((1.0, 2.0),))
    assert pose_array_command("append", [(1.0, 2.0)]).mode == "append"
    assert pose_array_command("map", []) == GoalCommand("cancel")
    for frame, points, why in (("odom", [(1.0, 2.0)], "must be in the map frame"),
                               ("map", [(math.nan, 0.0)], "not finite"),
                               ("map", [(2e4, 0.0)], "from the map origin"),
                               ("map", [(1.0, 1.0)] * 101, "too many goals")):
        with pytest.raises(GoalError, match=why):
            pose_array_command(frame, points)
