"""The simulator's speed-ups must not change a run: the camera on a worker thread, scoring held
for steps computed ahead, the compiled body-outline test (issue 3)."""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from sim.car import to_world
from sim.engine import SimConfig, Simulation
from sim.world import load_world, resolve_world
from skills.maps import FREE


@pytest.fixture(scope="module")
def city():
    return load_world(resolve_world("city"))


def _drive(sim: Simulation, seconds: float, hold: bool = False) -> list:
    out = list(sim.start())
    t = 0.0
    for k in range(round(seconds / 0.02)):
        sim.command(2.0, 0.15 * math.sin(0.05 * k), at=t)
        t = round(t + 0.02, 9)
        out += sim.advance(t, hold=hold)
        if hold:
            sim.commit(t)
    return out


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and np.array_equal(a, b, equal_nan=True)
    if hasattr(a, "__dataclass_fields__"):
        return type(a) is type(b) and all(_same(getattr(a, f), getattr(b, f)) for f in a.__dataclass_fields__)
    return a == b


def test_camera_on_a_worker_gives_the_same_samples(city):
    inline = _drive(Simulation(city, SimConfig(seed=5)), 1.0)
    sim = Simulation(city, SimConfig(seed=5))
    with ThreadPoolExecutor(1) as pool:
        sim.render_on(pool)
        threaded = _drive(sim, 1.0)
        assert any(s.pending for s in threaded)
        assert [s.channel for s in inline] == [s.channel for s in threaded]
        assert sum(s.channel == "image" for s in inline) == 31
        for a, b in zip(inline, threaded, strict=True):
            assert _same(a.value, b.value), a.channel


def test_held_scoring_is_the_same_scoring(city):
    plain, held = Simulation(city, SimConfig(seed=1)), Simulation(city, SimConfig(seed=1))
    _drive(plain, 3.0)
    _drive(held, 3.0, hold=True)
    assert plain.scorer.path == held.scorer.path and plain.scorer.infractions == held.scorer.infractions
    assert held.scored_t == held.t == 3.0
    # Steps computed ahead are not scored (nor reported) before their commit.
    held.advance(3.04, hold=True)
    assert held.t == pytest.approx(3.04) and held.scored_t == 3.0
    assert held.report(1.0)["sim_time_s"] == 3.0
    held.commit(3.02)
    assert held.scored_t == pytest.approx(3.02)


def test_compiled_outline_test_matches_numpy(city):
    """The numba body test against the numpy formula it replaced, near walls and off the map."""
    sim = Simulation(city, SimConfig(seed=0))
    car, m = sim.car, city.map
    rng = np.random.default_rng(0)
    xmin, ymin, xmax, ymax = m.bounds_world()
    hits = 0
    for _ in range(3000):
        x, y = rng.uniform(xmin - 1, xmax + 1), rng.uniform(ymin - 1, ymax + 1)
        yaw = rng.uniform(-math.pi, math.pi)
        pts = to_world(car._outline, x, y, yaw)
        rows, cols = m.world_to_cell(pts[:, 0], pts[:, 1])
        inside = m.in_bounds(rows, cols)
        expected = (not inside.all()) or bool((m.grid[rows, cols] != FREE).any())
        assert car.hits_map(x, y, yaw) == expected, (x, y, yaw)
        hits += expected
    assert 0 < hits < 3000
