"""Global planning on the cell grid: obstacle inflation, A*, and a coarse-to-fine planner.

A cost grid holds a per-cell cost >= 1 (inf: lethal). Moves are 8-connected; a move from cell u
to a neighbour v costs its length (1 or sqrt 2 cells) times the mean of the two cell costs, and
a diagonal move may not cut between two lethal cells. :func:`astar` is the exact search on this
graph (heapq, octile heuristic). :func:`plan` gives the same answer on small grids and stays
fast on large ones: it searches blocks of ``block x block`` cells first and then the full grid
only in a corridor around the coarse path, widening the corridor (and finally searching the
whole grid) if the corridor holds no path. Both searches run through SciPy's compiled Dijkstra.
"""

from __future__ import annotations

import heapq
import math

import cv2
import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from cap_torch.nav.config import PlannerConfig

MOVES = ((0, 1, 1.0), (1, 0, 1.0), (0, -1, 1.0), (-1, 0, 1.0),
         (1, 1, math.sqrt(2)), (1, -1, math.sqrt(2)), (-1, 1, math.sqrt(2)), (-1, -1, math.sqrt(2)))
EXACT_CELLS = 4_000  # grids up to this size are searched whole


def inflate(lethal: np.ndarray, base: np.ndarray, cfg: PlannerConfig, cell: float) -> np.ndarray:
    """Cost grid: ``base`` (>= 1), lethal cells grown by ``radius`` and a soft margin around them."""
    free = (~lethal).astype(np.uint8)
    dist = cv2.distanceTransform(free, cv2.DIST_L2, 5) * cell  # m to the nearest lethal cell
    cost = base.astype(np.float64).copy()
    if cfg.margin > 0:
        near = np.clip(1 - (dist - cfg.radius) / cfg.margin, 0, 1)
        cost += cfg.margin_cost * near
    cost[dist <= cfg.radius] = np.inf
    return cost


def learner_costs(cell_map: np.ndarray, tall: np.ndarray, hits: np.ndarray, cfg: PlannerConfig,
                  cell: float) -> tuple[np.ndarray, np.ndarray]:
    """(lethal, base) grids (ny, nx) of the online learner's cost map.

    Only cells the robot was stopped by (``hits``) are lethal. A cell the learner predicts
    non-traversable (``cell_map == 0``) costs ``predicted_obstacle``, grown by ``radius`` so the
    chassis keeps clear of it; a tall cell it cannot classify (``cell_map == -1``) costs
    ``unknown_tall``; everything else 1. Predictions stay finite because section 3.3's robot
    learns by trying: a wrong prediction must be testable, or it is never corrected.
    """
    base = np.ones(cell_map.shape)
    base[tall & (cell_map == -1)] = cfg.unknown_tall
    predicted = (cell_map == 0) & ~hits
    if predicted.any():
        near = cv2.distanceTransform((~predicted).astype(np.uint8), cv2.DIST_L2, 5) * cell <= cfg.radius
        base[near] = np.maximum(base[near], cfg.predicted_obstacle)
    return hits.copy(), base


def graph(cost: np.ndarray, cells: np.ndarray | None = None):
    """(cells, CSR matrix) of the move graph among ``cells`` (flat indices; all by default).

    Each cell has eight slots in a fixed order; a move off the subset, into a lethal cell or
    cutting a lethal corner gets weight inf (never relaxed), so no sorting or filtering is
    needed and building stays a handful of vectorised operations.
    """
    ny, nx = cost.shape
    flat = cost.reshape(-1)
    ids = np.arange(ny * nx) if cells is None else np.asarray(cells, dtype=np.int64)
    m = len(ids)
    if cells is None:
        local = None
    else:
        local = np.full(ny * nx, -1, np.int64)
        local[ids] = np.arange(m)
    iy, ix = np.divmod(ids, nx)
    cols = np.empty((m, 8), np.int64)
    w = np.empty((m, 8))
    cu = flat[ids]
    for k, (dy, dx, length) in enumerate(MOVES):
        jy, jx = iy + dy, ix + dx
        ok = (jy >= 0) & (jy < ny) & (jx >= 0) & (jx < nx)
        nb = np.where(ok, jy * nx + jx, ids)
        j = nb if local is None else local[nb]
        ok &= j >= 0
        wk = length * (cu + flat[nb]) / 2
        if dy and dx:  # no corner cutting between two lethal cells
            a = np.where(ok, iy * nx + jx, ids)
            b = np.where(ok, jy * nx + ix, ids)
            ok &= np.isfinite(flat[a]) | np.isfinite(flat[b])
        cols[:, k] = np.where(ok, j, np.arange(m))
        w[:, k] = np.where(ok, wk, np.inf)
    g = csr_matrix((w.reshape(-1), cols.reshape(-1), np.arange(0, 8 * m + 1, 8)), shape=(m, m))
    return ids, g


