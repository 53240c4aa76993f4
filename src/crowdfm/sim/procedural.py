"""Procedurally generated worlds: random halls, corridors, rooms and walls with a crowd (deterministic in seed).

    scenario = procedural_scenario(seed=3, agents=20, kind="rooms")

Start and goal lie in free space with a free path between them: both in the same connected component of a
0.25 m grid whose cells are free when they keep the robot radius plus 0.1 m from every wall. Pedestrian
waypoints are spread over that component (farthest-point sampling) and routes join distant ones, so the
crowd criss-crosses the world and the robot's way.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from crowdfm.errors import ScenarioError
from crowdfm.sim.built import built_scenario, check_agents
from crowdfm.sim.scenario import ROBOT_RADIUS, AgentCluster, Scenario, Waypoint, nearest_walls

KINDS = ("open", "corridor", "rooms", "random_walls")
GRID = 0.25
"""free-space grid resolution, m"""
CLEARANCE = ROBOT_RADIUS + 0.1
"""a grid cell is free when every wall is at least this far, m"""
MIN_LEG = 5.0
"""consecutive waypoints of a pedestrian route are at least this far apart where the world allows, m"""


def _box(x0: float, y0: float, x1: float, y1: float) -> list[list[float]]:
    return [[x0, y0, x1, y0], [x1, y0, x1, y1], [x1, y1, x0, y1], [x0, y1, x0, y0]]


def _open(rng: np.random.Generator):
    w, h = rng.uniform(12, 20, 2)
    walls = _box(0, 0, w, h)
    for _ in range(rng.integers(3, 7)):
        side = rng.uniform(0.5, 1.2)
        x, y = rng.uniform(2, w - 2 - side), rng.uniform(2, h - 2 - side)
        walls += _box(x, y, x + side, y + side)
    return walls, w, h


def _corridor(rng: np.random.Generator):
    w, h = rng.uniform(12, 24), rng.uniform(2.5, 4.5)
    walls = _box(0, 0, w, h)
    for _ in range(rng.integers(0, 3)):  # benches or pillars against a wall
        x, depth = rng.uniform(3, w - 4), rng.uniform(0.3, 0.6)
        y0 = 0.0 if rng.random() < 0.5 else h - depth
        walls += _box(x, y0, x + rng.uniform(0.5, 1.5), y0 + depth)
    return walls, w, h


def _rooms(rng: np.random.Generator):
    w, h = rng.uniform(14, 20, 2)
    walls = _box(0, 0, w, h)
    nx, ny = int(rng.integers(2, 4)), 2
    xs, ys = np.linspace(0, w, nx + 1), np.linspace(0, h, ny + 1)
    for x in xs[1:-1]:  # vertical inner walls, one door per room they bound
        for y0, y1 in zip(ys[:-1], ys[1:]):
            door, gap = rng.uniform(y0 + 1, y1 - 2.5), rng.uniform(1.2, 2.0)
            walls += [[x, y0, x, door], [x, door + gap, x, y1]]
    for y in ys[1:-1]:  # horizontal inner walls
        for x0, x1 in zip(xs[:-1], xs[1:]):
            door, gap = rng.uniform(x0 + 1, x1 - 2.5), rng.uniform(1.2, 2.0)
            walls += [[x0, y, door, y], [door + gap, y, x1, y]]
    return walls, w, h


def _random_walls(rng: np.random.Generator):
    w, h = rng.uniform(12, 20, 2)
    walls = _box(0, 0, w, h)
    for _ in range(rng.integers(4, 9)):
        length, angle = rng.uniform(1.5, 5.0), rng.uniform(0, np.pi)
        x, y = rng.uniform(1.5, w - 1.5), rng.uniform(1.5, h - 1.5)
        dx, dy = length / 2 * np.cos(angle), length / 2 * np.sin(angle)
        walls.append([x - dx, y - dy, x + dx, y + dy])
    return walls, w, h


_BUILDERS = {"open": _open, "corridor": _corridor, "rooms": _rooms, "random_walls": _random_walls}


def free_space(walls: np.ndarray, width: float, height: float) -> tuple[np.ndarray, np.ndarray]:
    """Cell centres (R, C, 2) of a GRID-spaced grid over [0, width] x [0, height] and the label (R, C) of the
    connected free component of each cell (0 = blocked)."""
    xs, ys = np.arange(GRID / 2, width, GRID), np.arange(GRID / 2, height, GRID)
    centres = np.stack(np.meshgrid(xs, ys), axis=-1)  # (R, C, 2)
    dist = nearest_walls(centres.reshape(-1, 2), walls)[2].reshape(centres.shape[:2])
    labels, _ = ndimage.label(dist >= CLEARANCE)
    return centres, labels


def procedural_scenario(seed: int, agents: int = 20, kind: str = "any") -> Scenario:
    """A random world of `kind` (one of KINDS, or "any": KINDS[seed % 4]) with `agents` pedestrians."""
    check_agents(agents)
    if kind == "any":
        kind = KINDS[int(seed) % len(KINDS)]
    if kind not in _BUILDERS:
        raise ScenarioError(f"unknown procedural kind {kind!r}; known: any, {', '.join(KINDS)}")
    rng = np.random.default_rng([int(seed), KINDS.index(kind)])
    raw, width, height = _BUILDERS[kind](rng)
    walls = np.asarray(raw, dtype=np.float64)  # (W, 4)
    centres, labels = free_space(walls, width, height)
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    cells = centres[labels == np.argmax(sizes)]  # (F, 2) free cells of the largest component
    if len(cells) < 2:
        raise ScenarioError(f"procedural {kind} world (seed {seed}) has no free space")
    start, goal = _start_goal(cells, rng)
    waypoints, clusters = _crowd(cells, agents, rng)
    return built_scenario(f"procedural_{kind}_{seed}", walls, waypoints, clusters,
                          f"procedural(seed={seed}, kind={kind!r})", start=start, goal=goal)


def _start_goal(cells: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Two free cells of one component, far apart: the farthest of 32 random pairs."""
    pairs = rng.integers(len(cells), size=(32, 2))
    far = np.argmax(np.linalg.norm(cells[pairs[:, 0]] - cells[pairs[:, 1]], axis=1))
    return cells[pairs[far, 0]].copy(), cells[pairs[far, 1]].copy()


