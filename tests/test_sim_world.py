"""World files: the shipped worlds, a user's map_server map, and bad files rejected with positions."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from sim import worldgen
from sim.testing import box_world
from sim.world import WorldError, load_world, resolve_world

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def _length(points: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


def test_generated_track_is_a_200m_six_lane_track(tmp_path):
    world = load_world(worldgen.make_track(tmp_path / "track"))
    assert world.kind == "track"
    assert len(world.lane_lines) == 7  # inner edge, five separators, outer edge
    inner = world.lane_lines[0]
    # Lane 1's running line (0.2 m outside the inner line) is the 200 m lap.
    assert _length(inner) + 2 * np.pi * 0.2 == pytest.approx(200.0, abs=0.5)
    radii = [np.abs(line[:, 1]).max() for line in world.lane_lines]
    assert np.diff(radii) == pytest.approx(np.ones(6), abs=0.01)
    x, y, _ = world.start
    assert world.map.is_free_world(x, y)
    # The start is in lane 1 (the 200 m lap): between the first and second lines.
    assert radii[0] < abs(y) < radii[1]
    assert sorted(m.text for m in world.markings) == [str(k) for k in range(1, 7)]


def test_generated_city_has_the_course_features(tmp_path):
    world = load_world(worldgen.make_city(tmp_path / "city"))
    assert world.kind == "city"
    assert 100 <= _length(world.lane) <= 150
    assert len(world.traffic_lights) == 3 and len(world.stop_signs) >= 1
    assert len(world.pedestrians) >= 1 and len(world.crosswalks) >= 1
    for x, y in world.lane:
        assert world.map.is_free_world(x, y)
    for gx, gy in world.goals:
        assert world.map.is_free_world(gx, gy)


def test_shipped_worlds_match_the_generator(tmp_path):
    """maps/ holds what `python -m sim.worldgen` writes (regenerate after changing it)."""
    worldgen.main([str(tmp_path)])
    for name in ("track", "city"):
        shipped = resolve_world(name).parent
        for f in (tmp_path / name).iterdir():
            assert (shipped / f.name).read_bytes() == f.read_bytes(), f"maps/{name}/{f.name} is stale"
    if worldgen.make_basement(tmp_path / "b") is None:
        return  # no course data here (../shared): nothing generated, the shipped file just names it
    # the basement names the course data by path relative to itself: same world, other paths
    ours, shipped = load_world(tmp_path / "basement" / "world.yaml"), load_world(resolve_world("basement"))
    assert (ours.map_file, ours.lane_file) == (shipped.map_file, shipped.lane_file)
    assert (ours.traffic_lights, ours.stop_signs, ours.goals, ours.start) == (
        shipped.traffic_lights, shipped.stop_signs, shipped.goals, shipped.start), "maps/basement is stale"


def test_the_basement_world_names_the_course_data_and_is_drivable(shared_data, tmp_path):
    world = load_world(resolve_world("basement"))
    base = shared_data / "stata_basement"
    assert world.map_file == (base / "stata_basement.yaml").resolve()  # by path: not copied into maps/
    assert not list(resolve_world("basement").parent.glob("*.png"))
    measured = json.loads((base / "stop_lights.json").read_text())["traffic_lights"]
    assert [(lt.x, lt.y) for lt in world.traffic_lights] == [(m["x"], m["y"]) for m in measured]
    assert len(world.stop_signs) == 1 and len(world.pedestrians) == 1 and len(world.crosswalks) == 1
    for x, y in [*world.goals, world.start[:2], *world.pedestrians[0].path]:
        assert world.map.is_free_world(x, y), (x, y)
    assert worldgen.make_basement(tmp_path / "none", data=tmp_path / "absent") is None  # skipped cleanly
    assert not (tmp_path / "none").exists()


def test_user_map_server_map(tmp_path):
    base = DATA / "stata_basement"
    if not (base / "stata_basement.yaml").exists():
        pytest.skip("course data not present")
    lights = json.loads((base / "stop_lights.json").read_text())["traffic_lights"]
    lane = json.loads((base / "full-lane.traj").read_text())["points"]
    doc = "\n".join([
        f"map: {base / 'stata_basement.yaml'}",
        f"lane: {base / 'full-lane.traj'}",
        f"start: {{x: {lane[0]['x']}, y: {lane[0]['y']}, yaw: 1.3}}",
        "traffic_lights:",
        *[f"  - {{x: {lt['x']}, y: {lt['y']}, yaw: 0.0, red_s: 5, green_s: 5}}" for lt in lights],
    ])
    path = tmp_path / "basement.yaml"
    path.write_text(doc + "\n")
    world = load_world(path)
    assert world.map.shape == (1300, 1730)
    assert len(world.lane) == 10 and len(world.traffic_lights) == 3
    assert world.kind == "city"
    # The whole simulator runs on it (a rotated map origin): drive 1 s up the first corridor.
    from sim.engine import SimConfig, Simulation

    sim = Simulation(world, SimConfig(seed=0))
    samples = sim.start()
    for k in range(1, 51):
        sim.command(1.0, 0.0)
        samples += sim.advance(k * 0.02)
    assert {s.channel for s in samples} == {"scan", "image", "odom", "pose"}
    assert sim.scorer.counts()["collisions"] == 0
    scan = next(s.value for s in samples if s.channel == "scan")
    assert np.isfinite(scan.ranges).sum() > 500  # corridor walls around the start


BAD = [
    ("map: room.yaml\nlane: lane.json\nstart: {x: 2, y: 3, yaw: 0}\nstop_signs:\n  - {x: 1, y: two, yaw: 0}\n",
     r":5:15: stop_signs\[0\] y must be a finite number"),
    ("map: room.yaml\nlane: lane.json\n", r":1:1: a world is missing 'start'"),
    ("map: nothere.yaml\nlane: lane.json\nstart: {x: 2, y: 3, yaw: 0}\n", r":1:6: map file not found"),
    ("map: room.yaml\nlane: lane.json\nstart: {x: 2, y: 3, yaw: 0}\ntraffic_light: []\n",
     r":4:1: unknown key 'traffic_light'"),
    ("map: room.yaml\nlane: lane.json\nstart: {x: 0.1, y: 0.1, yaw: 0}\n", r":3:8: start .* not on a free cell"),
    ("map: room.yaml\nlane: lane.json\nstart: {x: 2, y: 3, yaw: 0\n", r":4:1: YAML syntax error"),
    ("map: room.yaml\nlane: lane.json\nstart: {x: 2, y: 3, yaw: 0}\npedestrians:\n"
     "  - {path: [[1, 1], [5, 1]], speed: 1.0, period_s: 3}\n", r":5:52: period_s 3 is too short"),
    ("map: room.yaml\nlane: lane.json\nstart: {x: 2, y: 3, yaw: 0}\ntraffic_lights:\n"
     "  - {x: 1, y: 1, yaw: 0, red_s: -1, green_s: 2}\n", r":5:33: red_s must be >= 0"),
]


@pytest.mark.parametrize(("text", "expected"), BAD)
def test_bad_world_files_name_line_and_column(tmp_path, text, expected):
    box_world(tmp_path)
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(WorldError) as err:
        load_world(path)
    assert re.search(re.escape(str(path)) + expected, str(err.value)), str(err.value)


def test_every_problem_is_reported_at_once(tmp_path):
    box_world(tmp_path)
    path = tmp_path / "bad.yaml"
    path.write_text("map: room.yaml\nlane: gone.json\nstart: {x: 2, y: 3, yaw: north}\n")
    with pytest.raises(WorldError) as err:
        load_world(path)
    assert len(err.value.problems) == 2
    assert ":2:7: lane file not found" in str(err.value) and ":3:26: start yaw" in str(err.value)


def test_corrupt_lane_file_is_named(tmp_path):
    box_world(tmp_path)
    (tmp_path / "lane.json").write_text('{"points": [{"x": 1}]}')
    with pytest.raises(WorldError, match=r"world.yaml:2:7: cannot load lane: .*lane.json"):
        load_world(tmp_path / "world.yaml")


def test_traffic_light_cycle_and_pedestrian_timetable():
    from sim.world import Pedestrian, TrafficLight

    light = TrafficLight(0, 0, 0, red_s=3.0, green_s=2.0, phase_s=1.0, amber_s=0.0)
    assert [light.is_red(t) for t in (0.0, 1.9, 2.1, 3.9, 4.1)] == [True, True, False, False, True]
    # red, green, then amber (3 s by default) before the next red; amber is not red
    light = TrafficLight(0, 0, 0, red_s=3.0, green_s=2.0, phase_s=1.0)
    assert light.cycle_s == 8.0
    assert [light.state(t) for t in (0.0, 1.9, 2.1, 3.9, 4.1, 6.9, 7.1)] == \
        ["red", "red", "green", "green", "amber", "amber", "red"]
    assert not light.is_red(5.0)
    ped = Pedestrian(np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 1.0]]), speed=1.0, period_s=8.0)
    assert ped.length == pytest.approx(3.0)
    assert ped.position(0.0) == pytest.approx((0.0, 0.0))
    assert ped.position(2.5) == pytest.approx((2.0, 0.5))
    assert ped.position(3.5) == pytest.approx((2.0, 1.0))  # waits at the far end
    assert ped.position(5.0) == pytest.approx((2.0, 0.0))  # walking back
    assert ped.position(7.5) == pytest.approx((0.0, 0.0))
    assert ped.position(10.5) == pytest.approx((2.0, 0.5))  # the next period


def test_camera_walls_follow_a_rotated_map(tmp_path):
    """The floor texture's walls agree with the occupancy grid when the map's origin is rotated."""
    from sim.camera import WALL_BGR, Camera
    from skills.maps import OccupancyMap, save_centerline, save_map

    occupied = np.zeros((120, 200), dtype=bool)
    occupied[:, :10] = occupied[:, -10:] = occupied[:10, :] = occupied[-10:, :] = True
    occupied[50:70, 100:104] = True
    save_map(OccupancyMap.from_grid(occupied, 0.05, (3.0, -1.0, 2.5)), tmp_path / "rot.yaml")
    m = OccupancyMap.from_grid(occupied, 0.05, (3.0, -1.0, 2.5))
    cx, cy = m.cell_to_world(60, 60)
    save_centerline(np.array([[cx, cy], [cx + 0.1, cy]]), tmp_path / "lane.json")
    (tmp_path / "w.yaml").write_text(f"map: rot.yaml\nlane: lane.json\nstart: {{x: {cx}, y: {cy}, yaw: 0}}\n")
    world = load_world(tmp_path / "w.yaml")
    cam = Camera(world)
    rng = np.random.default_rng(0)
    rows, cols = rng.integers(0, 120, 400), rng.integers(0, 200, 400)
    xs, ys = m.cell_to_world(rows, cols)
    tex = cam.world_to_texture(xs, ys)
    disagree = 0
    for (u, v), r, c in zip(tex, rows, cols, strict=True):
        is_wall = tuple(cam.texture[int(round(v)), int(round(u))]) == WALL_BGR
        disagree += is_wall != bool(occupied[r, c])
    assert disagree <= 8  # only cells on a wall's edge may go either way


def test_lights_and_pedestrians_vary_with_the_seed_and_seed_0_is_the_file():
    from sim.world import vary_traffic

    world = load_world(resolve_world("city"))
    assert vary_traffic(world, 0) is world
    a, b, again = vary_traffic(world, 1), vary_traffic(world, 2), vary_traffic(world, 1)
    phases = lambda w: ([lt.phase_s for lt in w.traffic_lights], [p.phase_s for p in w.pedestrians])  # noqa: E731
    assert phases(a) == phases(again)  # a function of the seed
    assert phases(a) != phases(b) and phases(a) != phases(world)
    assert [lt.red_s for lt in a.traffic_lights] == [lt.red_s for lt in world.traffic_lights]  # only the phase moves
