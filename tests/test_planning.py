"""A* optimality against a reference Dijkstra, grid conventions, and the map-level planner."""

import heapq
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from skills.maps import OccupancyMap, load_map
from skills.planning import (
    GridSearch,
    Planner,
    PlanningError,
    astar,
    line_of_sight,
    path_length,
)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
S2 = math.sqrt(2.0)


def dijkstra(free, start, goal):
    """Reference: 8-connected, sqrt(2) diagonals, a diagonal needs both orthogonal cells free."""
    rows, cols = free.shape
    dist = {start: 0.0}
    heap = [(0.0, start)]
    while heap:
        d, (r, c) = heapq.heappop(heap)
        if (r, c) == goal:
            return d
        if d > dist[(r, c)]:
            continue
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                nr, nc = r + dr, c + dc
                if (dr == dc == 0) or not (0 <= nr < rows and 0 <= nc < cols) or not free[nr, nc]:
                    continue
                if dr and dc and not (free[r, nc] and free[nr, c]):
                    continue
                nd = d + (S2 if dr and dc else 1.0)
                if nd < dist.get((nr, nc), math.inf):
                    dist[(nr, nc)] = nd
                    heapq.heappush(heap, (nd, (nr, nc)))
    return None


def check_valid(free, path, start, goal):
    assert path[0] == start and path[-1] == goal
    for (r0, c0), (r1, c1) in zip(path, path[1:], strict=False):
        assert free[r1, c1]
        assert max(abs(r1 - r0), abs(c1 - c0)) == 1
        if r1 != r0 and c1 != c0:
            assert free[r0, c1] and free[r1, c0], "corner cut"


@st.composite
def grids(draw):
    rows = draw(st.integers(2, 14))
    cols = draw(st.integers(2, 14))
    density = draw(st.sampled_from([0.0, 0.1, 0.25, 0.4]))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    free = rng.random((rows, cols)) >= density
    start = (draw(st.integers(0, rows - 1)), draw(st.integers(0, cols - 1)))
    goal = (draw(st.integers(0, rows - 1)), draw(st.integers(0, cols - 1)))
    free[start] = free[goal] = True
    return free, start, goal


def check_all_methods(free, start, goal):
    want = dijkstra(free, start, goal)
    table = GridSearch(free)
    for path in (astar(free, start, goal), astar(free, start, goal, jump_points=False),
                 table.search(start, goal), table.search(start, goal)):  # twice: scratch reuse
        if want is None:
            assert path is None
        else:
            assert path is not None
            path = [tuple(p) for p in np.asarray(path).tolist()]
            check_valid(free, path, start, goal)
            assert path_length(path) == pytest.approx(want, abs=1e-9)


@settings(max_examples=300, deadline=None)
@given(grids())
def test_astar_length_equals_dijkstra(case):
    check_all_methods(*case)


def test_astar_matches_dijkstra_on_rooms_and_mazes():
    """Larger grids with walls, doors and noise, where jump points and corner rules interact."""
    rng = np.random.default_rng(7)
    for trial in range(12):
        rows, cols = rng.integers(30, 60, 2)
        free = np.ones((rows, cols), dtype=bool)
        for _ in range(6):  # walls with a gap
            if rng.random() < 0.5:
                r = rng.integers(0, rows)
                free[r, :] = False
                free[r, rng.integers(0, cols, 2)] = True
            else:
                c = rng.integers(0, cols)
                free[:, c] = False
                free[rng.integers(0, rows, 2), c] = True
        free &= rng.random((rows, cols)) >= 0.05 * (trial % 4)
        cells = np.argwhere(free)
        for _ in range(4):
            s, g = cells[rng.integers(0, len(cells), 2)]
            check_all_methods(free, tuple(int(v) for v in s), tuple(int(v) for v in g))


def test_movingai_conventions_hand_made_grid():
    """Octile costs and no corner cutting, as in the MovingAI grid benchmarks."""
    # . . . .
    # . # . .      a diagonal squeezing past the '#' corner is forbidden
    # . . # .
    # . . . .
    free = np.ones((4, 4), dtype=bool)
    free[1, 1] = free[2, 2] = False
    # (0, 0) -> (3, 3): with corner cutting (0,1)-(1,2)-(2,3) would give 2 + 2*sqrt(2); without
    # it the best is 4 + sqrt(2), e.g. down the left column and one diagonal at the bottom.
    for jp in (True, False):
        path = astar(free, (0, 0), (3, 3), jump_points=jp)
        check_valid(free, path, (0, 0), (3, 3))
        assert path_length(path) == pytest.approx(4 + S2)
    # (1, 2) -> (2, 1) is one diagonal whose orthogonal cells are both blocked: it must go round
    path = astar(free, (1, 2), (2, 1))
    assert len(path) > 2 and path_length(path) == pytest.approx(dijkstra(free, (1, 2), (2, 1)))
    # a pure diagonal gap is a wall: two blocked cells touching at a corner separate the sides
    wall = np.ones((3, 3), dtype=bool)
    wall[0, 1] = wall[1, 0] = False
    assert astar(wall, (0, 0), (2, 2)) is None
    # an open grid costs exactly the octile distance
    open_grid = np.ones((30, 50), dtype=bool)
    p = astar(open_grid, (3, 4), (25, 47))
    assert path_length(p) == pytest.approx(22 * S2 + 21)
    assert astar(open_grid, (5, 5), (5, 5)) == [(5, 5)]