def _crowd(cells: np.ndarray, agents: int, rng: np.random.Generator):
    """Six waypoints spread over the free cells (farthest-point sampling) and clusters of 2-6 walking routes
    whose consecutive waypoints are at least MIN_LEG apart (or as far as the world allows)."""
    chosen = [int(rng.integers(len(cells)))]
    dist = np.linalg.norm(cells - cells[chosen[0]], axis=1)
    for _ in range(5):
        chosen.append(int(np.argmax(dist)))
        dist = np.minimum(dist, np.linalg.norm(cells - cells[chosen[-1]], axis=1))
    points = cells[chosen]  # (6, 2)
    waypoints = {f"wp{k}": Waypoint(f"wp{k}", float(x), float(y), 1.0) for k, (x, y) in enumerate(points)}
    apart = np.linalg.norm(points[:, None] - points[None], axis=-1)  # (6, 6)
    clusters = []
    left = agents
    while left > 0:
        n = min(left, int(rng.integers(2, 7)))
        left -= n
        route = [int(rng.integers(len(points)))]
        for _ in range(int(rng.integers(1, 4))):
            options = np.flatnonzero(apart[route[-1]] >= min(MIN_LEG, apart[route[-1]].max()))
            route.append(int(rng.choice(options)))
        x, y = cells[rng.integers(len(cells))]
        clusters.append(AgentCluster(float(x), float(y), n, 1.5, 1.5, 0, [("waypoint", f"wp{k}") for k in route]))
    return waypoints, clusters
