"""Plain reference implementations shared by several test files (importable as `from references import ...`,
pyproject's pytest `pythonpath` holds tests/)."""

import heapq

import numpy as np


def grid_dijkstra(free, cost, res, start, goal):
    """Plain heapq Dijkstra on the 8-connected grid (no corner cutting), edge = length x mean cell cost, from
    `start` to `goal` (cells); inf when unreachable."""
    nx, ny = free.shape
    best, heap = {start: 0.0}, [(0.0, start)]
    while heap:
        d, (x, y) = heapq.heappop(heap)
        if (x, y) == goal:
            return d
        if d > best[(x, y)]:
            continue
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                u, v = x + dx, y + dy
                if (dx, dy) == (0, 0) or not (0 <= u < nx and 0 <= v < ny) or not free[u, v]:
                    continue
                if dx and dy and not (free[x + dx, y] and free[x, y + dy]):
                    continue
                nd = d + np.hypot(dx, dy) * res * (cost[x, y] + cost[u, v]) / 2
                if nd < best.get((u, v), np.inf):
                    best[(u, v)] = nd
                    heapq.heappush(heap, (nd, (u, v)))
    return np.inf
