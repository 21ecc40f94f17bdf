"""Each infraction kind, legs and laps scored from hand-made trajectories; determinism of a run."""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest

from sim import worldgen
from sim.car import CarState
from sim.engine import SimConfig, Simulation
from sim.scoring import Scorer
from sim.testing import box_world
from sim.world import load_world, save_lane_lines

DT = 0.01


def _drive(scorer: Scorer, states, t0: float = 0.0, colliding=None, peds=(), reds=()):
    """Feed (x, y, yaw, speed) states at DT intervals; returns the time after the last one."""
    t = t0
    for k, (x, y, yaw, v) in enumerate(states):
        scorer.update(t, CarState(x, y, yaw, v), bool(colliding and colliding(k)), list(peds), list(reds))
        t += DT
    return t


def _straight(x0, x1, y, v=1.0, yaw=0.0):
    n = int(abs(x1 - x0) / (v * DT))
    return [(x0 + (x1 - x0) * k / n, y, yaw, v) for k in range(n + 1)]


@pytest.fixture()
def room(tmp_path):
    return load_world(box_world(tmp_path, size=(12.0, 6.0), start=(1.5, 3.0, 0.0),
                                lane=np.array([[0.5, 3.5], [12.5, 3.5]])))


def test_track_lane_breach_counts_each_excursion(tmp_path):
    save_lane_lines([np.array([[0.5, y], [12.5, y]]) for y in (2.5, 3.5)], tmp_path / "lines.json")
    world = load_world(box_world(tmp_path, size=(12.0, 6.0), start=(1.5, 3.0, 0.0),
                                 extra={"lane_lines": "lines.json"}))
    assert world.kind == "track"
    sc = Scorer(world, [])
    t = _drive(sc, _straight(1.0, 3.0, 3.0))
    assert sc.counts()["lane_breaches"] == 0
    t = _drive(sc, _straight(3.0, 4.0, 3.36), t)  # left edge at 3.51: over the line
    t = _drive(sc, _straight(4.0, 5.0, 3.0), t)
    assert sc.counts()["lane_breaches"] == 1
    _drive(sc, _straight(5.0, 6.0, 2.64), t)  # right edge at 2.49
    assert sc.counts()["lane_breaches"] == 2


def test_city_centerline_breach(room):
    assert room.kind == "city"
    sc = Scorer(room, [])
    t = _drive(sc, _straight(1.0, 4.0, 3.5 - 0.3175))  # the course's offset is clear of the line
    assert sc.counts()["lane_breaches"] == 0
    _drive(sc, _straight(4.0, 5.0, 3.4), t)
    assert sc.counts()["lane_breaches"] == 1


def test_collisions_count_contacts_not_steps(room):
    sc = Scorer(room, [])
    states = _straight(1.0, 3.0, 3.0)
    _drive(sc, states, colliding=lambda k: 50 <= k < 120 or 130 <= k < 140)  # a 0.1 s gap: same contact
    assert sc.counts()["collisions"] == 1
    sc2 = Scorer(room, [])
    _drive(sc2, states, colliding=lambda k: 20 <= k < 40 or 120 <= k < 140)
    assert sc2.counts()["collisions"] == 2


def _with_light(tmp_path, red_s, green_s):
    extra = {"traffic_lights": [{"x": 6.0, "y": 2.0, "yaw": math.pi, "red_s": red_s, "green_s": green_s}]}
    return load_world(box_world(tmp_path, size=(12.0, 6.0), start=(1.5, 3.0, 0.0), extra=extra))


@pytest.mark.parametrize(("red", "heading", "expected"), [(True, 0.0, 1), (False, 0.0, 0), (True, math.pi, 0)])
def test_red_light(tmp_path, red, heading, expected):
    world = _with_light(tmp_path, 100.0 if red else 0.0, 100.0)
    sc = Scorer(world, [])
    states = _straight(3.0, 9.0, 2.7) if heading == 0.0 else _straight(9.0, 3.0, 2.7, yaw=math.pi)
    _drive(sc, states, reds=[world.traffic_lights[0].is_red(0.0)])
    assert sc.counts()["red_light_violations"] == expected


def _stop_then_go(stop_x: float | None):
    states = []
    if stop_x is None:
        return _straight(3.0, 9.0, 2.7)
    states += _straight(3.0, stop_x, 2.7)
    states += [(stop_x, 2.7, 0.0, 0.0)] * 30  # 0.3 s standing still
    states += _straight(stop_x, 9.0, 2.7)
    return states


@pytest.mark.parametrize(("stop_x", "expected"), [(5.25, 0), (5.45, 0), (None, 1), (5.8, 1), (4.0, 1)])
def test_stop_sign_requires_a_full_stop_half_to_one_metre_before(tmp_path, stop_x, expected):
    """base_link must stand still 0.5-1.0 m before the sign's line (sign at x = 6)."""
    extra = {"stop_signs": [{"x": 6.0, "y": 2.0, "yaw": math.pi}]}
    world = load_world(box_world(tmp_path, size=(12.0, 6.0), start=(1.5, 3.0, 0.0), extra=extra))
    sc = Scorer(world, [])
    _drive(sc, _stop_then_go(stop_x))
    assert sc.counts()["stop_sign_violations"] == expected


