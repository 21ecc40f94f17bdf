"""Planner benchmark on the course basement map: ours vs the original team's pooled A*, vs
scikit-image's MCP_Geometric and a plain heapq A* at full resolution.

    .venv/bin/python bench/planning.py [--repeat N]

All four run side by side in one process on the same inflated grid (car radius 0.25 m), on the
original team's five cases (astar_cases.json). Prints per case path length and median time, and
the ratios the issue's targets are stated in.
"""

from __future__ import annotations

import argparse
import heapq
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
from skimage.graph import MCP_Geometric

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from skills.maps import load_map  # noqa: E402
from skills.planning import GridSearch, Planner, astar, path_length  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "stata_basement"
CAR_RADIUS = 0.25
POOL = 5
S2 = math.sqrt(2.0)


def median_time(fn, repeat: int) -> tuple[float, object]:
    times = []
    out = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out


# --- the original team's planner, re-implemented -------------------------------------------------
def max_pool(blocked: np.ndarray, k: int) -> np.ndarray:
    """A pooled cell is blocked when any of its k x k full-resolution cells is."""
    rows, cols = blocked.shape
    pr, pc = -(-rows // k), -(-cols // k)
    padded = np.ones((pr * k, pc * k), dtype=bool)
    padded[:rows, :cols] = blocked
    return padded.reshape(pr, k, pc, k).any(axis=(1, 3))


def team_astar(free: np.ndarray, start, goal):
    """Their A*: 8-connected with corner cutting, Euclidean heuristic, and the bug that the
    neighbour's cost is the popped node's *f* (not g) plus the step, so g absorbs heuristics and
    the search is no longer optimal."""
    rows, cols = free.shape

    def h(n):
        return math.hypot(n[0] - goal[0], n[1] - goal[1])

    g = {start: 0.0}
    parent = {start: None}
    heap = [(h(start), start)]
    closed = set()
    while heap:
        f, cur = heapq.heappop(heap)
        if cur == goal:
            break
        if cur in closed:
            continue
        closed.add(cur)
        r, c = cur
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                nr, nc = r + dr, c + dc
                if (dr == 0 and dc == 0) or not (0 <= nr < rows and 0 <= nc < cols) or not free[nr, nc]:
                    continue
                ng = f + (S2 if dr and dc else 1.0)  # the bug: f where g belongs
                if ng < g.get((nr, nc), math.inf):
                    g[(nr, nc)] = ng
                    parent[(nr, nc)] = cur
                    heapq.heappush(heap, (ng + h((nr, nc)), (nr, nc)))
    if goal not in parent:
        return None
    path = [goal]
    while parent[path[-1]] is not None:
        path.append(parent[path[-1]])
    return path[::-1]


# --- peers at full resolution ---------------------------------------------------------------------
def heapq_astar(free: np.ndarray, start, goal):
    """The A* a user writes in plain Python: octile heuristic, no corner cutting, optimal."""
    rows, cols = free.shape

    def h(r, c):
        dr, dc = abs(r - goal[0]), abs(c - goal[1])
        return dr + dc + (S2 - 2) * min(dr, dc)

    g = {start: 0.0}
    parent = {start: None}
    heap = [(h(*start), 0.0, start)]
    closed = set()
    while heap:
        _, gc, cur = heapq.heappop(heap)
        if cur == goal:
            break
        if cur in closed:
            continue
        closed.add(cur)
        r, c = cur
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                nr, nc = r + dr, c + dc
                if (dr == 0 and dc == 0) or not (0 <= nr < rows and 0 <= nc < cols) or not free[nr, nc]:
                    continue
                if dr and dc and not (free[r, nc] and free[nr, c]):
                    continue
                ng = gc + (S2 if dr and dc else 1.0)
                if ng < g.get((nr, nc), math.inf):
                    g[(nr, nc)] = ng
                    parent[(nr, nc)] = cur
                    heapq.heappush(heap, (ng + h(nr, nc), ng, (nr, nc)))
    if goal not in parent:
        return None
    path = [goal]
    while parent[path[-1]] is not None:
        path.append(parent[path[-1]])
    return path[::-1]


def mcp_query(cost: np.ndarray, start, goal):
    """What a user would call: build the MCP over the grid and find costs from start to goal."""
    mcp = MCP_Geometric(cost, fully_connected=True)
    mcp.find_costs([start], [goal])
    return mcp.traceback(goal)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeat", type=int, default=21, help="runs per case for the fast planners")
    parser.add_argument("--slow-repeat", type=int, default=3, help="runs per case for MCP and heapq A*")
    args = parser.parse_args()
    yaml_path = DATA / "stata_basement.yaml"
    if not yaml_path.exists():
        print(f"skipped: {yaml_path} not present")
        return 0
    occ_map = load_map(yaml_path)
    cases = json.loads((DATA / "astar_cases.json").read_text())["cases"]
    res = occ_map.resolution

    t0 = time.perf_counter()
    planner = Planner(occ_map, CAR_RADIUS)
    build_s = time.perf_counter() - t0
    free = planner.free
    table = planner.search
    t0 = time.perf_counter()
    GridSearch(free)
    table_s = time.perf_counter() - t0
    pooled_free = ~max_pool(~free, POOL)
    cost = np.where(free, 1.0, np.inf)
    print(f"map {occ_map.shape[1]}x{occ_map.shape[0]} at {res} m, inflated by {CAR_RADIUS} m; "
          f"Planner build {build_s * 1e3:.0f} ms (of which jump tables {table_s * 1e3:.0f} ms); "
          f"team grid pooled by {POOL}: {pooled_free.shape[1]}x{pooled_free.shape[0]}")

    rows = []
    for case in cases:
        s = occ_map.world_to_cell(*case["start"])
        g = occ_map.world_to_cell(*case["goal"])
        ps = (s[0] // POOL, s[1] // POOL)
        pg = (g[0] // POOL, g[1] // POOL)
        t_ours, p_ours = median_time(lambda s=s, g=g: table.search(s, g), args.repeat)
        t_jps, p_jps = median_time(lambda s=s, g=g: astar(free, s, g), args.repeat)
        t_plan, p_plan = median_time(lambda c=case: planner.plan(c["start"], c["goal"]), args.repeat)
        t_team, p_team = median_time(lambda a=ps, b=pg: team_astar(pooled_free, a, b), max(5, args.repeat // 4))
        t_mcp, p_mcp = median_time(lambda s=s, g=g: mcp_query(cost, s, g), args.slow_repeat)
        t_hq, p_hq = median_time(lambda s=s, g=g: heapq_astar(free, s, g), args.slow_repeat)
        optimum = path_length(p_ours) * res
        assert abs(path_length(p_jps) * res - optimum) < 1e-6 and abs(path_length(p_hq) * res - optimum) < 1e-6
        # the optimum on the team's own grid and connectivity (corner cutting allowed): MCP's cost
        pooled_mcp = MCP_Geometric(np.where(pooled_free, 1.0, np.inf), fully_connected=True)
        pooled_opt = float(pooled_mcp.find_costs([ps], [pg])[0][pg]) * res * POOL
        rows.append({
            "case": case["name"],
            "optimum_m": optimum,
            "ours_ms": t_ours * 1e3,
            "astar_fn_ms": t_jps * 1e3,
            "planner_ms": t_plan * 1e3,
            "planner_m": float(np.hypot(*np.diff(p_plan, axis=0).T).sum()),
            "team_ms": t_team * 1e3,
            "team_m": path_length(p_team) * res * POOL,
            "team_grid_opt_m": pooled_opt,
            "team_reported_m": case["team_length_m"],
            "mcp_ms": t_mcp * 1e3,
            "mcp_m": path_length(p_mcp) * res,
            "heapq_ms": t_hq * 1e3,
        })

    print()
    print(f"{'case':22s} {'optimum':>8s} | {'ours JPS+':>9s} {'astar()':>8s} {'Planner':>8s} {'smooth m':>8s} | "
          f"{'team ms':>8s} {'team m':>7s} {'(+%)':>6s} | {'MCP ms':>7s} {'MCP m':>7s} | {'heapq ms':>8s} | "
          f"{'ours/MCP':>8s} {'ours/team':>9s} {'astar()/MCP':>11s} {'astar()/team':>12s}")
    for r in rows:
        print(f"{r['case']:22s} {r['optimum_m']:8.3f} | {r['ours_ms']:9.3f} {r['astar_fn_ms']:8.2f} "
              f"{r['planner_ms']:8.2f} {r['planner_m']:8.3f} | {r['team_ms']:8.2f} {r['team_m']:7.2f} "
              f"{100 * (r['team_m'] / r['team_grid_opt_m'] - 1):+6.1f} | {r['mcp_ms']:7.1f} {r['mcp_m']:7.3f} | "
              f"{r['heapq_ms']:8.1f} | {r['ours_ms'] / r['mcp_ms']:8.4f} {r['ours_ms'] / r['team_ms']:9.4f} "
              f"{r['astar_fn_ms'] / r['mcp_ms']:11.3f} {r['astar_fn_ms'] / r['team_ms']:12.3f}")
    print()
    print("times are medians in ms; lengths in m. 'ours JPS+' = GridSearch.search on the full-resolution grid "
          "(jump tables built once per map); 'astar()' = the stateless function with no per-map state (a direct octile path when one is free, else jump point search); "
          "'Planner' = world points -> any-angle path in metres. '(+%)' = the team's path over the optimum "
          "on their own pooled grid (8-connected with corner cutting, as their A* moves). MCP allows corner cutting, so its length can be "
          "slightly below the no-corner-cutting optimum.")
    print("team pooled-grid optima (m):", ", ".join(f"{r['team_grid_opt_m']:.2f}" for r in rows),
          "| their reported:", ", ".join(f"{r['team_reported_m']:.2f}" for r in rows))
    ok = all(r["ours_ms"] <= 0.25 * r["mcp_ms"] and r["ours_ms"] <= r["team_ms"] for r in rows)
    ok_fn = all(r["astar_fn_ms"] <= 0.25 * r["mcp_ms"] and r["astar_fn_ms"] <= r["team_ms"] for r in rows)
    smooth_ok = all(r["planner_m"] <= 1.005 * r["optimum_m"] for r in rows)
    print(f"targets (<= 0.25x MCP and <= team on every case): GridSearch {'met' if ok else 'NOT met'}, "
          f"astar() {'met' if ok_fn else 'NOT met'}; "
          f"Planner within 0.5% of the optimum or shorter: {'met' if smooth_ok else 'NOT met'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
