"""Optimal grid path planning at the map's full resolution.

Everything here returns the optimal 8-connected path (diagonals sqrt(2), no corner cutting), the
length Dijkstra gives. Three searches share one binary heap on flat arrays, keyed by ``f`` with
ties broken towards larger ``g`` (in open space the search then runs at the goal instead of
flooding every cell of equal ``f``), and the consistent octile heuristic:

* :func:`astar`, stateless: first a direct path of exactly the octile distance (the heuristic's
  lower bound, so optimal whenever one is free), otherwise jump point search (Harabor & Grastien,
  the no-corner-cutting variant), whose bookkeeping is in hash maps over the few jump points it
  touches, so a query allocates nothing the size of the grid. That allocation is where
  ``skimage.graph.MCP_Geometric`` spends most of its 100-270 ms per query on the basement map.
* :class:`GridSearch`, for many queries on one grid: JPS+ (jump distances precomputed once per
  map), so a query is a few hundred table look-ups.
* ``astar(..., jump_points=False)``: plain cell-by-cell A*, kept as the reference.

:class:`Planner` is the map-level planner: it inflates the map by the car's radius once, plans in
cells and returns an any-angle path in metres, shortened by line of sight on the inflated grid.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types
from numba.typed import Dict
from scipy import ndimage

from skills.maps import OccupancyMap

_SQRT2 = math.sqrt(2.0)


class PlanningError(ValueError):
    """A start or goal the planner cannot use; ``nearest_free`` is the closest usable point."""

    def __init__(self, message: str, nearest_free: tuple[float, float] | None = None):
        super().__init__(message)
        self.nearest_free = nearest_free


# ---------------------------------------------------------------------------------------------
# binary heap on flat arrays, keyed by (f, -g)
@njit(cache=True)
def _chain_length(parent, start, goal):
    """Cells on the parent chain from ``goal`` back to ``start``, both included."""
    count = 1
    m = goal
    while m != start:
        m = parent[m]
        count += 1
    return count


@njit(cache=True)
def _heap_new(cap):
    """Empty heap arrays: f values, g values (ties broken towards larger g) and node ids."""
    return np.empty(cap, np.float64), np.empty(cap, np.float64), np.empty(cap, np.int64)


@njit(cache=True)
def _heap_grow(hf, hg, hn, size):
    """The heap's arrays at twice the capacity (a full heap's next push needs room)."""
    cap = 2 * hf.shape[0]
    hf2 = np.empty(cap, np.float64)
    hg2 = np.empty(cap, np.float64)
    hn2 = np.empty(cap, np.int64)
    hf2[:size] = hf[:size]
    hg2[:size] = hg[:size]
    hn2[:size] = hn[:size]
    return hf2, hg2, hn2


@njit(cache=True)
def _heap_push(hf, hg, hn, size, f, g, n):
    i = size
    hf[i] = f
    hg[i] = g
    hn[i] = n
    while i > 0:
        p = (i - 1) >> 1
        if hf[i] < hf[p] or (hf[i] == hf[p] and hg[i] > hg[p]):
            hf[i], hf[p] = hf[p], hf[i]
            hg[i], hg[p] = hg[p], hg[i]
            hn[i], hn[p] = hn[p], hn[i]
            i = p
        else:
            break
    return size + 1


@njit(cache=True)
def _heap_pop(hf, hg, hn, size):
    """Remove the root; returns the new size (the root's values must be read before)."""
    size -= 1
    hf[0] = hf[size]
    hg[0] = hg[size]
    hn[0] = hn[size]
    i = 0
    while True:
        left = 2 * i + 1
        if left >= size:
            break
        c = left
        right = left + 1
        if right < size and (hf[right] < hf[left] or (hf[right] == hf[left] and hg[right] > hg[left])):
            c = right
        if hf[c] < hf[i] or (hf[c] == hf[i] and hg[c] > hg[i]):
            hf[i], hf[c] = hf[c], hf[i]
            hg[i], hg[c] = hg[c], hg[i]
            hn[i], hn[c] = hn[c], hn[i]
            i = c
        else:
            break
    return size


@njit(cache=True)
def _octile(r, c, gr, gc):
    dr = abs(r - gr)
    dc = abs(c - gc)
    return dr + dc + (_SQRT2 - 2.0) * min(dr, dc)


@njit(cache=True)
def _astar_kernel(free, sr, sc, gr, gc, g, state, parent):
    """Returns the number of cells on the path (0 when none); fills ``parent`` for the walk back."""
    rows, cols = free.shape
    start = sr * cols + sc
    goal = gr * cols + gc
    hf, hg, hn = _heap_new(1 << 16)
    size = 0
    size = _heap_push(hf, hg, hn, size, _octile(sr, sc, gr, gc), 0.0, start)
    state[start] = 1
    g[start] = 0.0
    parent[start] = -1
    drs = (-1, -1, -1, 0, 0, 1, 1, 1)
    dcs = (-1, 0, 1, -1, 1, -1, 0, 1)
    while size > 0:
        n = hn[0]
        gn = hg[0]
        size = _heap_pop(hf, hg, hn, size)
        if state[n] == 2 or gn > g[n]:
            continue  # a stale heap entry
        state[n] = 2
        if n == goal:
            return _chain_length(parent, start, goal)
        r = n // cols
        c = n - r * cols
        for k in range(8):
            dr = drs[k]
            dc = dcs[k]
            nr = r + dr
            nc = c + dc
            if nr < 0 or nr >= rows or nc < 0 or nc >= cols or not free[nr, nc]:
                continue
            if dr != 0 and dc != 0:
                # no corner cutting: both orthogonal neighbours must be free
                if not free[r, nc] or not free[nr, c]:
                    continue
                step = _SQRT2
            else:
                step = 1.0
            m = nr * cols + nc
            s = state[m]
            if s == 2:
                continue
            gm = gn + step
            if s == 0 or gm < g[m]:
                g[m] = gm
                parent[m] = n
                state[m] = 1
                if size == hf.shape[0]:
                    hf, hg, hn = _heap_grow(hf, hg, hn, size)
                size = _heap_push(hf, hg, hn, size, gm + _octile(nr, nc, gr, gc), gm, m)
    return 0


@njit(cache=True, inline="always")
def _ok(free, r, c):
    return 0 <= r < free.shape[0] and 0 <= c < free.shape[1] and free[r, c]


@njit(cache=True)
def _jump_straight(free, r, c, dr, dc, gr, gc):
    """Scan from (r, c) in a straight direction; the first jump point's flat index, or -1.

    A cell is a jump point when it is the goal or has a forced neighbour: a side cell that is free
    while the cell behind it is blocked, so no equally short path reaches it without passing here
    (diagonals cannot cut the blocked corner).
    """
    cols = free.shape[1]
    while True:
        r += dr
        c += dc
        if not _ok(free, r, c):
            return -1
        if r == gr and c == gc:
            return r * cols + c
        if dr == 0:
            if (_ok(free, r + 1, c) and not _ok(free, r + 1, c - dc)) or (
                    _ok(free, r - 1, c) and not _ok(free, r - 1, c - dc)):
                return r * cols + c
        else:
            if (_ok(free, r, c + 1) and not _ok(free, r - dr, c + 1)) or (
                    _ok(free, r, c - 1) and not _ok(free, r - dr, c - 1)):
                return r * cols + c


@njit(cache=True)
def _jump(free, r, c, dr, dc, gr, gc):
    """Jump from (r, c) one step in (dr, dc) and on; the next jump point's flat index, or -1."""
    if dr == 0 or dc == 0:
        return _jump_straight(free, r, c, dr, dc, gr, gc)
    cols = free.shape[1]
    while True:
        # a diagonal step needs its cell and both orthogonal neighbours free (no corner cutting)
        if not (_ok(free, r + dr, c + dc) and _ok(free, r, c + dc) and _ok(free, r + dr, c)):
            return -1
        r += dr
        c += dc
        if r == gr and c == gc:
            return r * cols + c
        if _jump_straight(free, r, c, 0, dc, gr, gc) >= 0 or _jump_straight(free, r, c, dr, 0, gr, gc) >= 0:
            return r * cols + c


@njit(cache=True)
def _jps_kernel(free, sr, sc, gr, gc):
    """Jump point search (Harabor & Grastien) for 8-connected grids without corner cutting.

    Same optimal length as A* (the pruning keeps at least one optimal path), but the open list
    only ever holds jump points, so long corridors cost a memory scan instead of a heap
    operation per cell. Its bookkeeping is in hash maps, since it touches only jump points: no
    per-query arrays over the whole grid. Returns the jump points start..goal as (K, 2), or (0, 2).
    """
    rows, cols = free.shape
    start = sr * cols + sc
    goal = gr * cols + gc
    hf, hg, hn = _heap_new(1 << 12)
    size = _heap_push(hf, hg, hn, 0, _octile(sr, sc, gr, gc), 0.0, start)
    g = Dict.empty(key_type=types.int64, value_type=types.float64)
    parent = Dict.empty(key_type=types.int64, value_type=types.int64)
    closed = Dict.empty(key_type=types.int64, value_type=types.boolean)
    g[start] = 0.0
    parent[start] = -1
    succ_r = np.empty(8, np.int64)
    succ_c = np.empty(8, np.int64)
    while size > 0:
        n = hn[0]
        gn = hg[0]
        size = _heap_pop(hf, hg, hn, size)
        if n in closed or gn > g[n]:
            continue
        closed[n] = True
        if n == goal:
            count = 1
            m = n
            while m != start:
                m = parent[m]
                count += 1
            out = np.empty((count, 2), np.int64)
            m = n
            for q in range(count - 1, -1, -1):
                out[q, 0] = m // cols
                out[q, 1] = m - (m // cols) * cols
                m = parent[m]
            return out
        r = n // cols
        c = n - r * cols
        # directions to search from here: all 8 at the start, else the pruned set
        k = 0
        if n == start:
            for dr in range(-1, 2):
                for dc in range(-1, 2):
                    if dr != 0 or dc != 0:
                        succ_r[k] = dr
                        succ_c[k] = dc
                        k += 1
        else:
            p = parent[n]
            pr = p // cols
            pc = p - pr * cols
            dr = (r > pr) - (r < pr)
            dc = (c > pc) - (c < pc)
            if dr != 0 and dc != 0:
                succ_r[0] = dr
                succ_c[0] = dc
                succ_r[1] = dr
                succ_c[1] = 0
                succ_r[2] = 0
                succ_c[2] = dc
                k = 3
            elif dr == 0:
                succ_r[0] = 0
                succ_c[0] = dc
                k = 1
                for side in (-1, 1):
                    if _ok(free, r + side, c) and not _ok(free, r + side, c - dc):
                        succ_r[k] = side
                        succ_c[k] = 0
                        succ_r[k + 1] = side
                        succ_c[k + 1] = dc
                        k += 2
            else:
                succ_r[0] = dr
                succ_c[0] = 0
                k = 1
                for side in (-1, 1):
                    if _ok(free, r, c + side) and not _ok(free, r - dr, c + side):
                        succ_r[k] = 0
                        succ_c[k] = side
                        succ_r[k + 1] = dr
                        succ_c[k + 1] = side
                        k += 2
        for i in range(k):
            m = _jump(free, r, c, succ_r[i], succ_c[i], gr, gc)
            if m < 0 or m in closed:
                continue
            mr = m // cols
            mc = m - mr * cols
            ar = abs(mr - r)
            ac = abs(mc - c)
            gm = gn + max(ar, ac) + (_SQRT2 - 1.0) * min(ar, ac)
            if m not in g or gm < g[m]:
                g[m] = gm
                parent[m] = n
                if size == hf.shape[0]:
                    hf, hg, hn = _heap_grow(hf, hg, hn, size)
                size = _heap_push(hf, hg, hn, size, gm + _octile(mr, mc, gr, gc), gm, m)
    return np.empty((0, 2), np.int64)


@njit(cache=True)
def _expand_jumps(jr, jc):
    """Every cell of a path given by its jump points (each leg is straight or diagonal)."""
    count = jr.size
    total = 1
    for i in range(1, count):
        total += max(abs(jr[i] - jr[i - 1]), abs(jc[i] - jc[i - 1]))
    out = np.empty((total, 2), np.int64)
    out[0, 0] = jr[0]
    out[0, 1] = jc[0]
    k = 1
    for i in range(1, count):
        dr = (jr[i] > jr[i - 1]) - (jr[i] < jr[i - 1])
        dc = (jc[i] > jc[i - 1]) - (jc[i] < jc[i - 1])
        steps = max(abs(jr[i] - jr[i - 1]), abs(jc[i] - jc[i - 1]))
        for s in range(1, steps + 1):
            out[k, 0] = jr[i - 1] + s * dr
            out[k, 1] = jc[i - 1] + s * dc
            k += 1
    return out


@njit(cache=True)
def _walk_back_jumps(parent, goal, count, cols):
    """Expand the jump points' parent chain (flat indices in ``parent``) into every cell."""
    jr = np.empty(count, np.int64)
    jc = np.empty(count, np.int64)
    m = goal
    for i in range(count - 1, -1, -1):
        jr[i] = m // cols
        jc[i] = m - (m // cols) * cols
        m = parent[m]
    return _expand_jumps(jr, jc)


@njit(cache=True)
def _octile_direct(free, sr, sc, gr, gc):
    """A path of exactly the octile distance (the heuristic's lower bound, so optimal) when one
    of the two canonical ones is free: diagonal first then straight, or straight then diagonal.
    Returns its jump points (3, 2), or (0, 2) when both are blocked."""
    dr = (gr > sr) - (gr < sr)
    dc = (gc > sc) - (gc < sc)
    nd = min(abs(gr - sr), abs(gc - sc))
    # the straight leg's direction
    if abs(gr - sr) > abs(gc - sc):
        tr, tc = dr, 0
    else:
        tr, tc = 0, dc
    ns = max(abs(gr - sr), abs(gc - sc)) - nd
    for order in range(2):
        r, c = sr, sc
        ok = True
        legs = ((dr, dc, nd), (tr, tc, ns)) if order == 0 else ((tr, tc, ns), (dr, dc, nd))
        mid_r, mid_c = sr, sc
        for leg in range(2):
            lr, lc, n = legs[leg]
            for _ in range(n):
                if lr != 0 and lc != 0 and not (_ok(free, r, c + lc) and _ok(free, r + lr, c)):
                    ok = False
                    break
                r += lr
                c += lc
                if not _ok(free, r, c):
                    ok = False
                    break
            if not ok:
                break
            if leg == 0:
                mid_r, mid_c = r, c
        if ok:
            out = np.empty((3, 2), np.int64)
            out[0, 0], out[0, 1] = sr, sc
            out[1, 0], out[1, 1] = mid_r, mid_c
            out[2, 0], out[2, 1] = gr, gc
            return out
    return np.empty((0, 2), np.int64)


@njit(cache=True)
def _walk_back(parent, goal, count, cols):
    out = np.empty((count, 2), np.int64)
    m = goal
    for i in range(count - 1, -1, -1):
        out[i, 0] = m // cols
        out[i, 1] = m - (m // cols) * cols
        m = parent[m]
    return out


# ---------------------------------------------------------------------------------------------
# JPS+ : jump distances precomputed once per grid (Rabin, Game AI Pro 2, ch. 14)
_DR = np.array([-1, -1, 0, 1, 1, 1, 0, -1], dtype=np.int64)  # direction k: N NE E SE S SW W NW
_DC = np.array([0, 1, 1, 1, 0, -1, -1, -1], dtype=np.int64)


@njit(cache=True)
def _forced(free, r, c, dr, dc):
    """Whether (r, c), entered by a straight move (dr, dc), has a forced neighbour."""
    if dr == 0:
        return (_ok(free, r + 1, c) and not _ok(free, r + 1, c - dc)) or (
            _ok(free, r - 1, c) and not _ok(free, r - 1, c - dc))
    return (_ok(free, r, c + 1) and not _ok(free, r - dr, c + 1)) or (
        _ok(free, r, c - 1) and not _ok(free, r - dr, c - 1))


@njit(cache=True)
def _jump_tables(free, dist):
    """Fill dist[k, r, c]: steps from (r, c) in direction k to the next jump point (> 0), or minus
    the number of free steps before a wall or a forbidden corner (<= 0)."""
    rows, cols = free.shape
    for k in (0, 2, 4, 6):  # straight directions first: the diagonals are defined through them
        dr = _DR[k]
        dc = _DC[k]
        r_range = range(rows) if dr <= 0 else range(rows - 1, -1, -1)
        for r in r_range:
            c_range = range(cols) if dc <= 0 else range(cols - 1, -1, -1)
            for c in c_range:
                if not free[r, c]:
                    continue
                nr = r + dr
                nc = c + dc
                if not _ok(free, nr, nc):
                    dist[k, r, c] = 0
                elif _forced(free, nr, nc, dr, dc):
                    dist[k, r, c] = 1
                else:
                    d = dist[k, nr, nc]
                    dist[k, r, c] = d + 1 if d > 0 else d - 1
    for k in (1, 3, 5, 7):
        dr = _DR[k]
        dc = _DC[k]
        kc = 2 if dc > 0 else 6  # the horizontal component's direction index
        kr = 4 if dr > 0 else 0
        r_range = range(rows) if dr <= 0 else range(rows - 1, -1, -1)
        for r in r_range:
            c_range = range(cols) if dc <= 0 else range(cols - 1, -1, -1)
            for c in c_range:
                if not free[r, c]:
                    continue
                nr = r + dr
                nc = c + dc
                if not (_ok(free, nr, nc) and _ok(free, r, nc) and _ok(free, nr, c)):
                    dist[k, r, c] = 0
                elif dist[kc, nr, nc] > 0 or dist[kr, nr, nc] > 0:
                    dist[k, r, c] = 1
                else:
                    d = dist[k, nr, nc]
                    dist[k, r, c] = d + 1 if d > 0 else d - 1


@njit(cache=True)
def _jps_plus_kernel(dist, sr, sc, gr, gc, g, stamp, parent, gen, closed_gen):
    """A* over jump points found by table look-ups; ``stamp`` marks per query which entries of
    ``g``/``parent`` are valid (``gen`` open, ``closed_gen`` closed), so nothing is cleared."""
    cols = dist.shape[2]
    start = sr * cols + sc
    goal = gr * cols + gc
    hf, hg, hn = _heap_new(1 << 12)
    size = _heap_push(hf, hg, hn, 0, _octile(sr, sc, gr, gc), 0.0, start)
    stamp[start] = gen
    g[start] = 0.0
    parent[start] = -1
    dirs = np.empty(8, np.int64)
    while size > 0:
        n = hn[0]
        gn = hg[0]
        size = _heap_pop(hf, hg, hn, size)
        if stamp[n] == closed_gen or gn > g[n]:
            continue
        stamp[n] = closed_gen
        if n == goal:
            return _chain_length(parent, start, goal)
        r = n // cols
        c = n - r * cols
        nd = 0
        if n == start:
            for k in range(8):
                dirs[k] = k
            nd = 8
        else:
            p = parent[n]
            pr = p // cols
            pc = p - pr * cols
            pdr = (r > pr) - (r < pr)
            pdc = (c > pc) - (c < pc)
            kp = 0
            for k in range(8):
                if _DR[k] == pdr and _DC[k] == pdc:
                    kp = k
            if kp % 2 == 0:  # straight: ahead, the two forward diagonals and both sides
                for off in (-2, -1, 0, 1, 2):
                    dirs[nd] = (kp + off) % 8
                    nd += 1
            else:  # diagonal: ahead and its two components
                for off in (-1, 0, 1):
                    dirs[nd] = (kp + off) % 8
                    nd += 1
        dgr = gr - r
        dgc = gc - c
        for i in range(nd):
            k = dirs[i]
            dr = _DR[k]
            dc = _DC[k]
            d = dist[k, r, c]
            steps = 0
            if dr == 0 or dc == 0:
                if dr == 0 and dgr == 0 and dgc * dc > 0 and abs(dgc) <= abs(d):
                    steps = abs(dgc)  # the goal lies on this ray before any wall or jump point
                elif dc == 0 and dgc == 0 and dgr * dr > 0 and abs(dgr) <= abs(d):
                    steps = abs(dgr)
                elif d > 0:
                    steps = d
                cost = 1.0
            else:
                if dgr * dr > 0 and dgc * dc > 0 and min(abs(dgr), abs(dgc)) <= abs(d):
                    steps = min(abs(dgr), abs(dgc))  # the diagonal cell in line with the goal
                elif d > 0:
                    steps = d
                cost = _SQRT2
            if steps == 0:
                continue
            m = (r + steps * dr) * cols + (c + steps * dc)
            sm = stamp[m]
            if sm == closed_gen:
                continue
            gm = gn + steps * cost
            if sm != gen or gm < g[m]:
                g[m] = gm
                parent[m] = n
                stamp[m] = gen
                if size == hf.shape[0]:
                    hf, hg, hn = _heap_grow(hf, hg, hn, size)
                mr = r + steps * dr
                mc = c + steps * dc
                size = _heap_push(hf, hg, hn, size, gm + _octile(mr, mc, gr, gc), gm, m)
    return 0


class GridSearch:
    """Repeated optimal searches on one grid: jump distances precomputed once (JPS+).

    After the one-off table build (8 int16 planes, about 140 ms and 36 MB on the basement map), a
    query only looks up where the next jump point in each direction is, so it touches a few
    hundred cells where plain A* touches hundreds of thousands. Same optimal length as
    :func:`astar`. Holds its own scratch arrays: not for concurrent use from several threads.
    """

    def __init__(self, free: np.ndarray):
        free = np.ascontiguousarray(free, dtype=np.bool_)
        if free.ndim != 2:
            raise ValueError(f"GridSearch: free must be a 2-D array, got shape {free.shape}")
        self.free = free
        # int16 is enough for any grid under 32767 cells a side and halves the tables' memory
        dtype = np.int16 if max(free.shape) < 32767 else np.int32
        self._dist = np.zeros((8, *free.shape), dtype)
        _jump_tables(free, self._dist)
        n = free.size
        self._g = np.zeros(n, np.float64)
        self._parent = np.zeros(n, np.int64)
        self._stamp = np.zeros(n, np.uint32)
        self._gen = 0

    def search(self, start: tuple[int, int], goal: tuple[int, int]) -> np.ndarray | None:
        """The optimal cell path (N, 2) [row, col] start..goal, or None (as :func:`astar`)."""
        rows, cols = self.free.shape
        sr, sc, gr, gc = int(start[0]), int(start[1]), int(goal[0]), int(goal[1])
        for name, (r, c) in (("start", (sr, sc)), ("goal", (gr, gc))):
            if not (0 <= r < rows and 0 <= c < cols):
                raise ValueError(f"astar: {name} cell {(r, c)} is outside the {rows}x{cols} grid")
        if not (self.free[sr, sc] and self.free[gr, gc]):
            return None
        if self._gen >= 2**32 - 3:
            self._stamp[:] = 0
            self._gen = 0
        open_gen, closed_gen = self._gen + 1, self._gen + 2
        self._gen += 2
        count = _jps_plus_kernel(self._dist, sr, sc, gr, gc, self._g, self._stamp, self._parent,
                                 np.uint32(open_gen), np.uint32(closed_gen))
        return _walk_back_jumps(self._parent, gr * cols + gc, count, cols) if count else None


def _astar_cells(free: np.ndarray, start: tuple[int, int], goal: tuple[int, int],
                 jump_points: bool = True) -> np.ndarray | None:
    rows, cols = free.shape
    for name, (r, c) in (("start", start), ("goal", goal)):
        if not (0 <= r < rows and 0 <= c < cols):
            raise ValueError(f"astar: {name} cell {(r, c)} is outside the {rows}x{cols} grid")
    if not (free[start] and free[goal]):
        return None
    sr, sc, gr, gc = int(start[0]), int(start[1]), int(goal[0]), int(goal[1])
    if jump_points:
        jumps = _octile_direct(free, sr, sc, gr, gc)
        if len(jumps) == 0:
            jumps = _jps_kernel(free, sr, sc, gr, gc)
        return _expand_jumps(jumps[:, 0].copy(), jumps[:, 1].copy()) if len(jumps) else None
    n = rows * cols
    g = np.zeros(n, np.float64)  # lazily mapped zero pages: a query pays only for what it touches
    state = np.zeros(n, np.uint8)
    parent = np.zeros(n, np.int64)
    goal_index = gr * cols + gc
    count = _astar_kernel(free, sr, sc, gr, gc, g, state, parent)
    return _walk_back(parent, goal_index, count, cols) if count else None


def astar(free: np.ndarray, start: tuple[int, int], goal: tuple[int, int],
          jump_points: bool = True) -> list[tuple[int, int]] | None:
    """Optimal 8-connected path (diagonals cost sqrt(2), no corner cutting) from start to goal.

    ``free`` is a 2-D bool array indexed [row, col]; start and goal are (row, col). Returns the
    cells start..goal inclusive, or None when the goal cannot be reached (or start/goal is
    blocked). A start or goal outside the grid raises ValueError: that is a caller's bug, not a
    property of the map. ``jump_points=False`` runs plain cell-by-cell A* (same length; kept as
    the reference the jump point search is checked and benchmarked against).
    """
    free = np.ascontiguousarray(free, dtype=np.bool_)
    if free.ndim != 2:
        raise ValueError(f"astar: free must be a 2-D array, got shape {free.shape}")
    cells = _astar_cells(free, (int(start[0]), int(start[1])), (int(goal[0]), int(goal[1])), jump_points)
    if cells is None:
        return None
    return [(int(r), int(c)) for r, c in cells]


def path_length(cells) -> float:
    """Length of a cell path in cells (sqrt(2) per diagonal step)."""
    a = np.asarray(cells, dtype=float)
    if len(a) < 2:
        return 0.0
    return float(np.hypot(*np.diff(a, axis=0).T).sum())


# ---------------------------------------------------------------------------------------------
# line of sight and any-angle shortening
@njit(cache=True)
def _line_free(free, r0, c0, r1, c1):
    """True when the segment between two cell centres only crosses free cells.

    Walks every cell the segment touches (a supercover); where it passes exactly through a cell
    corner both side cells must be free, the same no-corner-cutting rule as the grid search.
    """
    rows, cols = free.shape
    dr = r1 - r0
    dc = c1 - c0
    n_r = abs(dr)
    n_c = abs(dc)
    sr = 1 if dr > 0 else -1
    sc = 1 if dc > 0 else -1
    r = r0
    c = c0
    if not free[r, c]:
        return False
    i_r = 0
    i_c = 0
    while i_r < n_r or i_c < n_c:
        # compare the crossing parameters (0.5 + i) / n of the next row and column boundaries
        lhs = (1 + 2 * i_c) * n_r
        rhs = (1 + 2 * i_r) * n_c
        if lhs == rhs:  # through a corner: both neighbours must be free
            if not free[r + sr, c] or not free[r, c + sc]:
                return False
            r += sr
            c += sc
            i_r += 1
            i_c += 1
        elif lhs < rhs:
            c += sc
            i_c += 1
        else:
            r += sr
            i_r += 1
        if r < 0 or r >= rows or c < 0 or c >= cols or not free[r, c]:
            return False
    return True


@njit(cache=True)
def _shortcut(free, cells):
    """Greedy string pulling: keep a cell only where the line of sight from the last kept breaks."""
    n = cells.shape[0]
    keep = np.zeros(n, np.bool_)
    keep[0] = True
    keep[n - 1] = True
    anchor = 0
    i = 1
    while i < n - 1:
        if not _line_free(free, cells[anchor, 0], cells[anchor, 1], cells[i + 1, 0], cells[i + 1, 1]):
            keep[i] = True
            anchor = i
        i += 1
    return keep


def line_of_sight(free: np.ndarray, a: tuple[int, int], b: tuple[int, int]) -> bool:
    """Whether the straight segment between cell centres a and b stays on free cells."""
    free = np.ascontiguousarray(free, dtype=np.bool_)
    return bool(_line_free(free, int(a[0]), int(a[1]), int(b[0]), int(b[1])))


def shortcut(free: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """The cells of ``cells`` that an any-angle path between them needs (first and last kept)."""
    cells = np.ascontiguousarray(cells, dtype=np.int64)
    if len(cells) <= 2:
        return cells.copy()
    return cells[_shortcut(np.ascontiguousarray(free, dtype=np.bool_), cells)]


# ---------------------------------------------------------------------------------------------
class Planner:
    """World start/goal -> collision-free any-angle path in metres on one map.

    Inflates the map by ``car_radius`` once (exact Euclidean distance, so every cell on the path
    keeps the car's disc clear of walls and unknown space) and reuses it for every query.
    """

    def __init__(self, occ_map: OccupancyMap, car_radius: float, smooth: bool = True):
        self.map = occ_map
        self.car_radius = float(car_radius)
        self.smooth = smooth
        self.free = np.ascontiguousarray(occ_map.inflated_free(self.car_radius))
        self.search = GridSearch(self.free)
        self._nearest: tuple[np.ndarray, np.ndarray] | None = None

    def _nearest_free_cell(self, r: int, c: int) -> tuple[int, int] | None:
        if not self.free.any():
            return None
        if self._nearest is None:  # computed on the first bad request only
            _, idx = ndimage.distance_transform_edt(~self.free, return_indices=True)
            self._nearest = (idx[0].astype(np.int32), idx[1].astype(np.int32))
        rows, cols = self.free.shape
        r = min(max(r, 0), rows - 1)
        c = min(max(c, 0), cols - 1)
        return int(self._nearest[0][r, c]), int(self._nearest[1][r, c])

    def _cell(self, name: str, xy: tuple[float, float]) -> tuple[int, int]:
        x, y = float(xy[0]), float(xy[1])
        if not (math.isfinite(x) and math.isfinite(y)):
            raise PlanningError(f"{name} ({x}, {y}) is not a finite point")
        r, c = self.map.world_to_cell(x, y)
        if self.map.in_bounds(r, c) and self.free[r, c]:
            return r, c
        near = self._nearest_free_cell(r, c)
        near_xy = None if near is None else self.map.cell_to_world(*near)
        where = ("outside the map" if not self.map.in_bounds(r, c)
                 else "in an obstacle" if self.map.occupied[r, c]
                 else f"within the car's radius ({self.car_radius} m) of an obstacle")
        hint = "" if near_xy is None else f"; nearest free point ({near_xy[0]:.2f}, {near_xy[1]:.2f})"
        raise PlanningError(f"{name} ({x:.2f}, {y:.2f}) is {where} of {self.map.source}{hint}", near_xy)

    def plan_cells(self, start_xy, goal_xy) -> np.ndarray:
        """The optimal 8-connected cell path (N, 2) [row, col] on the inflated grid."""
        s = self._cell("start", start_xy)
        g = self._cell("goal", goal_xy)
        cells = self.search.search(s, g)
        if cells is None:
            raise PlanningError(f"no collision-free path from {tuple(start_xy)} to {tuple(goal_xy)} "
                                f"on {self.map.source} with car radius {self.car_radius} m")
        return cells

    def plan(self, start_xy, goal_xy) -> np.ndarray:
        """Path in metres (N, 2) from the start point to the goal point (both included).

        The interior vertices are cell centres of the optimal grid path kept by line-of-sight
        shortening, so each segment is collision-free on the inflated grid and the path is no
        longer than the grid optimum.
        """
        cells = self.plan_cells(start_xy, goal_xy)
        if len(cells) == 1:
            return np.array([start_xy, goal_xy], dtype=float)
        if self.smooth:
            cells = shortcut(self.free, cells)
        x, y = self.map.cell_to_world(cells[:, 0], cells[:, 1])
        pts = np.column_stack([np.atleast_1d(x), np.atleast_1d(y)])
        # The exact start and goal replace their cells' centres (they lie in the same free cell).
        pts[0] = start_xy
        pts[-1] = goal_xy
        return pts
