"""LiDAR pedestrians: clusters, tracks, who is in the lane, and the YieldToPedestrian leaf."""

import math

import numpy as np
import py_trees
import pytest
from py_trees.common import Access, Status

from behaviors.pedestrians import YieldToPedestrian
from behaviors.proposals import Priority, Proposal
from bridges.types import Odometry, Scan
from racetree.arbiter import Arbiter
from racetree.bus import Events
from racetree.clock import SimClock
from skills.pedestrians import Tracker, clusters, in_the_way, scan_points, to_map

ANGLES = np.linspace(-3 * math.pi / 4, 3 * math.pi / 4, 1081)
STEP = float(ANGLES[1] - ANGLES[0])


def scene(posts, wall_y=None):
    """Ranges from the origin heading +x: round posts [(x, y, r)] and a wall along y = wall_y."""
    c, s = np.cos(ANGLES), np.sin(ANGLES)
    r = np.full(ANGLES.shape, np.inf)
    if wall_y is not None:
        with np.errstate(divide="ignore", invalid="ignore"):
            t = wall_y / s
        r = np.where((t > 0) & (t < 20), t, r)
    for cx, cy, rad in posts:
        b = -cx * c - cy * s
        disc = b * b - (cx * cx + cy * cy - rad * rad)
        t = -b - np.sqrt(np.maximum(disc, 0))
        r = np.where((disc >= 0) & (t > 0) & (t < r), t, r)
    return r.astype(np.float32)


def test_clusters_keep_person_sized_runs_and_drop_walls():
    pts = scan_points(scene([(3.0, 0.5, 0.25), (2.0, -1.0, 0.2)], wall_y=2.0), ANGLES)
    found = clusters(pts, gap=0.2, min_points=3, max_width=0.9)
    centres = sorted((c.x, c.y) for c in found)
    assert len(found) == 2 and all(c.width < 0.6 for c in found)  # the wall is gone
    # the centres of the visible (near) sides of the posts
    np.testing.assert_allclose(centres, [(1.9, -0.95), (2.85, 0.45)], atol=0.1)
    assert clusters(np.empty((0, 2))) == []


def test_to_map_rotates_then_translates():
    np.testing.assert_allclose(to_map(np.array([[1.0, 0.0]]), 2.0, 3.0, math.pi / 2), [[2.0, 4.0]], atol=1e-12)


def test_tracker_gives_a_walker_its_velocity_and_a_post_none():
    tr = Tracker(min_travel=0.4)
    for k in range(20):
        t = 0.025 * k
        tr.update(t, np.array([[5.0, -1.0 + 0.8 * t], [3.0, 2.0 + 0.003 * (-1) ** k]]))
    walker, post = sorted(tr.tracks, key=lambda x: x.x, reverse=True)
    assert walker.vy == pytest.approx(0.8, abs=0.02) and abs(walker.vx) < 0.02
    assert post.speed < 0.1 and not tr.is_person(post)
    assert not tr.is_person(walker)  # 0.38 m so far
    tr.update(0.6, np.array([[5.0, -1.0 + 0.8 * 0.6]]))
    assert tr.is_person(walker)
    tr.update(1.5, np.empty((0, 2)))  # not seen for 0.9 s: forgotten
    assert tr.tracks == []


def test_in_the_way_standing_entering_and_passing_by():
    from skills.pedestrians import Track
    lane = np.array([[0.0, 0.0], [5.0, 0.0]])
    standing = Track(1, 3.0, 0.2)
    entering = Track(2, 2.0, -1.5, vx=0.0, vy=0.8)  # in the lane in about 1.1 s
    leaving = Track(3, 4.0, -1.0, vx=0.0, vy=-0.8)
    behind = Track(4, -1.0, 0.0)
    way = in_the_way([standing, entering, leaving, behind], lane, 0.6, horizon=2.0)
    assert [(w.track_id, w.standing) for w in way] == [(2, False), (1, True)]
    assert way[0].distance == pytest.approx(2.0, abs=0.1)
    assert in_the_way([entering], lane, 0.6, horizon=0.5) == []  # not within half a second


@pytest.fixture
def rig():
    return make_rig()


def make_rig(**params):
    py_trees.blackboard.Blackboard.clear()
    clock = SimClock()
    clock.set(0.0)
    arbiter = Arbiter(clock)
    node = YieldToPedestrian(name="yield", lidar_x=0.0, clear_s=0.5, **params)
    node.setup(clock=clock, arbiter=arbiter)
    w = py_trees.blackboard.Client(name="writer")
    for key in ("/sensors/scan", "/sensors/scan_received", "/sensors/pose", "/sensors/pose_received",
                "/sensors/odom", "/mission/path"):
        w.register_key(key, access=Access.WRITE)
        w.set(key, None)
    w.set("/mission/path", np.array([[0.0, 0.0], [20.0, 0.0]]))
    return node, w, clock, arbiter


