"""The lanes of a track world: where a car starts in lane N, either way round, and its lap floor.

Lanes are counted from the inside at the world's start: the painted lines crossing the start's
cross-section (the line through the start perpendicular to its heading), ordered from the
infield out (the shortest closed line is the innermost), bound lane 1, lane 2, ... A car in lane N starts midway between that lane's two lines, on the same
cross-section, so the start line (and the lap count) stays where it was.

The lap floor is the lap at the speed cap on the running line, ``offset`` m outside the lane's
inner line (the tree's ``FollowLane.offset``, 0.3 m): for a closed convex line that is its length
plus 2 pi offset.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from sim.world import World

RUNNING_OFFSET_M = 0.3  # trees/track_racing.yaml follows the inner line at this distance


def _crossings(world: World) -> list[tuple[float, int]]:
    """(lateral offset to the start's left, line index) of each line's crossing nearest the start,
    innermost (shortest) line first."""
    sx, sy, syaw = world.start
    c, s = math.cos(syaw), math.sin(syaw)
    out = []
    for k, line in enumerate(world.lane_lines):
        a, b = line[:-1] - (sx, sy), line[1:] - (sx, sy)
        along_a, along_b = a @ (c, s), b @ (c, s)
        cross = (along_a <= 0) != (along_b <= 0)
        if not cross.any():
            continue
        f = along_a[cross] / (along_a[cross] - along_b[cross])
        p = a[cross] + f[:, None] * (b[cross] - a[cross])
        lateral = p @ (-s, c)
        length = float(np.linalg.norm(np.diff(line, axis=0), axis=1).sum())
        out.append((length, float(lateral[np.argmin(np.abs(lateral))]), k))
    return [(lateral, k) for _, lateral, k in sorted(out)]


def lane_count(world: World) -> int:
    return max(0, len(_crossings(world)) - 1)


def start_in_lane(world: World, lane: int, clockwise: bool = False) -> World:
    """The world with its start moved to the middle of ``lane`` (1 = innermost), facing the other
    way round when ``clockwise``. ValueError for a lane the track does not have."""
    lines = _crossings(world)
    if not 1 <= lane <= len(lines) - 1:
        raise ValueError(f"--lane must be 1 to {len(lines) - 1} on {world.name}, got {lane}")
    sx, sy, syaw = world.start
    mid = 0.5 * (lines[lane - 1][0] + lines[lane][0])
    x, y = sx - mid * math.sin(syaw), sy + mid * math.cos(syaw)
    yaw = syaw + math.pi if clockwise else syaw
    yaw = (yaw + math.pi) % (2 * math.pi) - math.pi
    return dataclasses.replace(world, start=(x, y, yaw))


def running_line_m(world: World, lane: int, offset: float = RUNNING_OFFSET_M) -> float:
    """Length (m) of the running line ``offset`` m outside ``lane``'s inner line."""
    lines = _crossings(world)
    if not 1 <= lane <= len(lines) - 1:
        raise ValueError(f"no lane {lane} on {world.name}")
    inner = world.lane_lines[lines[lane - 1][1]]
    return float(np.linalg.norm(np.diff(inner, axis=0), axis=1).sum() + 2 * math.pi * offset)


def lap_floor_s(world: World, lane: int, speed: float = 4.0, offset: float = RUNNING_OFFSET_M) -> float:
    """The lap time at ``speed`` on the lane's running line: no lap can be faster."""
    return running_line_m(world, lane, offset) / speed


def lane_of_start(world: World) -> int:
    """The lane the world's start is in (0 when it is on no lane)."""
    lines = _crossings(world)
    for k in range(1, len(lines)):
        if (lines[k - 1][0] > 0.0) != (lines[k][0] > 0.0):
            return k
    return 0