def test_astar_bad_input():
    free = np.ones((5, 5), dtype=bool)
    with pytest.raises(ValueError, match="outside the 5x5 grid"):
        astar(free, (0, 0), (5, 0))
    with pytest.raises(ValueError, match="2-D"):
        astar(np.ones(5, dtype=bool), (0, 0), (1, 1))
    free[2, 2] = False
    assert astar(free, (0, 0), (2, 2)) is None  # a blocked goal has no path


def test_line_of_sight_corner_rule():
    free = np.ones((5, 5), dtype=bool)
    free[1, 2] = False
    assert not line_of_sight(free, (0, 2), (4, 2))
    assert line_of_sight(free, (0, 0), (4, 0))
    free2 = np.ones((3, 3), dtype=bool)
    free2[0, 1] = False  # the segment (0,0)-(1,1) passes a corner next to a blocked cell
    assert not line_of_sight(free2, (0, 0), (1, 1))
    assert line_of_sight(free2, (1, 0), (2, 1))


def corridor_map():
    """A 12 m x 6 m room (0.1 m cells) with a wall from the bottom, leaving a gap at the top."""
    occ = np.zeros((60, 120), dtype=bool)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    occ[:45, 60:62] = True
    return OccupancyMap.from_grid(occ, 0.1, (-1.0, 2.0, 0.0), source="corridor")


def test_planner_path_is_clear_and_short():
    occ_map = corridor_map()
    planner = Planner(occ_map, car_radius=0.3)
    path = planner.plan((1.0, 3.0), (10.0, 3.0))
    assert np.allclose(path[0], (1.0, 3.0)) and np.allclose(path[-1], (10.0, 3.0))
    # every point along every segment keeps the car's radius from walls
    clearance = occ_map.clearance()
    for a, b in zip(path[:-1], path[1:], strict=False):
        for t in np.linspace(0, 1, 50):
            r, c = occ_map.world_to_cell(*(a + t * (b - a)))
            assert clearance[r, c] > 0.3 - 0.1 * S2
    length = np.hypot(*np.diff(path, axis=0).T).sum()
    grid_len = path_length(planner.plan_cells((1.0, 3.0), (10.0, 3.0))) * 0.1
    assert length <= grid_len + 1e-9
    assert length >= 9.0  # it cannot go through the wall
    assert len(planner.plan((1.0, 3.0), (1.02, 3.01))) == 2


def test_planner_errors_offer_nearest_free_point():
    planner = Planner(corridor_map(), car_radius=0.3)
    with pytest.raises(PlanningError, match="in an obstacle of corridor; nearest free point") as err:
        planner.plan((1.0, 3.0), (5.05, 3.0))  # inside the wall
    near = err.value.nearest_free
    assert near is not None and planner.map.is_free_world(*near)
    assert planner.plan((1.0, 3.0), near)[-1] == pytest.approx(near)
    with pytest.raises(PlanningError, match="outside the map"):
        planner.plan((-5.0, 3.0), (1.0, 3.0))
    with pytest.raises(PlanningError, match="within the car's radius"):
        planner.plan((1.0, 3.0), (-0.8, 3.0))
    with pytest.raises(PlanningError, match="not a finite point"):
        planner.plan((math.nan, 3.0), (1.0, 3.0))
    blocked = np.zeros((20, 20), dtype=bool)
    blocked[:, 10] = True
    walled = Planner(OccupancyMap.from_grid(blocked, 0.1), 0.0)
    with pytest.raises(PlanningError, match="no collision-free path"):
        walled.plan((0.5, 0.5), (1.5, 0.5))


@pytest.mark.slow
def test_basement_cases_match_plain_astar():
    yaml_path = DATA / "stata_basement" / "stata_basement.yaml"
    if not yaml_path.exists():
        pytest.skip("course data not present")
    occ_map = load_map(yaml_path)
    planner = Planner(occ_map, 0.25)
    for start, goal in [((24.0, -1.0), (12.07, -0.75)), ((-10.0, 17.5), (-20.0, 29.0))]:
        s, g = occ_map.world_to_cell(*start), occ_map.world_to_cell(*goal)
        jps = astar(planner.free, s, g)
        ref = astar(planner.free, s, g, jump_points=False)
        assert path_length(jps) == pytest.approx(path_length(ref), abs=1e-6)
        check_valid(planner.free, jps, s, g)
        smooth = planner.plan(start, goal)
        assert np.hypot(*np.diff(smooth, axis=0).T).sum() <= path_length(jps) * occ_map.resolution + 1e-6
        kept = np.array(occ_map.world_to_cell(smooth[:, 0], smooth[:, 1])).T
        assert all(line_of_sight(planner.free, a, b) for a, b in zip(kept[:-1], kept[1:], strict=False))