def step(node, w, clock, t, posts, car_x=0.0, speed=0.0):
    clock.set(t)
    w.set("/sensors/scan", Scan(t, float(ANGLES[0]), STEP, 0.02, 30.0, scene([(x - car_x, y, 0.25) for x, y in posts],
                                                                             wall_y=-2.0)))
    w.set("/sensors/scan_received", t)
    w.set("/sensors/pose", Odometry(t, car_x, 0.0, 0.0, speed))
    w.set("/sensors/pose_received", t)
    w.set("/sensors/odom", Odometry(t, car_x, 0.0, 0.0, speed))
    node.tick_once()
    return node.status


def test_yield_stops_for_a_crossing_pedestrian_and_lets_the_car_go_when_clear(rig):
    node, w, clock, arbiter = rig
    node.events = Events(None, clock)
    # a pillar that never moves, 1 m right of the lane and 3 m ahead: not a person
    for k in range(40):
        assert step(node, w, clock, 0.025 * k, [(3.0, -1.0)]) == Status.FAILURE
    # a person walks from 1.6 m left of the lane across it, 1.6 m ahead of the car (the standoff)
    t0, status = 1.0, None
    for k in range(200):
        t = t0 + 0.025 * k
        y = 1.6 - 0.7 * (t - t0)
        status = step(node, w, clock, t, [(3.0, -1.0), (1.6, y)])
        if status == Status.RUNNING:
            break
    assert status == Status.RUNNING and y > 0.25  # stopped before the person was in the lane
    d = arbiter.decide()
    assert (d.speed, d.priority, d.reason) == (0.0, Priority.TRAFFIC, "yielding to pedestrian")
    assert node.read("pedestrian")["distance"] == pytest.approx(1.6 - 0.25, abs=0.2)
    assert [e["type"] for e in node.events.recent] == ["stopped_for"]
    assert node.events.recent[0]["position"][0] == pytest.approx(1.6 - 0.2, abs=0.15)
    # it goes on across; the car waits until it is out and clear_s has passed
    while y > -1.6:
        t += 0.025
        y = 1.6 - 0.7 * (t - t0)
        status = step(node, w, clock, t, [(3.0, -1.0), (1.6, max(y, -1.6))])
        if abs(y) < 0.5:
            assert status == Status.RUNNING
    for _ in range(40):
        t += 0.025
        status = step(node, w, clock, t, [(3.0, -1.0), (1.6, -1.6)])
    assert status == Status.FAILURE and node.read("pedestrian") is None
    assert [e["type"] for e in node.events.recent] == ["stopped_for", "yield_clear"]


def test_yield_slows_the_car_towards_a_person_far_ahead_and_keeps_the_mission_steering(rig):
    node, w, clock, arbiter = rig
    for k in range(30):  # someone standing in the lane 4.5 m ahead, who walked there
        t = 0.025 * k
        status = step(node, w, clock, t, [(4.5, max(0.0, 1.0 - 1.0 * t))], speed=2.0)
    assert status == Status.FAILURE and node.feedback_message.startswith("slowing")
    arbiter.propose(Proposal(3.0, 0.1, int(Priority.MISSION), "following route", "follow"))
    d = arbiter.decide()
    assert d.steering_angle == 0.1 and d.speed == pytest.approx(math.sqrt(2 * 1.5 * (4.25 - 1.3)), abs=0.2)
    # the car got to the standoff: now it is a stop
    status = step(node, w, clock, t + 0.025, [(4.5, 0.0)], car_x=3.0, speed=0.3)
    assert status == Status.RUNNING and arbiter.decide().speed == 0.0


def pillar_map(tmp_path, cx, cy, radius):
    """A map_server map, 20 m square from (-5, -5), free but for a round pillar."""
    from skills.maps import OccupancyMap, save_map
    res = 0.05
    yy, xx = np.mgrid[0:400, 0:400]
    occupied = np.hypot(-5.0 + (xx + 0.5) * res - cx, -5.0 + (yy + 0.5) * res - cy) <= radius
    return str(save_map(OccupancyMap.from_grid(occupied, res, (-5.0, -5.0, 0.0)), tmp_path / "pillar.yaml"))


def drive_past_a_big_pillar(node, w, clock):
    """The car drives by a 0.8 m pillar at 1.2 m/s: the side of it in view, and so the centre of
    its returns, slides along it by more than ``min_travel``."""
    statuses = []
    for k in range(100):
        t = 0.05 * k
        clock.set(t)
        car_x = 1.2 * t
        w.set("/sensors/scan", Scan(t, float(ANGLES[0]), STEP, 0.02, 30.0, scene([(4.0 - car_x, -0.9, 0.4)])))
        w.set("/sensors/scan_received", t)
        w.set("/sensors/pose", Odometry(t, car_x, 0.0, 0.0, 1.2))
        w.set("/sensors/pose_received", t)
        w.set("/sensors/odom", Odometry(t, car_x, 0.0, 0.0, 1.2))
        node.tick_once()
        statuses.append(node.status)
    return statuses