def test_a_scorer_started_past_a_line_counts_no_crossing(tmp_path):
    """A soak's next mission starts a fresh scorer where the last one ended, maybe past a line."""
    extra = {"stop_signs": [{"x": 6.0, "y": 2.0, "yaw": math.pi}],
             "traffic_lights": [{"x": 8.0, "y": 2.0, "yaw": math.pi, "red_s": 100.0, "green_s": 100.0}]}
    world = load_world(box_world(tmp_path, size=(12.0, 6.0), start=(1.5, 3.0, 0.0), extra=extra))
    sc = Scorer(world, [])
    _drive(sc, _straight(8.0, 9.0, 2.7), reds=[True])  # the front is past both lines from the first step
    assert sc.counts()["stop_sign_violations"] == 0 and sc.counts()["red_light_violations"] == 0
    sc = Scorer(world, [])
    _drive(sc, _straight(3.0, 9.0, 2.7), reds=[True])  # crossing them still counts
    assert sc.counts()["stop_sign_violations"] == 1 and sc.counts()["red_light_violations"] == 1


def test_pedestrian_collision(room):
    sc = Scorer(room, [])
    _drive(sc, _straight(1.0, 3.0, 3.0), peds=[(2.6, 3.3, 0.25)])
    assert sc.counts()["pedestrian_collisions"] == 1
    sc2 = Scorer(room, [])
    _drive(sc2, _straight(1.0, 3.0, 3.0), peds=[(2.6, 3.8, 0.25)])  # passes 0.4 m clear
    assert sc2.counts()["pedestrian_collisions"] == 0


def test_legs_in_order_and_return_to_start(room):
    goals = [(5.0, 3.3), (9.0, 3.0), (1.5, 3.0)]
    sc = Scorer(room, goals)
    t = _drive(sc, _straight(1.5, 9.5, 3.0))
    assert sc.legs_completed == 2 and not sc.done
    _drive(sc, _straight(9.5, 1.4, 3.0, yaw=math.pi), t)
    rep = sc.report(sim_time=20.0, wall_time=2.0, seed=7)
    assert rep["completed"] and rep["returned_to_start"]
    assert rep["legs_completed"] == rep["legs_total"] == 3
    assert rep["lap_times_s"] == pytest.approx([3.1, 3.9, 8.5], abs=0.02)  # within 0.5 m of each goal
    assert set(rep) == {"completed", "legs_completed", "legs_total", "returned_to_start", "lap_times_s",
                        "infractions", "sim_time_s", "wall_time_s", "realtime_factor", "seed"}
    assert rep["realtime_factor"] == 10.0


def test_laps_on_the_track(tmp_path):
    world = load_world(worldgen.make_track(tmp_path / "track"))
    sc = Scorer(world, [], laps=2)
    lane = world.lane
    seg = np.linalg.norm(np.diff(lane, axis=0), axis=1)
    s_at = np.concatenate([[0.0], np.cumsum(seg)])
    v = 4.0
    total = s_at[-1]
    t = 0.0
    for _lap in range(2):
        for s in np.arange(0.0, total, v * 0.02):
            x, y = np.interp(s, s_at, lane[:, 0]), np.interp(s, s_at, lane[:, 1])
            k = min(np.searchsorted(s_at, s, side="right") - 1, len(seg) - 1)
            yaw = math.atan2(lane[k + 1, 1] - lane[k, 1], lane[k + 1, 0] - lane[k, 0])
            sc.update(t, CarState(float(x), float(y), yaw, v), False)
            t += 0.02
    sc.update(t, CarState(float(lane[0, 0]) + 0.01, float(lane[0, 1]), 0.0, v), False)
    assert sc.lap_times == pytest.approx([total / v, total / v], abs=0.05)
    assert sc.done and sc.returned_to_start
    assert sc.counts()["lane_breaches"] == 0


def _run(world, seed: int, seconds: float = 1.0):
    sim = Simulation(world, SimConfig(seed=seed, goals=((3.0, 3.0),)))
    digest = hashlib.sha256()
    samples = sim.start()
    t = 0.0
    while t < seconds - 1e-9:
        for smp in samples:
            v = smp.value
            digest.update(v.ranges.tobytes() if smp.channel == "scan" else
                          v.pixels.tobytes() if smp.channel == "image" else np.array([v.x, v.y, v.yaw]).tobytes())
        sim.command(1.5, 0.2 * math.sin(3 * t))
        t = round(t + 0.02, 6)
        samples = sim.advance(t)
    return sim.report(wall_time=1.0), digest.hexdigest()


def test_same_seed_same_run(room):
    a, da = _run(room, 11)
    b, db = _run(room, 11)
    c, dc = _run(room, 12)
    assert a == b and da == db
    assert dc != da


def test_a_leg_starting_on_its_goal_needs_the_car_to_leave_first(room):
    sc = Scorer(room, [(1.5, 3.0)])  # only the return to start
    t = _drive(sc, [(1.5, 3.0, 0.0, 0.0)] * 50)
    assert sc.legs_completed == 0
    t = _drive(sc, _straight(1.5, 4.0, 3.0), t)
    _drive(sc, _straight(4.0, 1.5, 3.0, yaw=math.pi), t)
    assert sc.legs_completed == 1 and sc.returned_to_start
