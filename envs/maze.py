"""Maze (paper, Appendix A): a point in a fixed 10 x 10 perfect maze, a long winding path.

Positions are in cell units: x in [0, 10], y in [0, 10], cell (i, j) = [i, i+1] x [j, j+1].
The layout is generated once, at import, by a recursive backtracker driven by a self-contained
SplitMix64 generator with ``MAZE_SEED`` (so it depends neither on the reset seed nor on the
numpy version). Start: (0.25, 0.25), the lower-left quarter point of the corner cell (0, 0);
goal: centre of cell (7, 2), 45 cells from the start along the only path (the cell whose BFS
distance is closest to 45), with dead-end side branches along the way.

Walls are 0.1 cell thick (half-thickness ``WALL_HALF``); openings between cells are 0.9 wide.
Actions: see :mod:`envs.planar` (9 moves of 0.5 cell per axis, index 4 = no-op). T = 250,
success: L2 < 1 cell *and* the state's cell is the goal cell or opens onto it (L2 alone would
count a state behind a wall, in a cell far away along the path, as a success).

Why the start is a quarter point: moves are exact multiples of 0.5, so every reachable position
is the start plus a half-integer lattice (one coordinate is changed only by whole 0.5 moves). From
a quarter point that lattice is i + 0.25 and i + 0.75 (+- the start jitter, at most 0.1): two
positions per cell per axis, both at least 0.15 from every wall line, so every move either crosses
a 0.9-wide opening into the neighbour cell or is blocked as a whole by the wall between. From the
cell centre the lattice would be i + 0.5 and i + 0.0, i.e. half of all positions would sit *on*
the wall lines, where whether a move along the line is blocked by a wall end depends on the
jitter at the 0.05 scale; behaviour cloning from perfect demos then fails (greedy rollouts bump
wall ends and deadlock), see bench/results/README.md.

Oracle: path length through the midpoints of the cell edges on the BFS path. For a state p in
cell c != goal cell: |p - m_c| + (length of the midpoint chain from m_c to the entry midpoint e
of the goal cell) + |e - g|, where m_c is the midpoint of the edge between c and its next cell
towards the goal; in the goal cell: |p - g|. This is continuous along the path (at every edge
midpoint and into the goal cell) and drops, never rises, when a state crosses an edge towards the
goal. Tables for all (cell, goal cell) pairs are built once, so any batch of goals is vectorised.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from .planar import PlanarWallEnv

MAZE_W = MAZE_H = 10
MAZE_SEED = 115
WALL_HALF = 0.05
START_CELL = (0, 0)
#: the default start, a quarter point of START_CELL (see the module docstring)
START = (START_CELL[0] + 0.25, START_CELL[1] + 0.25)
TARGET_PATH_CELLS = 45

_M64 = (1 << 64) - 1


class _SplitMix64:
    """A tiny, fully specified PRNG, so the maze layout is the same on every machine/version."""

    def __init__(self, seed: int):
        self.state = seed & _M64

    def next(self) -> int:
        self.state = (self.state + 0x9E3779B97F4A7C15) & _M64
        z = self.state
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _M64
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _M64
        return z ^ (z >> 31)

    def below(self, n: int) -> int:
        return self.next() % n


def generate_maze(width: int, height: int, seed: int, start=(0, 0)) -> dict[tuple[int, int], set]:
    """Perfect maze by recursive backtracking: cell -> set of cells it has an opening to."""
    rng = _SplitMix64(seed)
    adj = {(i, j): set() for i in range(width) for j in range(height)}
    visited = {tuple(start)}
    stack = [tuple(start)]
    while stack:
        i, j = stack[-1]
        nbrs = [(i + di, j + dj) for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1))
                if 0 <= i + di < width and 0 <= j + dj < height and (i + di, j + dj) not in visited]
        if nbrs:
            n = nbrs[rng.below(len(nbrs))]
            adj[(i, j)].add(n)
            adj[n].add((i, j))
            visited.add(n)
            stack.append(n)
        else:
            stack.pop()
    return adj


def bfs(adj, source) -> tuple[dict, dict]:
    """Hop distance and BFS parent (the neighbour one step closer to ``source``) of every cell."""
    dist, parent = {source: 0}, {source: None}
    queue = deque([source])
    while queue:
        c = queue.popleft()
        for n in sorted(adj[c]):
            if n not in dist:
                dist[n] = dist[c] + 1
                parent[n] = c
                queue.append(n)
    return dist, parent


ADJ = generate_maze(MAZE_W, MAZE_H, MAZE_SEED, START_CELL)


def _default_goal_cell() -> tuple[int, int]:
    dist, _ = bfs(ADJ, START_CELL)
    return min(dist, key=lambda c: (abs(dist[c] - TARGET_PATH_CELLS), -np.hypot(*c), c))


GOAL_CELL = _default_goal_cell()


def _walls(adj, width: int, height: int) -> list[tuple[float, float, float, float]]:
    t = WALL_HALF
    rects = [(-t, -t, width + t, t), (-t, height - t, width + t, height + t),  # bottom, top
             (-t, -t, t, height + t), (width - t, -t, width + t, height + t)]  # left, right
    for i in range(width):
        for j in range(height):
            if i + 1 < width and (i + 1, j) not in adj[(i, j)]:
                rects.append((i + 1 - t, j - t, i + 1 + t, j + 1 + t))
            if j + 1 < height and (i, j + 1) not in adj[(i, j)]:
                rects.append((i - t, j + 1 - t, i + 1 + t, j + 1 + t))
    return rects


def _oracle_tables(adj, width: int, height: int):
    """All-pairs tables indexed [cell, goal cell] (cell = j * width + i)."""
    n = width * height
    hops = np.zeros((n, n), dtype=np.int64)
    mid = np.zeros((n, n, 2))      # midpoint of the edge from the cell to its next cell
    entry = np.zeros((n, n, 2))    # midpoint of the edge through which the path enters the goal cell
    chain = np.zeros((n, n))       # midpoint-chain length from mid[c, gc] to entry[c, gc]
    for gi in range(width):
        for gj in range(height):
            gc = gj * width + gi
            dist, parent = bfs(adj, (gi, gj))
            for cell in sorted(dist, key=dist.get):
                if parent[cell] is None:
                    continue
                p = parent[cell]
                c, pc = cell[1] * width + cell[0], p[1] * width + p[0]
                m = np.array([(cell[0] + p[0] + 1) / 2, (cell[1] + p[1] + 1) / 2])
                hops[c, gc] = dist[cell]
                mid[c, gc] = m
                if p == (gi, gj):
                    entry[c, gc] = m
                    chain[c, gc] = 0.0
                else:
                    entry[c, gc] = entry[pc, gc]
                    chain[c, gc] = np.linalg.norm(m - mid[pc, gc]) + chain[pc, gc]
    return hops, mid, entry, chain


class Maze(PlanarWallEnv):
    """The maze point env. Kwargs: ``goal``, ``start`` (cell units), ``start_jitter``, ``render_mode``."""

    max_episode_steps = 250
    step_size = 0.5
    success_radius = 1.0
    goal_dim = 2
    width, height = MAZE_W, MAZE_H

    _tables = None  # built lazily, shared by all instances

    def __init__(self, goal=(GOAL_CELL[0] + 0.5, GOAL_CELL[1] + 0.5),
                 start=START, start_jitter: float = 0.1,
                 render_mode: str | None = None):
        self.adjacency = ADJ
        if Maze._tables is None:
            Maze._tables = _oracle_tables(ADJ, MAZE_W, MAZE_H)
        self._pixel_cells: dict[int, np.ndarray] = {}
        super().__init__(bounds=(0.0, 0.0, float(MAZE_W), float(MAZE_H)), walls=_walls(ADJ, MAZE_W, MAZE_H),
                         goal=goal, start=start, start_jitter=start_jitter, render_mode=render_mode,
                         bucket_size=1.0)

    # -- cells and the oracle ----------------------------------------------------------------
    def cell_of(self, points: np.ndarray) -> np.ndarray:
        """Cell index j * width + i of each point (..., 2)."""
        p = np.asarray(points, dtype=np.float64)
        i = np.clip(np.floor(p[..., 0]), 0, self.width - 1).astype(np.int64)
        j = np.clip(np.floor(p[..., 1]), 0, self.height - 1).astype(np.int64)
        return j * self.width + i

    def cell_hops(self, achieved: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """BFS distance in cells between the cells of ``achieved`` and ``goal`` (batched)."""
        hops = self._tables[0]
        return hops[self.cell_of(achieved), self.cell_of(goal)]

    def _same_side(self, achieved: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return self.cell_hops(achieved, goal) <= 1

    def _success_region_px(self, size: int, goal: np.ndarray) -> np.ndarray:
        cells = self._pixel_cells.get(size)
        if cells is None:
            _, _, scale = self._background(size)
            centres = (np.arange(size) + 0.5) / scale
            u, v = np.meshgrid(centres, centres)
            cells = self.cell_of(np.stack([u, self.height - v], axis=-1))
            self._pixel_cells[size] = cells
        return self._tables[0][cells, int(self.cell_of(goal))] <= 1

    def oracle_distance(self, achieved: np.ndarray, goal: np.ndarray) -> np.ndarray:
        a = np.asarray(achieved, dtype=np.float64)
        g = np.asarray(goal, dtype=np.float64)
        a, g = np.broadcast_arrays(a, g)
        _, mid, entry, chain = self._tables
        c, gc = self.cell_of(a), self.cell_of(g)
        via = (np.linalg.norm(a - mid[c, gc], axis=-1) + chain[c, gc]
               + np.linalg.norm(entry[c, gc] - g, axis=-1))
        return np.where(c == gc, np.linalg.norm(a - g, axis=-1), via)