def _search(cost: np.ndarray, start: int, goal: int, cells: np.ndarray | None = None):
    """Exact shortest path among ``cells``: (list of flat cells, cost) or (None, inf)."""
    ids, g = graph(cost, cells)
    if cells is None:
        i0, i1 = start, goal
    else:
        pos = np.flatnonzero(np.isin(ids, [start, goal]))
        if len(pos) < 2:
            return None, math.inf
        i0, i1 = (int(pos[0]), int(pos[1])) if ids[pos[0]] == start else (int(pos[1]), int(pos[0]))
    dist, pred = dijkstra(g, directed=True, indices=i0, return_predecessors=True)
    if not np.isfinite(dist[i1]):
        return None, math.inf
    path, j = [], i1
    while j >= 0:
        path.append(int(ids[j]))
        j = int(pred[j])
    return path[::-1], float(dist[i1])


def astar(cost: np.ndarray, start: tuple[int, int], goal: tuple[int, int]):
    """A* on ``cost`` from ``start`` to ``goal`` (ix, iy): (list of (ix, iy), cost) or (None, inf)."""
    ny, nx = cost.shape
    if not (np.isfinite(cost[start[1], start[0]]) and np.isfinite(cost[goal[1], goal[0]])):
        return None, math.inf
    lo = float(np.min(cost[np.isfinite(cost)]))

    def h(x, y):
        dx, dy = abs(x - goal[0]), abs(y - goal[1])
        return lo * (max(dx, dy) + (math.sqrt(2) - 1) * min(dx, dy))

    best = {start: 0.0}
    parent = {start: None}
    heap = [(h(*start), 0.0, start)]
    while heap:
        _, g, u = heapq.heappop(heap)
        if u == goal:
            path = []
            while u is not None:
                path.append(u)
                u = parent[u]
            return path[::-1], g
        if g > best[u]:
            continue
        x, y = u
        cu = cost[y, x]
        for dx, dy, length in MOVES:
            vx, vy = x + dx, y + dy
            if not (0 <= vx < nx and 0 <= vy < ny) or not math.isfinite(cost[vy, vx]):
                continue
            if dx and dy and not (math.isfinite(cost[y, vx]) or math.isfinite(cost[vy, x])):
                continue
            ng = g + length * (cu + cost[vy, vx]) / 2
            if ng < best.get((vx, vy), math.inf):
                best[(vx, vy)] = ng
                parent[(vx, vy)] = u
                heapq.heappush(heap, (ng + h(vx, vy), ng, (vx, vy)))
    return None, math.inf


def coarsen(cost: np.ndarray, k: int) -> np.ndarray:
    """(ceil(ny/k), ceil(nx/k)) block costs: mean of the finite cells, inf if all lethal."""
    ny, nx = cost.shape
    py, px = -ny % k, -nx % k
    c = np.pad(cost, ((0, py), (0, px)), constant_values=np.inf) if py or px else cost
    fin = np.isfinite(c)
    blocks = (c.shape[0] // k, k, c.shape[1] // k, k)  # summed in place of a (by, bx, k*k) copy
    n = fin.reshape(blocks).sum((1, 3))
    s = np.where(fin, c, 0).reshape(blocks).sum((1, 3))
    with np.errstate(invalid="ignore", divide="ignore"):
        out = s / n * (1 + (k * k - n) / (k * k))  # blocks half blocked cost about 1.5x
    out[n == 0] = np.inf
    return out


def plan(cost: np.ndarray, start: tuple[int, int], goal: tuple[int, int], cfg: PlannerConfig):
    """Path from ``start`` to ``goal`` (ix, iy) on ``cost``: (list of (ix, iy), cost) or (None, inf)."""
    ny, nx = cost.shape
    if not (np.isfinite(cost[start[1], start[0]]) and np.isfinite(cost[goal[1], goal[0]])):
        return None, math.inf
    path, c = _plan_flat(cost, start, goal, cfg)
    if path is None:
        return None, math.inf
    iy, ix = np.divmod(np.asarray(path), nx)
    return list(zip(ix.tolist(), iy.tolist())), c


def _plan_flat(cost, start, goal, cfg: PlannerConfig):
    """Flat-index path: exact on small grids, else coarse-to-fine (recursively on the coarse grid)."""
    ny, nx = cost.shape
    s, g = start[1] * nx + start[0], goal[1] * nx + goal[0]
    k = cfg.block
    if ny * nx <= EXACT_CELLS or k <= 1:
        return _search(cost, s, g)
    coarse = coarsen(cost, k)
    cny, cnx = coarse.shape
    cs, cg = (start[0] // k, start[1] // k), (goal[0] // k, goal[1] // k)
    coarse[cs[1], cs[0]] = min(coarse[cs[1], cs[0]], 1e6)  # the blocks holding the ends stay open
    coarse[cg[1], cg[0]] = min(coarse[cg[1], cg[0]], 1e6)
    cpath, _ = _plan_flat(coarse, cs, cg, cfg)
    if cpath is None:
        return _search(cost, s, g)
    width = cfg.corridor
    for _ in range(2):
        band = np.zeros((cny, cnx), np.uint8)
        cy, cx = np.divmod(np.asarray(cpath), cnx)
        band[cy, cx] = 1
        band = cv2.dilate(band, np.ones((2 * width + 1, 2 * width + 1), np.uint8))
        fine = np.repeat(np.repeat(band, k, 0), k, 1)[:ny, :nx]
        path, c = _search(cost, s, g, np.flatnonzero(fine.reshape(-1)))
        if path is not None:
            return path, c
        width *= 3
    return _search(cost, s, g)