def test_a_mapped_pillar_whose_outline_slides_is_not_a_person_but_a_walker_beside_it_is(tmp_path):
    assert Status.RUNNING in drive_past_a_big_pillar(*make_rig()[:3])  # without the map: a false person
    mapped = str(pillar_map(tmp_path, 4.0, -0.9, 0.4))
    node, w, clock, arbiter = make_rig(map=mapped)
    assert Status.RUNNING not in drive_past_a_big_pillar(node, w, clock)
    # with the map, someone walking into the lane right beside the pillar is still waited for
    node, w, clock, arbiter = make_rig(map=mapped)
    node.events = Events(None, clock)
    for k in range(80):
        t = 0.025 * k
        step(node, w, clock, t, [(4.0, -0.9 + 0.02), (3.2, -1.4 + 0.7 * t)])
        if node.events.recent:
            break
    assert node.events.recent[0]["what"] == "pedestrian" and node.feedback_message.startswith("slowing")
    assert node.events.recent[0]["position"][0] == pytest.approx(3.2 - 0.2, abs=0.15)


def test_pose_at_moves_along_a_straight_line_and_an_arc():
    from skills.pedestrians import pose_at
    np.testing.assert_allclose(pose_at(1.0, 2.0, math.pi / 2, 3.0, 0.0, -0.03), (1.0, 2.0 - 0.09, math.pi / 2),
                               atol=1e-12)
    # a quarter circle of radius 2 to the left, from heading +x
    np.testing.assert_allclose(pose_at(0.0, 0.0, 0.0, 1.0, 0.5, math.pi), (2.0, 2.0, math.pi / 2), atol=1e-9)


def test_scan_in_map_is_bit_for_bit_scan_points_to_map_and_the_floor_lookup():
    """The one-pass kernel against the numpy functions it replaced in YieldToPedestrian, on the
    city map (rotated origins too) and scans with every kind of non-return."""
    from bridges.types import _angles
    from skills.maps import OccupancyMap, load_map
    from skills.pedestrians import scan_in_map
    from skills.safety import BeamDirections

    city = load_map("maps/city/city.yaml")
    turned = OccupancyMap(city.grid, city.resolution, (city.origin[0] + 1.3, city.origin[1] - 0.7, 0.4))
    grids = {id(city): (city.free, city.inflated_free(0.15))}
    grids[id(turned)] = grids[id(city)]
    rng = np.random.default_rng(12)
    dirs = BeamDirections()
    for k in range(200):
        n = 1081 if k % 5 else int(rng.integers(1, 50))
        angles = _angles(-2.35619, 4.71239 / 1080, n)
        ranges = rng.uniform(0.0, 12.0, n).astype(np.float32 if k % 2 else np.float64)
        bad = rng.random(n) < 0.3 * rng.random()
        ranges[bad] = rng.choice([np.inf, -np.inf, np.nan, 0.01], bad.sum())
        if k % 4 == 1:
            ranges.flags.writeable = False  # a decoded scan: float32, read-only, taken by the kernel as it is
        pose = (float(rng.uniform(-1.0, 20.0)), float(rng.uniform(-1.0, 20.0)), float(rng.uniform(-4.0, 4.0)))
        floor = (None, city, turned)[k % 3]
        cells = None if floor is None else grids[id(floor)][k % 2]
        rmin, reach, xo = float(rng.choice([0.0, 0.05])), float(rng.uniform(2.0, 30.0)), float(rng.choice([0.0, 0.27]))
        want = to_map(scan_points(ranges, angles, rmin, reach, xo), *pose)
        if floor is not None:
            want = want[floor.lookup(cells, want[:, 0], want[:, 1])]
        for directions in (dirs.of(angles), None):
            got = scan_in_map(ranges, angles, rmin, reach, xo, pose, directions, floor, cells)
            assert got.shape == want.shape and got.dtype == want.dtype and got.tobytes() == want.tobytes()


def test_clusters_in_one_pass_are_the_numpy_formulation_bit_for_bit():
    """Walls, people, single returns and NaN runs: the same clusters, centres and widths to the bit."""
    from skills.pedestrians import clusters_reference

    rng = np.random.default_rng(4)
    for trial in range(300):
        n = int(rng.integers(0, 300))
        pts = np.cumsum(rng.normal(size=(n, 2)) * rng.uniform(0.01, 0.3), axis=0) + rng.normal(size=2) * 10
        if trial % 11 == 0 and n > 3:
            pts[rng.integers(0, n)] = np.nan
        gap, min_points, max_width = float(rng.uniform(0.05, 0.4)), int(rng.integers(1, 5)), float(rng.uniform(0.1, 2))
        got, want = clusters(pts, gap, min_points, max_width), clusters_reference(pts, gap, min_points, max_width)
        assert [(c.x.hex(), c.y.hex(), c.width.hex(), c.n) for c in got] == \
            [(c.x.hex(), c.y.hex(), c.width.hex(), c.n) for c in want]
